"""Scenario files (TOML): initial state, true-vs-nominal aircraft, disturbances, command
schedule, control rate and duration, and the sensor models of sensor-level HIL
(``[sensors]``: ``seed``, ``noiseless = true`` for every noise, bias and lag at zero, then
the rates ``baro_rate_hz``, ``mag_rate_hz``, ``airspeed_rate_hz``, ``gps_rate_hz`` (each at most
``rate_hz``), per-sensor overrides of :mod:`sitl.sensors`' blocks in ``[sensors.imu]``, ``[sensors.baro]``,
``[sensors.mag]``, ``[sensors.gps]``, ``[sensors.airspeed]``, applied after ``noiseless``), and
the air of :mod:`sitl.turbulence`: ``[turbulence]`` (``intensity`` = off | light | moderate |
severe, ``seed``, overrides ``altitude_m``, ``sigma_u_m_s``, ``sigma_w_m_s``, ``L_u_m``,
``L_w_m``, ``span_m``), ``[wind]`` (steady ``along_track_m_s``, + = tailwind, and ``up_m_s``)
and ``[[gust]]`` (``t_s``, ``length_m``, ``u_m_s``, ``up_m_s``, ``hold_s``); sensor failures
on a timeline, ``[[failures]]`` (``t_s``, ``unit``, ``type``, ``duration_s``, ``instance``, ...:
:func:`sitl.sensor_failures.parse_failures`; sensors mode only).
The paper's Section 5 is the shipped default (``sitl/scenarios/paper_section5.toml``).
Loading validates everything and raises :class:`ScenarioError` with a message that names
the offending key.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit

from sitl.aircraft import ALPHA0_RAD, COEFFICIENTS, DEG, AircraftParams
from sitl.disturbances import DampedSine, Disturbances
from sitl.geodesy import Geodesy
from sitl.parameters import ParameterError
from sitl.sensor_failures import Failure, parse_failures
from sitl.sensors import SensorParams
from sitl.turbulence import INTENSITIES, Gust, Wind

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

DEFAULT_SCENARIO = "paper_section5.toml"


class ScenarioError(ValueError):
    """The scenario file is malformed or out of range (exit status 2)."""


@dataclass(frozen=True)
class Command:
    """From ``t_s`` on, the commanded altitude is ``altitude_m``."""

    t_s: float
    altitude_m: float


@dataclass(frozen=True)
class Scenario:
    """A flight to fly. The defaults are what a scenario file gets for a key it leaves out
    (:func:`from_dict` reads them from here: one table); the paper's Section 5 is the shipped
    file ``scenarios/paper_section5.toml``, not these."""

    name: str = "unnamed"
    description: str = ""
    duration_s: float = 100.0
    rate_hz: float = 1000.0
    h0_m: float = 350.0
    mu0_rad: float = 0.0
    alpha0_rad: float = ALPHA0_RAD
    q0_rad_s: float = 0.0
    aircraft: AircraftParams = field(default_factory=AircraftParams)   # the true plant
    nominal: AircraftParams = field(default_factory=AircraftParams)    # what the law believes
    uncertainty: float = 0.0
    signs: tuple[int, ...] = (1, 1, 1, 1, 1, 1)
    disturbances: Disturbances = field(default_factory=Disturbances)
    commands: tuple[Command, ...] = ()
    delta2_rad: float = 0.0
    delta3_rad: float = 0.0
    throttle: float = 0.0
    geodesy: Geodesy = field(default_factory=Geodesy)
    sensors: SensorParams = field(default_factory=SensorParams)   # sensor-level HIL only
    wind: Wind = field(default_factory=Wind)      # steady wind, turbulence, discrete gusts
    failures: tuple[Failure, ...] = ()           # [[failures]]: sensor failures (sensors mode)
    source: str = "<built-in>"
    controller: str = ""      # [scenario] controller: the law unless --controller says (eso, acfb, pid, pkg.mod:Name)

    @property
    def period_us(self) -> int:
        return period_us(self.rate_hz)

    @property
    def steps(self) -> int:
        return int(round(self.duration_s * 1e6)) // self.period_us

    def plant_w(self) -> np.ndarray:
        """The plant's disturbance array ``w``: :meth:`Disturbances.to_array`, then the wind
        table of :mod:`sitl.turbulence` sampled at the control period over the flight (none
        in calm air, so a calm flight's ``w`` is what it was before winds existed)."""
        w = self.disturbances.to_array()
        if self.wind.calm:
            return w
        table = self.wind.to_array(self.aircraft.V_m_s, self.aircraft.S_m2, self.h0_m,
                                   self.period_us * 1e-6, self.steps + 2)
        return np.concatenate([w, table])

    def command_array(self) -> np.ndarray:
        """(n, 2) float64 [t_s, altitude_m], sorted by time (n may be 0)."""
        return np.array([[c.t_s, c.altitude_m] for c in self.commands], dtype=np.float64).reshape(-1, 2)

    def command_at(self, t_s: float) -> float:
        """The altitude commanded at ``t_s`` [m] (before the first command: the initial
        altitude), by the function the autopilot flies (:func:`command_at`)."""
        return float(command_at(self.command_array(), t_s, self.h0_m))

    def with_rate(self, rate_hz: float) -> Scenario:
        period_us(rate_hz)
        return dataclasses.replace(self, rate_hz=float(rate_hz))

    def with_signs(self, signs: tuple[int, ...], magnitude: float | None = None) -> Scenario:
        """The same scenario with another corner of the coefficient uncertainty."""
        mag = self.uncertainty if magnitude is None else magnitude
        aircraft = _apply_uncertainty(self.aircraft, self.nominal, signs, mag)
        return dataclasses.replace(self, aircraft=aircraft, signs=tuple(signs), uncertainty=mag)


_DEFAULT = Scenario()   # what from_dict gives a key the file leaves out


@njit(cache=True, error_model="numpy")
def command_at(cmds: np.ndarray, t: float, h0: float) -> float:
    """Altitude commanded at t [s] by the schedule rows [t_s, altitude_m] of
    :meth:`Scenario.command_array` [m] (h0 before the first)."""
    alt = h0
    for i in range(cmds.shape[0]):
        if cmds[i, 0] <= t + 1e-12:
            alt = cmds[i, 1]
    return alt


def period_us(rate_hz: float) -> int:
    """Control period in whole microseconds; the rate must divide 1 s into whole µs."""
    if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and 0.1 <= rate_hz <= 200_000):
        raise ScenarioError(f"rate {rate_hz!r} Hz is outside 0.1 .. 200000 Hz")
    us = 1e6 / rate_hz
    if abs(us - round(us)) > 1e-6:
        raise ScenarioError(f"rate {rate_hz} Hz does not give a whole-microsecond period "
                            f"({us} µs); pick e.g. 250, 500, 1000 or 2000 Hz")
    return int(round(us))


