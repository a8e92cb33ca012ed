"""A campaign file: its schema, loading and validation (the format: :mod:`sitl.campaign`).

:func:`load_campaign` reads a path or a shipped campaign's name (``sitl/campaign/files/``),
:func:`from_dict` checks every key and factor and returns a frozen :class:`Campaign`;
whatever is wrong raises :class:`CampaignError` naming where (exit status 2).
"""

from __future__ import annotations

import enum
import itertools
import math
import os
import sys
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from telemetry.labels import format_value

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


# sitl.aircraft.COEFFICIENTS, spelled here so the CLI parser does not import numba kernels;
# checked against the source of truth in build_case().
#: sitl.link.hil.Protocol's values, spelled here for the same reason (checked by a test).
PROTOCOLS = ("state", "sensors")
COEFFICIENTS = ("C_L0", "C_Lalpha_per_deg", "C_m0", "C_malpha_per_deg", "C_mq", "C_mdelta_e_per_deg")
CONTROLLERS = ("eso", "acfb", "pid")
#: Who flies a case (factor ``autopilot``): "ours" (the ``controller`` law in our autopilot, the
#: campaign's mode and protocol) or "px4" (a PX4 SITL build on our plant,
#: :func:`sitl.flight.px4_flight.fly_px4`: raw sensors at 250 Hz, lockstep, its own instance).
AUTOPILOTS = ("ours", "px4")
SHIPPED = "sitl.campaign.files"

_INITIAL = ("h_m", "mu_deg", "alpha_deg", "q_deg_s")
_PULSE = ("start_s", "duration_s", "moment_Nm")
_SINE = ("amplitude", "decay_per_s", "omega_rad_s", "phase_rad")
_LOOPS = ("mu", "q")
#: sitl.turbulence.INTENSITIES and the numeric [turbulence]/[wind] keys of a scenario
#: (sitl.scenario), spelled here for the same reason (checked in build_case()).
INTENSITIES = ("off", "light", "moderate", "severe")
_TURBULENCE = ("altitude_m", "sigma_u_m_s", "sigma_w_m_s", "L_u_m", "L_w_m", "span_m")
_WIND = ("along_track_m_s", "up_m_s")
_DISTRIBUTIONS = ("uniform", "normal", "choice")
#: Row fields that describe how a case ran, not what it gave (left out of bit comparisons).
TIMING_FIELDS = ("wall_seconds", "code_digest")


class CampaignError(ValueError):
    """The campaign file, its cases or the campaign directory are unusable (exit status 2)."""


class Mode(str, enum.Enum):
    IN_PROCESS = "in-process"       # sitl.flight.in_process.fly_compiled (bit-identical to the byte path)
    TWO_PROCESS = "two-process"     # sitl.flight.launcher.fly_two_process: two processes over UDP


class Histories(str, enum.Enum):
    NONE = "none"
    FAILED = "failed"
    ALL = "all"


class Status(str, enum.Enum):
    OK = "ok"                # flew the whole duration
    DIVERGED = "diverged"    # stopped at the divergence bounds (sitl.flight.in_process)
    ERROR = "error"          # raised; not a finished case: flown again on resume


# ----------------------------------------------------------------------------- the file

@dataclass(frozen=True)
class Draw:
    """One random factor: ``kind`` uniform [lo, hi] | normal [mean, sd] | choice [values] | corner."""

    kind: str
    args: tuple = ()

    def sample(self, rng: np.random.Generator):
        if self.kind == "uniform":
            return float(rng.uniform(self.args[0], self.args[1]))
        if self.kind == "normal":
            return float(rng.normal(self.args[0], self.args[1]))
        if self.kind == "choice":
            return self.args[int(rng.integers(len(self.args)))]
        return [int(s) for s in rng.choice((1, -1), size=len(COEFFICIENTS))]   # corner


@dataclass(frozen=True, eq=False)
class Campaign:
    """A parsed campaign file (see the module docstring)."""

    name: str
    description: str
    source: str
    scenario_doc: dict          # the base scenario document (parsed TOML; read-only)
    scenario_source: str
    seed: int
    mode: Mode
    protocol: str               # what the HIL link carries: "state" (HIL_STATE) or "sensors" (issue 13)
    histories: Histories
    bucket_s: float
    grid: tuple                 # ((factor, (value, ...)), ...) in file order
    draws: int
    random: tuple               # ((factor, Draw), ...) in file order