def _apply_uncertainty(aircraft: AircraftParams, nominal: AircraftParams, signs, magnitude) -> AircraftParams:
    if len(signs) != len(COEFFICIENTS) or any(s not in (-1, 0, 1) for s in signs):
        raise ScenarioError(f"uncertainty signs must be six values of -1, 0 or 1, got {signs!r}")
    changes = {name: getattr(nominal, name) * (1.0 + s * magnitude)
               for name, s in zip(COEFFICIENTS, signs, strict=True)}
    return aircraft.replace(**changes)


def _get(d: dict, key: str, default: Any, where: str, kind=float) -> Any:
    if key not in d:
        return default
    v = d[key]
    if kind is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ScenarioError(f"{where}.{key} must be a finite number, got {v!r}")
        return float(v)
    if not isinstance(v, kind):
        raise ScenarioError(f"{where}.{key} must be {kind.__name__}, got {v!r}")
    return v


def _angle(d: dict, key: str, default_rad: float, where: str) -> float:
    """``d[key]`` [deg] in radians, or ``default_rad`` where the file leaves it out."""
    return _get(d, key, 0.0, where) * DEG if key in d else default_rad


def _check_keys(d: dict, allowed: set[str], where: str, error: type[ValueError] = ScenarioError) -> None:
    """``error`` naming ``where`` if table ``d`` has a key not ``allowed`` (campaign files too)."""
    extra = set(d) - allowed
    if extra:
        raise error(f"{where}: unknown key(s) {sorted(extra)}; allowed: {sorted(allowed)}")


def _sines(rows: Any, where: str) -> tuple[DampedSine, ...]:
    if not isinstance(rows, list):
        raise ScenarioError(f"{where} must be an array of tables ([[{where}]])")
    out = []
    for i, r in enumerate(rows):
        w = f"{where}[{i}]"
        if not isinstance(r, dict):
            raise ScenarioError(f"{w} must be a table")
        _check_keys(r, {"amplitude", "decay_per_s", "omega_rad_s", "phase_rad"}, w)
        out.append(DampedSine(_get(r, "amplitude", 0.0, w), _get(r, "decay_per_s", 0.0, w),
                              _get(r, "omega_rad_s", 0.0, w), _get(r, "phase_rad", 0.0, w)))
    return tuple(out)


def _table(doc: dict, key: str) -> dict:
    v = doc.get(key, {})
    if not isinstance(v, dict):
        raise ScenarioError(f"[{key}] must be a table, got {v!r}")
    return v


def from_dict(doc: dict, source: str = "<dict>") -> Scenario:
    """Build and validate a scenario from a parsed TOML document."""
    if not isinstance(doc, dict):
        raise ScenarioError(f"{source}: a scenario is a TOML table")
    _check_keys(doc, {"scenario", "initial", "aircraft", "nominal", "uncertainty", "disturbance",
                      "commands", "effectors", "geodesy", "sensors", "turbulence", "wind", "gust", "failures"}, source)
    for key in ("scenario", "initial", "aircraft", "nominal", "uncertainty", "disturbance", "effectors", "geodesy"):
        _table(doc, key)
    fields = {f.name for f in dataclasses.fields(AircraftParams)}
    _check_keys(doc.get("nominal", {}), fields, "nominal")
    _check_keys(doc.get("aircraft", {}), fields, "aircraft")
    sc = doc.get("scenario", {})
    _check_keys(sc, {"name", "description", "duration_s", "rate_hz", "controller"}, "scenario")
    ini = doc.get("initial", {})
    _check_keys(ini, {"h_m", "mu_deg", "alpha_deg", "q_deg_s"}, "initial")
    try:
        nominal = AircraftParams(**{k: _get(doc.get("nominal", {}), k, getattr(AircraftParams(), k), "nominal")
                                    for k in doc.get("nominal", {})}) if doc.get("nominal") else AircraftParams()
        ac_over = doc.get("aircraft", {})
        base = nominal.replace(**{k: _get(ac_over, k, 0.0, "aircraft") for k in ac_over})
    except (ParameterError, TypeError) as exc:
        raise ScenarioError(f"{source}: {exc}") from None
    unc = doc.get("uncertainty", {})
    _check_keys(unc, {"magnitude", "signs"}, "uncertainty")
    magnitude = _get(unc, "magnitude", _DEFAULT.uncertainty, "uncertainty")
    if not 0.0 <= magnitude < 1.0:
        raise ScenarioError(f"uncertainty.magnitude must be in [0, 1), got {magnitude}")
    signs_d = unc.get("signs", {})
    if not isinstance(signs_d, dict):
        raise ScenarioError("uncertainty.signs must be a table of coefficient = ±1")
    _check_keys(signs_d, set(COEFFICIENTS), "uncertainty.signs")
    for name, v in signs_d.items():
        if isinstance(v, bool) or not isinstance(v, int) or v not in (-1, 0, 1):
            raise ScenarioError(f"uncertainty.signs.{name} must be -1, 0 or 1, got {v!r}")
    signs = tuple(int(signs_d.get(name, s)) for name, s in zip(COEFFICIENTS, _DEFAULT.signs, strict=True))
    try:
        aircraft = _apply_uncertainty(base, nominal, signs, magnitude)
    except ParameterError as exc:
        raise ScenarioError(f"{source}: {exc}") from None

    dist = doc.get("disturbance", {})
    _check_keys(dist, {"mu", "q", "pulse"}, "disturbance")
    pulse = _table(dist, "pulse")
    _check_keys(pulse, {"start_s", "duration_s", "moment_Nm"}, "disturbance.pulse")
    if _get(pulse, "duration_s", 0.0, "disturbance.pulse") < 0:
        raise ScenarioError("disturbance.pulse.duration_s must be >= 0")
    disturbances = Disturbances(
        _sines(dist.get("mu", []), "disturbance.mu"), _sines(dist.get("q", []), "disturbance.q"),
        _get(pulse, "start_s", 0.0, "disturbance.pulse"), _get(pulse, "duration_s", 0.0, "disturbance.pulse"),
        _get(pulse, "moment_Nm", 0.0, "disturbance.pulse"))

    cmds = doc.get("commands", [])
    if not isinstance(cmds, list):
        raise ScenarioError("commands must be an array of tables ([[commands]])")
    commands = []
    for i, c in enumerate(cmds):
        if not isinstance(c, dict):
            raise ScenarioError(f"commands[{i}] must be a table")
        _check_keys(c, {"t_s", "altitude_m"}, f"commands[{i}]")
        if "altitude_m" not in c:
            raise ScenarioError(f"commands[{i}] needs altitude_m")
        commands.append(Command(_get(c, "t_s", 0.0, f"commands[{i}]"), _get(c, "altitude_m", 0.0, f"commands[{i}]")))
    commands.sort(key=lambda c: c.t_s)
    eff = doc.get("effectors", {})
    _check_keys(eff, {"delta2_deg", "delta3_deg", "throttle"}, "effectors")
    geo = doc.get("geodesy", {})
    _check_keys(geo, {"lat0_deg", "lon0_deg", "heading_deg"}, "geodesy")
    try:
        geodesy = Geodesy(_get(geo, "lat0_deg", _DEFAULT.geodesy.lat0_deg, "geodesy"),
                          _get(geo, "lon0_deg", _DEFAULT.geodesy.lon0_deg, "geodesy"),
                          _angle(geo, "heading_deg", _DEFAULT.geodesy.heading_rad, "geodesy"))
    except ParameterError as exc:
        raise ScenarioError(str(exc)) from None
    sensors = _sensors(_table(doc, "sensors"))
    wind = _wind(doc)
    try:
        failures = parse_failures(doc.get("failures", []))
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None
    d = _DEFAULT
    s = Scenario(
        name=_get(sc, "name", d.name, "scenario", str),
        description=_get(sc, "description", d.description, "scenario", str),
        duration_s=_get(sc, "duration_s", d.duration_s, "scenario"),
        rate_hz=_get(sc, "rate_hz", d.rate_hz, "scenario"),
        h0_m=_get(ini, "h_m", d.h0_m, "initial"), mu0_rad=_angle(ini, "mu_deg", d.mu0_rad, "initial"),
        alpha0_rad=_angle(ini, "alpha_deg", d.alpha0_rad, "initial"),
        q0_rad_s=_angle(ini, "q_deg_s", d.q0_rad_s, "initial"),
        aircraft=aircraft, nominal=nominal, uncertainty=magnitude, signs=signs,
        disturbances=disturbances, commands=tuple(commands),
        delta2_rad=_angle(eff, "delta2_deg", d.delta2_rad, "effectors"),
        delta3_rad=_angle(eff, "delta3_deg", d.delta3_rad, "effectors"),
        throttle=_get(eff, "throttle", d.throttle, "effectors"), geodesy=geodesy, sensors=sensors,
        wind=wind, failures=failures, source=source, controller=_get(sc, "controller", d.controller, "scenario", str))
    if not 0.0 < s.duration_s <= 1e6:
        raise ScenarioError(f"scenario.duration_s must be in (0, 1e6], got {s.duration_s}")
    try:
        period_us(s.rate_hz)
    except ScenarioError as exc:
        raise ScenarioError(f"scenario.rate_hz: {exc}") from None
    if not 0.0 <= s.throttle <= 1.0:
        raise ScenarioError("effectors.throttle must be within 0..1")
    return s