@dataclass(frozen=True, eq=False)
class Case:
    index: int
    case_id: str
    factors: dict               # factor -> JSON value (str, int, float or list of int)

    def label(self, names=None) -> str:
        names = list(self.factors) if names is None else names
        return " ".join(f"{n}={format_value(self.factors[n])}" for n in names if n in self.factors)


def _is_law_path(v: str) -> bool:
    """``package.module:Name``: a law loaded by :func:`autopilot.law.load`."""
    mod, sep, name = v.partition(":")
    return bool(sep) and all(p.isidentifier() for p in mod.split(".")) and name.isidentifier()


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def check_factor(name: str, value, where: str):
    """The factor's value normalised (numbers as float); CampaignError names what is wrong."""
    head, _, rest = name.partition(".")
    if name == "controller":
        if isinstance(value, str) and _is_law_path(value):
            return value          # a law of one's own (autopilot.law.load checks it when the case is built)
        if not isinstance(value, str) or value.lower() not in CONTROLLERS:
            raise CampaignError(f"{where}: controller must be one of {', '.join(CONTROLLERS)} or "
                                f"package.module:Name, got {value!r}")
        return value.lower()
    if name == "signs":
        if (not isinstance(value, list) or len(value) != len(COEFFICIENTS)
                or any(isinstance(s, bool) or s not in (-1, 0, 1) for s in value)):
            raise CampaignError(f"{where}: signs must be six of -1, 0, 1 (order {', '.join(COEFFICIENTS)}) "
                                f"or \"corners\", got {value!r}")
        return [int(s) for s in value]
    if name == "draw":
        return int(value)
    if name == "turbulence.intensity":
        if not isinstance(value, str) or value.lower() not in INTENSITIES:
            raise CampaignError(f"{where}: turbulence.intensity must be one of {', '.join(INTENSITIES)}, "
                                f"got {value!r}")
        return value.lower()
    if name == "turbulence.seed":
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < 2**63:
            raise CampaignError(f"{where}: turbulence.seed must be an integer in [0, 2^63), got {value!r}")
        return value
    if name == "autopilot":
        if not isinstance(value, str) or value.lower() not in AUTOPILOTS:
            raise CampaignError(f"{where}: autopilot must be one of {', '.join(AUTOPILOTS)}, got {value!r}")
        return value.lower()
    parts = rest.split(".")
    known = (name in ("rate_hz", "duration_s", "uncertainty")
             or (head == "coef" and rest in COEFFICIENTS)
             or (head == "initial" and rest in _INITIAL)
             or (head == "pulse" and rest in _PULSE)
             or (head == "turbulence" and rest in _TURBULENCE)
             or (head == "wind" and rest in _WIND)
             or (head == "disturbance" and len(parts) == 2 and parts[0] in _LOOPS and parts[1] == "scale")
             or (head == "disturbance" and len(parts) == 3 and parts[0] in _LOOPS and parts[1].isdigit()
                 and parts[2] in _SINE)
             or (head == "param" and len(parts) == 1 and rest != "")
             or (head == "px4" and len(parts) == 1 and rest != ""))
    if not known:
        raise CampaignError(
            f"{where}: unknown factor {name!r}; factors are autopilot, controller, rate_hz, duration_s, uncertainty, "
            f"signs, coef.<{'|'.join(COEFFICIENTS)}>, initial.<{'|'.join(_INITIAL)}>, "
            f"pulse.<{'|'.join(_PULSE)}>, turbulence.<intensity|seed|{'|'.join(_TURBULENCE)}>, "
            f"wind.<{'|'.join(_WIND)}>, disturbance.<mu|q>.<i>.<{'|'.join(_SINE)}>, "
            "disturbance.<mu|q>.scale, param.<MAVLink name>, px4.<PX4 parameter name>")
    if not _is_number(value) or not math.isfinite(value):
        raise CampaignError(f"{where}: {name} must be a finite number, got {value!r}")
    return float(value)


def _flatten(table: dict, prefix: str, is_leaf) -> list[tuple[str, Any]]:
    out = []
    for k, v in table.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict) and not is_leaf(v):
            out += _flatten(v, name + ".", is_leaf)
        else:
            out.append((name, v))
    return out