_TURBULENCE_OVERRIDES = ("altitude_m", "sigma_u_m_s", "sigma_w_m_s", "L_u_m", "L_w_m", "span_m")
_GUST_KEYS = ("t_s", "length_m", "u_m_s", "up_m_s", "hold_s")


def _wind(doc: dict) -> Wind:
    """``[turbulence]``, ``[wind]`` and ``[[gust]]`` (module docstring) as a :class:`Wind`."""
    tu = _table(doc, "turbulence")
    _check_keys(tu, {"intensity", "seed", *_TURBULENCE_OVERRIDES}, "turbulence")
    intensity = _get(tu, "intensity", "off", "turbulence", str)
    if intensity not in INTENSITIES:
        raise ScenarioError(f"turbulence.intensity must be one of {', '.join(INTENSITIES)}, got {intensity!r}")
    seed = _get(tu, "seed", 0, "turbulence", int)
    if isinstance(seed, bool) or not 0 <= seed < 2**63:
        raise ScenarioError(f"turbulence.seed must be an integer in [0, 2^63), got {seed!r}")
    over = {k: _get(tu, k, None, "turbulence") for k in _TURBULENCE_OVERRIDES if k in tu}
    wi = _table(doc, "wind")
    _check_keys(wi, {"along_track_m_s", "up_m_s"}, "wind")
    rows = doc.get("gust", [])
    if not isinstance(rows, list):
        raise ScenarioError("gust must be an array of tables ([[gust]])")
    gusts = []
    for i, r in enumerate(rows):
        w = f"gust[{i}]"
        if not isinstance(r, dict):
            raise ScenarioError(f"{w} must be a table")
        _check_keys(r, set(_GUST_KEYS), w)
        if "t_s" not in r or "length_m" not in r:
            raise ScenarioError(f"{w} needs t_s and length_m")
        hold = r.get("hold_s", math.inf)
        try:
            gusts.append(Gust(_get(r, "t_s", 0.0, w), _get(r, "length_m", 0.0, w), _get(r, "u_m_s", 0.0, w),
                              _get(r, "up_m_s", 0.0, w), math.inf if hold == math.inf else _get(r, "hold_s", 0.0, w)))
        except ValueError as exc:
            raise ScenarioError(f"{w}: {exc}") from None
    try:
        return Wind(intensity=intensity, seed=seed, along_track_m_s=_get(wi, "along_track_m_s", 0.0, "wind"),
                    up_m_s=_get(wi, "up_m_s", 0.0, "wind"), gusts=tuple(gusts), **over)
    except ValueError as exc:
        raise ScenarioError(f"turbulence: {exc}") from None


_SENSOR_BLOCKS = ("imu", "baro", "mag", "gps", "airspeed")
#: ``[sensors] baro_rate_hz = 50`` and the like: ``[sensors.baro] rate_hz`` by a shorter name.
_RATE_KEYS = {f"{name}_rate_hz": name for name in ("baro", "mag", "airspeed", "gps")}


def _sensors(doc: dict) -> SensorParams:
    """``[sensors]``: seed, noiseless, the rates (``baro_rate_hz``, ``mag_rate_hz``,
    ``airspeed_rate_hz``, ``gps_rate_hz``: each block's ``rate_hz``), then one table of
    overrides per sensor block."""
    _check_keys(doc, {"seed", "noiseless", *_SENSOR_BLOCKS, *_RATE_KEYS}, "sensors")
    doc = dict(doc)
    for key, name in _RATE_KEYS.items():
        if key in doc:
            block = dict(_table(doc, name))
            if "rate_hz" in block:
                raise ScenarioError(f"sensors.{key} and sensors.{name}.rate_hz: give the rate once")
            block["rate_hz"] = doc.pop(key)
            doc[name] = block
    seed = _get(doc, "seed", 0, "sensors", int)
    if isinstance(seed, bool) or not 0 <= seed < 2**63:
        raise ScenarioError(f"sensors.seed must be an integer in [0, 2^63), got {seed!r}")
    sp = SensorParams(seed=seed)
    if _get(doc, "noiseless", False, "sensors", bool):
        sp = sp.noiseless()
    changes = {}
    for name in _SENSOR_BLOCKS:
        over = _table(doc, name)
        block = getattr(sp, name)
        _check_keys(over, {f.name for f in dataclasses.fields(block)}, f"sensors.{name}")
        try:
            changes[name] = block.replace(**{k: _get(over, k, 0.0, f"sensors.{name}") for k in over})
        except ParameterError as exc:
            raise ScenarioError(f"sensors.{name}: {exc}") from None
    return dataclasses.replace(sp, **changes)


def load(path: str | Path | None = None) -> Scenario:
    """Load a scenario file; ``None`` loads the shipped paper scenario."""
    if path is None:
        text = resources.files("sitl.scenarios").joinpath(DEFAULT_SCENARIO).read_text()
        source = f"<package>/{DEFAULT_SCENARIO}"
    else:
        p = Path(path)
        try:
            text = p.read_text()
        except OSError as exc:
            raise ScenarioError(f"cannot read scenario {p}: {exc.strerror}") from None
        source = str(p)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from None
    return from_dict(doc, source)