def _axis(name: str, v, where: str) -> tuple:
    w = f"{where}.{name}"
    if name == "signs" and v == "corners":
        vals = [list(s) for s in itertools.product((1, -1), repeat=len(COEFFICIENTS))]
    elif name == "signs" and not (isinstance(v, list) and v and all(isinstance(x, list) for x in v)):
        vals = [v]
    elif isinstance(v, dict):
        lin = v.get("linspace")
        if set(v) != {"linspace"} or not (isinstance(lin, list) and len(lin) == 3 and all(map(_is_number, lin))
                                          and float(lin[2]).is_integer() and lin[2] >= 1):
            raise CampaignError(f"{w}: a table value must be {{ linspace = [first, last, count] }}, got {v!r}")
        vals = [float(x) for x in np.linspace(float(lin[0]), float(lin[1]), int(lin[2]))]
    elif isinstance(v, list):
        if not v:
            raise CampaignError(f"{w}: empty list of values")
        vals = v
    else:
        vals = [v]
    return tuple(check_factor(name, x, w) for x in vals)


def _draw(name: str, v, where: str) -> Draw:
    w = f"{where}.{name}"
    if name == "signs" and v == "corners":
        return Draw("corner")
    if not (isinstance(v, dict) and len(v) == 1 and next(iter(v)) in _DISTRIBUTIONS):
        raise CampaignError(f"{w}: a random factor is {{ uniform = [lo, hi] }}, {{ normal = [mean, sd] }} "
                            f"or {{ choice = [values] }} (signs: \"corners\"), got {v!r}")
    kind, args = next(iter(v.items()))
    if not isinstance(args, list) or not args:
        raise CampaignError(f"{w}.{kind} must be a non-empty list")
    if kind == "choice":
        return Draw(kind, tuple(check_factor(name, a, w) for a in args))
    if len(args) != 2 or not all(_is_number(a) and math.isfinite(a) for a in args):
        raise CampaignError(f"{w}.{kind} must be two finite numbers, got {args!r}")
    lo, hi = float(args[0]), float(args[1])
    if (kind == "uniform" and not lo <= hi) or (kind == "normal" and hi < 0):
        raise CampaignError(f"{w}.{kind}: need lo <= hi (uniform) or sd >= 0 (normal), got {args!r}")
    check_factor(name, lo, w)
    return Draw(kind, (lo, hi))


def _shipped_names() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files(SHIPPED).iterdir() if p.name.endswith(".toml"))


def _read_campaign_text(spec: str) -> tuple[str, str, Path | None]:
    """(text, source, directory for relative paths) of a campaign path or shipped name."""
    p = Path(spec)
    if p.is_file():
        try:
            return p.read_text(), str(p), p.resolve().parent
        except OSError as exc:
            raise CampaignError(f"cannot read campaign {p}: {exc.strerror}") from None
    name = spec[:-5] if spec.endswith(".toml") else spec
    if "/" not in name and os.sep not in name and name in _shipped_names():
        return resources.files(SHIPPED).joinpath(f"{name}.toml").read_text(), f"<package>/{name}.toml", None
    raise CampaignError(f"no campaign file {spec!r} and no shipped campaign of that name "
                        f"(shipped: {', '.join(_shipped_names())})")


def _scenario_doc(ref: str | None, base_dir: Path | None) -> tuple[dict, str]:
    from sitl import scenario as scn

    if ref is None:
        ref = scn.DEFAULT_SCENARIO
    p = Path(ref)
    if not p.is_absolute() and base_dir is not None:
        p = base_dir / p
    if p.is_file():
        text, source = p.read_text(), str(p)
    elif "/" not in ref and resources.files("sitl.scenarios").joinpath(ref).is_file():
        text, source = resources.files("sitl.scenarios").joinpath(ref).read_text(), f"<package>/{ref}"
    else:
        raise CampaignError(f"campaign.scenario: no scenario file {ref!r} (relative to the campaign file) "
                            "and no shipped scenario of that name")
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CampaignError(f"{source}: not valid TOML: {exc}") from None
    scn.from_dict(doc, source)      # validates the base scenario (ScenarioError: exit 2)
    return doc, source


def load_campaign(spec: str) -> Campaign:
    """Parse and check a campaign file (path, or the name of a shipped campaign)."""
    text, source, base_dir = _read_campaign_text(spec)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CampaignError(f"{source}: not valid TOML: {exc}") from None
    return from_dict(doc, source, base_dir)


def from_dict(doc: dict, source: str = "<dict>", base_dir: Path | None = None) -> Campaign:
    from sitl.scenario import _check_keys

    _check_keys(doc, {"campaign", "grid", "random"}, source, CampaignError)
    for k in ("campaign", "grid", "random"):
        if not isinstance(doc.get(k, {}), dict):
            raise CampaignError(f"{source}: [{k}] must be a table")
    meta = doc.get("campaign", {})
    _check_keys(meta, {"name", "description", "scenario", "seed", "mode", "protocol", "histories",
                       "envelope_bucket_s"},
                f"{source}: [campaign]", CampaignError)

    def get(key, default, kind):
        v = meta.get(key, default)
        if kind is int and (isinstance(v, bool) or not isinstance(v, int)):
            raise CampaignError(f"{source}: campaign.{key} must be an integer, got {v!r}")
        if kind is float and (not _is_number(v) or not math.isfinite(v)):
            raise CampaignError(f"{source}: campaign.{key} must be a number, got {v!r}")
        if kind is str and not isinstance(v, str):
            raise CampaignError(f"{source}: campaign.{key} must be a string, got {v!r}")
        return kind(v)

    name = get("name", Path(source).stem, str)
    if not name or any(c in name for c in "/\\") or name.startswith("."):
        raise CampaignError(f"{source}: campaign.name {name!r} must be a plain name (used for the directory)")
    seed = get("seed", 0, int)
    if seed < 0:
        raise CampaignError(f"{source}: campaign.seed must be >= 0, got {seed}")
    try:
        mode = Mode(get("mode", Mode.IN_PROCESS.value, str))
        histories = Histories(get("histories", Histories.NONE.value, str))
        protocol = get("protocol", PROTOCOLS[0], str)
        if protocol not in PROTOCOLS:
            raise ValueError(f"{protocol!r} is not a valid protocol")
    except ValueError as exc:
        raise CampaignError(f"{source}: {exc} (mode: in-process | two-process; "
                            "protocol: state | sensors; histories: none | failed | all)") from None
    bucket_s = get("envelope_bucket_s", 0.2, float)
    if not 1e-3 <= bucket_s <= 1e3:
        raise CampaignError(f"{source}: campaign.envelope_bucket_s must be in [0.001, 1000] s, got {bucket_s}")
    scenario_ref = meta.get("scenario")
    if scenario_ref is not None and not isinstance(scenario_ref, str):
        raise CampaignError(f"{source}: campaign.scenario must be a file name")
    scenario_doc, scenario_source = _scenario_doc(scenario_ref, base_dir)

    grid = tuple((n, _axis(n, v, "grid"))
                 for n, v in _flatten(doc.get("grid", {}), "", lambda d: set(d) == {"linspace"}))
    rnd = dict(doc.get("random", {}))
    draws = rnd.pop("draws", 0)
    if isinstance(draws, bool) or not isinstance(draws, int) or draws < 0:
        raise CampaignError(f"{source}: random.draws must be an integer >= 0, got {draws!r}")
    random = []
    for n, v in _flatten(rnd, "", lambda d: len(d) == 1 and next(iter(d)) in _DISTRIBUTIONS):
        names = [f"coef.{c}" for c in COEFFICIENTS] if n == "coef" else [n]
        random += [(m, _draw(m, v, "random")) for m in names]
    names = [n for n, _ in grid] + [n for n, _ in random]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise CampaignError(f"{source}: factor(s) {dup} set more than once (grid and random)")
    if random and not draws:
        raise CampaignError(f"{source}: random factors given but random.draws = 0")
    if draws and not random:
        raise CampaignError(f"{source}: random.draws = {draws} but no random factor to draw")
    return Campaign(name=name, description=get("description", "", str), source=source,
                    scenario_doc=scenario_doc, scenario_source=scenario_source, seed=seed, mode=mode,
                    protocol=protocol, histories=histories, bucket_s=bucket_s, grid=grid, draws=draws,
                    random=tuple(random))


def with_controllers(c: Campaign, controllers: list[str]) -> Campaign:
    """``c`` with its controller axis replaced by ``controllers`` (``campaign --controller``:
    eso, acfb, pid or package.module:Name each), in place in the grid's order (appended if
    the file has none)."""
    import dataclasses

    values = tuple(check_factor("controller", v, "--controller") for v in controllers)
    names = [n for n, _ in c.grid]
    if "controller" in names:
        grid = tuple((n, values if n == "controller" else v) for n, v in c.grid)
    else:
        grid = (("controller", values),) + c.grid
    return dataclasses.replace(c, grid=grid)


def with_duration(c: Campaign, duration_s: float) -> Campaign:
    """``c`` with every case flying ``duration_s`` [s] (``campaign --duration``): a grid axis
    ``duration_s`` of one value in place of the file's (a factor: the cases get ids of their own)."""
    import dataclasses

    value = check_factor("duration_s", duration_s, "--duration")
    if not value > 0:
        raise CampaignError(f"--duration must be > 0 s, got {duration_s!r}")
    grid = tuple((n, v) for n, v in c.grid if n != "duration_s") + (("duration_s", (value,)),)
    return dataclasses.replace(c, grid=grid)
