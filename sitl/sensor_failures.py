"""Sensor failures with PX4's vocabulary (issue 21, item 2): sans-IO, seeded, on simulated time.

MAV_CMD_INJECT_FAILURE (#420: param1 FAILURE_UNIT, param2 FAILURE_TYPE, param3 instance,
0 = all) and the scenario's ``[[failures]]`` timeline both land here, in the simulator,
where the sensors are: :class:`SensorFailures` takes each step's readings (the HIL_SENSOR
vector ``IMU_*`` and the HIL_GPS vector ``GPS_*`` of :mod:`sitl.sensors`, SI) and gives back
what the failed sensors report. PX4 does the same in its simulator module
(src/modules/simulation/simulator_mavlink/SimulatorMavlink.cpp, v1.14,
``check_failure_injections`` and ``handle_message_hil_sensor``): OFF stops publishing a
sensor (``_gps_blocked``, ``_baro_blocked``, ...), STUCK publishes its last value again
(``_last_accel``, ``_last_baro_pressure``), OK restores it; PX4 implements OFF and STUCK for
gyro, accel, mag and baro, OFF for GPS and airspeed, and answers the rest UNSUPPORTED.
We implement every type of MAVLink's FAILURE_TYPE for every sensor unit, defined as follows
(the ones PX4 leaves open are our definitions, documented in docs/sensor-failures.md):

* OK: the sensor is healthy again (a failure also ends after its ``duration_s``).
* OFF: not published. HIL_SENSOR: the unit's ``fields_updated`` bits are cleared and its
  fields hold their value at the onset (a receiver sees no new sample); HIL_GPS: not sent.
* STUCK: the value at the onset, published as new every sample (PX4's ``_last_*``).
* GARBAGE: uniform random values over the sensor's range (:data:`GARBAGE_RANGE`).
* WRONG: consistently wrong, ``scale`` × value + ``offset`` (:data:`WRONG`).
* SLOW: one sample in ``slow_factor`` published (the others as OFF).
* DELAYED: the sample of ``delay_s`` ago (from the onset: before ``delay_s`` has passed,
  the onset's sample), published as new.
* INTERMITTENT: each sample dropped (as OFF) with probability ``drop_probability``.

The failure model is its own numpy stream, the fourth child of ``SeedSequence([sensors]
seed)`` (the sensor suite takes the first three), so a flight with failures is
deterministic and the healthy sensors' noise does not change. Only instance 0 (all) and 1
exist: the simulated aircraft has one of each sensor.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from sitl.aircraft import P_V
from sitl.link import hil
from sitl.link.failure_command import (
    MAV_CMD_INJECT_FAILURE,
    FailureType,
    FailureUnit,
    decode_inject,
    encode_inject,
)
from sitl.plant import TRUTH_FX, TRUTH_FZ, truth
from sitl.sensors import isa_altitude_m, sense_step, sensor_row_into

UNITS = {u.key: u for u in FailureUnit}
TYPES = {t.key: t for t in FailureType}

#: HIL_SENSOR fields and fields_updated bits of each IMU-borne unit (GPS is its own message).
FIELDS = {
    FailureUnit.GYRO: (slice(hil.IMU_GX, hil.IMU_GX + 3), hil.UPDATED_GYRO),
    FailureUnit.ACCEL: (slice(hil.IMU_AX, hil.IMU_AX + 3), hil.UPDATED_ACCEL),
    FailureUnit.MAG: (slice(hil.IMU_MX, hil.IMU_MX + 3), hil.UPDATED_MAG),
    FailureUnit.BARO: (slice(hil.IMU_P_ABS_PA, hil.IMU_P_ABS_PA + 1), hil.UPDATED_BARO),
    FailureUnit.AIRSPEED: (slice(hil.IMU_P_DIFF_PA, hil.IMU_P_DIFF_PA + 1), hil.UPDATED_DIFF_PRESSURE),
}

#: GARBAGE: uniform over (low, high) per field [SI]: gyro ±1000 °/s (MPU-6000 FS_SEL 2; the
#: receive path refuses more than 20 rad/s), accel ±16 g (PX4's ACCEL_FIFO_RANGE), mag ±8 G
#: (HMC5883L), baro 10-1200 mbar (MS5611), airspeed ±1 psi (MS4525DO); GPS anywhere on the
#: Earth, 0-9000 m, ±100 m/s per axis.
GARBAGE_RANGE = {
    FailureUnit.GYRO: (-1000.0 * math.pi / 180.0, 1000.0 * math.pi / 180.0),
    FailureUnit.ACCEL: (-16.0 * hil.G0_M_S2, 16.0 * hil.G0_M_S2),
    FailureUnit.MAG: (-8.0, 8.0),
    FailureUnit.BARO: (1000.0, 120000.0),
    FailureUnit.AIRSPEED: (-6894.76, 6894.76),
}
GPS_GARBAGE = ((-90.0, 90.0), (-180.0, 180.0), (0.0, 9000.0), (-100.0, 100.0))

#: WRONG defaults (scale, offset) [SI, per field]: gyro +0.1 rad/s, accel +1 m/s², mag ×1.5,
#: baro −2.4 hPa (≈ +20 m of pressure altitude at 350 m), airspeed ×0.5, GPS +50 m of
#: altitude (lat/lon/velocity unchanged).
WRONG = {
    FailureUnit.GYRO: (1.0, 0.1),
    FailureUnit.ACCEL: (1.0, 1.0),
    FailureUnit.MAG: (1.5, 0.0),
    FailureUnit.BARO: (1.0, -240.0),
    FailureUnit.AIRSPEED: (0.5, 0.0),
    FailureUnit.GPS: (1.0, 50.0),
}
SLOW_FACTOR = 10  # SLOW: one sample in this many
DELAY_S = 0.5  # DELAYED: age of what is published [s]
DROP_PROBABILITY = 0.5  # INTERMITTENT: chance of each sample being dropped


@dataclass(frozen=True)
class Failure:
    """One entry of the timeline: from ``t_s`` [s of simulated time] ``unit`` fails as
    ``type`` for ``duration_s`` (inf: to the end); ``instance`` 0 = all, 1 = the first.
    ``scale``/``offset`` (WRONG), ``slow_factor`` (SLOW), ``delay_s`` (DELAYED) and
    ``drop_probability`` (INTERMITTENT) override the type's default."""

    t_s: float
    unit: FailureUnit
    type: FailureType
    duration_s: float = math.inf
    instance: int = 0
    scale: float | None = None
    offset: float | None = None
    slow_factor: int = SLOW_FACTOR
    delay_s: float = DELAY_S
    drop_probability: float = DROP_PROBABILITY

    def __post_init__(self) -> None:
        if not (math.isfinite(self.t_s) and self.t_s >= 0.0):
            raise ValueError(f"t_s must be a finite time >= 0 s, got {self.t_s!r}")
        if not self.duration_s > 0.0:
            raise ValueError(f"duration_s must be > 0 s, got {self.duration_s!r}")
        if self.instance not in (0, 1):
            raise ValueError(
                f"instance must be 0 (all) or 1 (the aircraft has one {self.unit.key}), got {self.instance!r}"
            )
        if not (isinstance(self.slow_factor, int) and self.slow_factor >= 2):
            raise ValueError(f"slow_factor must be an integer >= 2, got {self.slow_factor!r}")
        if not 0.0 < self.delay_s <= 10.0:
            raise ValueError(f"delay_s must be in (0, 10] s, got {self.delay_s!r}")
        if not 0.0 < self.drop_probability <= 1.0:
            raise ValueError(f"drop_probability must be in (0, 1], got {self.drop_probability!r}")
        for name in ("scale", "offset"):
            v = getattr(self, name)
            if v is not None and not math.isfinite(v):
                raise ValueError(f"{name} must be finite, got {v!r}")

    def describe(self) -> dict:
        return {
            "t_s": self.t_s,
            "unit": self.unit.key,
            "type": self.type.key,
            "duration_s": None if math.isinf(self.duration_s) else self.duration_s,
            "instance": self.instance,
        }


_KEYS = {
    "t_s",
    "t",
    "unit",
    "type",
    "duration_s",
    "instance",
    "scale",
    "offset",
    "slow_factor",
    "delay_s",
    "drop_probability",
}


def parse_failures(rows) -> tuple[Failure, ...]:
    """The scenario's ``[[failures]]`` array → Failures sorted by time; ValueError names the
    entry and key at fault (``t`` is accepted for ``t_s``, as issue 21 writes it)."""
    if not isinstance(rows, list):
        raise ValueError("failures must be an array of tables ([[failures]])")
    out = []
    for i, r in enumerate(rows):
        w = f"failures[{i}]"
        if not isinstance(r, dict):
            raise ValueError(f"{w} must be a table")
        unknown = sorted(set(r) - _KEYS)
        if unknown:
            raise ValueError(f"{w}: unknown key(s) {', '.join(unknown)} (allowed: {', '.join(sorted(_KEYS))})")
        if ("t_s" in r) == ("t" in r):
            raise ValueError(f"{w} needs t_s (or t), once")
        for key, table in (("unit", UNITS), ("type", TYPES)):
            v = r.get(key)
            if not isinstance(v, str) or v.lower() not in table:
                raise ValueError(f"{w}.{key} must be one of {', '.join(table)}, got {v!r}")
        kw = {}
        for key in ("t_s", "t", "duration_s", "scale", "offset", "delay_s", "drop_probability"):
            if key in r:
                v = r[key]
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    raise ValueError(f"{w}.{key} must be a number, got {v!r}")
                kw["t_s" if key == "t" else key] = float(v)
        for key in ("instance", "slow_factor"):
            if key in r:
                v = r[key]
                if isinstance(v, bool) or not isinstance(v, int):
                    raise ValueError(f"{w}.{key} must be an integer, got {v!r}")
                kw[key] = v
        try:
            out.append(Failure(unit=UNITS[r["unit"].lower()], type=TYPES[r["type"].lower()], **kw))
        except ValueError as exc:
            raise ValueError(f"{w}: {exc}") from None
    return tuple(sorted(out, key=lambda f: f.t_s))


class _Active:
    """A unit's failure in force: its definition, onset and what it remembers."""

    def __init__(self, f: Failure, t_us: int, source: str) -> None:
        self.f = f
        self.since_us = t_us
        self.until_us = math.inf if math.isinf(f.duration_s) else t_us + int(round(f.duration_s * 1e6))
        self.source = source
        self.held: np.ndarray | None = None  # the onset's sample (OFF, STUCK, DELAYED's start)
        self.past: deque = deque()  # DELAYED: (t_us, sample) since the onset
        self.count = 0  # SLOW: samples seen
        self.reported: np.ndarray | None = None  # the value last reported (held between samples)


class SensorFailures:
    """The failures of one flight, stepped on simulated time (no clock, no I/O).

    ``timeline``: the scenario's :class:`Failure` entries; ``seed``: the ``[sensors]`` seed.
    :meth:`inject` takes a MAV_CMD_INJECT_FAILURE (effective from the next sample);
    :meth:`engaged` says whether a failure is in force at ``t_us`` (the simulator's healthy
    steps never come here, so a flight without failures is the one of before, bit for bit);
    :meth:`apply` turns one step's readings into what the failed sensors report.
    ``log``: every start and end, for the run directory's ``failures.json``."""

    def __init__(self, timeline: tuple[Failure, ...] = (), seed: int = 0) -> None:
        self.timeline = list(timeline)
        self._next = 0  # timeline entries started so far
        self.active: dict[FailureUnit, _Active] = {}
        self._pending: list[tuple[Failure, str]] = []
        self.rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(4)[3])
        self.log: list[dict] = []

    def inject(self, unit: int, ftype: int, instance: int = 0, source: str = "command") -> str | None:
        """MAV_CMD_INJECT_FAILURE (param1 unit, param2 type, param3 instance): None when taken
        (from the next sample, until OK), else why not (a unit, type or instance we lack)."""
        try:
            f = Failure(0.0, FailureUnit(int(unit)), FailureType(int(ftype)), instance=int(instance))
        except ValueError as exc:
            return f"unit {unit}, type {ftype}, instance {instance}: {exc}"
        self._pending.append((f, source))
        return None

    def engaged(self, t_us: int) -> bool:
        """Start and end what is due at ``t_us`` [µs]; True if a failure is in force."""
        while self._next < len(self.timeline) and self.timeline[self._next].t_s * 1e6 <= t_us + 0.5:
            self._start(self.timeline[self._next], t_us, "scenario")
            self._next += 1
        for f, source in self._pending:
            self._start(f, t_us, source)
        self._pending.clear()
        for unit in [u for u, a in self.active.items() if t_us >= a.until_us]:
            self._end(unit, t_us, "duration over")
        return bool(self.active)

    def _start(self, f: Failure, t_us: int, source: str) -> None:
        if f.unit in self.active:
            self._end(f.unit, t_us, f"replaced by {f.type.key}")
        if f.type is FailureType.OK:
            self.log.append({"t_s": t_us * 1e-6, "unit": f.unit.key, "type": "ok", "event": "ok", "source": source})
            return
        self.active[f.unit] = _Active(f, t_us, source)
        self.log.append(
            {
                "t_s": t_us * 1e-6,
                "unit": f.unit.key,
                "type": f.type.key,
                "event": "start",
                "source": source,
                "duration_s": None if math.isinf(f.duration_s) else f.duration_s,
            }
        )

    def _end(self, unit: FailureUnit, t_us: int, why: str) -> None:
        a = self.active.pop(unit)
        self.log.append(
            {"t_s": t_us * 1e-6, "unit": unit.key, "type": a.f.type.key, "event": "end", "source": a.source, "why": why}
        )

    def apply(self, t_us: int, imu: np.ndarray, gps: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        """What the sensors report at ``t_us``: ``imu`` (HIL_SENSOR vector) and ``gps`` (the
        HIL_GPS vector, None when no fix is due) after the failures in force (copies)."""
        imu = imu.copy()
        for unit, a in self.active.items():
            if unit is FailureUnit.GPS:
                if gps is not None:
                    gps = self._gps(a, t_us, gps.copy())
                continue
            sl, bits = FIELDS[unit]
            if not int(imu[hil.IMU_FIELDS]) & bits:  # not due (its own rate): hold what was reported
                if a.held is None:
                    a.held = imu[sl].copy()
                value = a.reported if a.reported is not None else imu[sl]
                new = False
            else:
                value, new = self._sample(a, unit, t_us, imu[sl].copy())
                a.reported = np.array(value, dtype=np.float64)
            imu[sl] = value
            if unit is FailureUnit.BARO:  # the pressure altitude is of the pressure reported
                imu[hil.IMU_ALT_M] = isa_altitude_m(float(value[0]))
            if not new:
                imu[hil.IMU_FIELDS] = float(int(imu[hil.IMU_FIELDS]) & ~bits)
        return imu, gps

    def _sample(self, a: _Active, unit: FailureUnit, t_us: int, v: np.ndarray) -> tuple[np.ndarray, bool]:
        """(value, published as new) of one unit's fields under failure ``a``."""
        t = a.f.type
        if a.held is None:
            a.held = v.copy()
        if t is FailureType.OFF:
            return a.held, False
        if t is FailureType.STUCK:
            return a.held, True
        if t is FailureType.GARBAGE:
            lo, hi = GARBAGE_RANGE[unit]
            return self.rng.uniform(lo, hi, v.size), True
        if t is FailureType.WRONG:
            scale, offset = WRONG[unit]
            return (a.f.scale if a.f.scale is not None else scale) * v + (
                a.f.offset if a.f.offset is not None else offset
            ), True
        if t is FailureType.SLOW:
            a.count += 1
            if (a.count - 1) % a.f.slow_factor == 0:
                a.held = v.copy()
                return v, True
            return a.held, False
        if t is FailureType.DELAYED:
            return self._delayed(a, t_us, v), True
        # INTERMITTENT
        if self.rng.random() < a.f.drop_probability:
            return a.held, False
        a.held = v.copy()
        return v, True

    @staticmethod
    def _delayed(a: _Active, t_us: int, v: np.ndarray) -> np.ndarray:
        """The sample of ``delay_s`` before ``t_us`` (the onset's until then)."""
        a.past.append((t_us, v))
        due = t_us - int(round(a.f.delay_s * 1e6))
        while len(a.past) > 1 and a.past[1][0] <= due:
            a.past.popleft()
        return a.past[0][1]

    def _gps(self, a: _Active, t_us: int, g: np.ndarray) -> np.ndarray | None:
        """A fix under failure ``a``: None when not sent (OFF, a SLOW or INTERMITTENT drop)."""
        t = a.f.type
        if t is FailureType.OFF:
            return None
        if t is FailureType.STUCK:
            if a.held is None:
                a.held = g.copy()
            return a.held.copy()
        if t is FailureType.GARBAGE:
            for i, (lo, hi) in zip((hil.GPS_LAT_DEG, hil.GPS_LON_DEG, hil.GPS_ALT_M), GPS_GARBAGE[:3], strict=True):
                g[i] = self.rng.uniform(lo, hi)
            g[hil.GPS_VN : hil.GPS_VD + 1] = self.rng.uniform(*GPS_GARBAGE[3], 3)
            return g
        if t is FailureType.WRONG:
            scale, offset = WRONG[FailureUnit.GPS]
            s = a.f.scale if a.f.scale is not None else scale
            o = a.f.offset if a.f.offset is not None else offset
            g[hil.GPS_ALT_M] = s * g[hil.GPS_ALT_M] + o
            return g
        if t is FailureType.SLOW:
            a.count += 1
            return g if (a.count - 1) % a.f.slow_factor == 0 else None
        if t is FailureType.DELAYED:
            return self._delayed(a, t_us, g).copy()
        return None if self.rng.random() < a.f.drop_probability else g

    def report(self) -> dict:
        """The timeline and what happened (``failures.json``'s ``injected`` part)."""
        return {
            "timeline": [f.describe() for f in self.timeline],
            "events": list(self.log),
            "in_force": [u.key for u in self.active],
        }


__all__ = [
    "MAV_CMD_INJECT_FAILURE",
    "FailureUnit",
    "FailureType",
    "Failure",
    "SensorFailures",
    "parse_failures",
    "encode_inject",
    "decode_inject",
    "sense_failing",
    "UNITS",
    "TYPES",
    "FIELDS",
    "GARBAGE_RANGE",
    "WRONG",
    "SLOW_FACTOR",
    "DELAY_S",
    "DROP_PROBABILITY",
]


def sense_failing(sim, t_us: int, k: int, z: np.ndarray, zg: np.ndarray, gps_due: bool, fields: int) -> tuple[int, int]:
    """:func:`sitl.simulator.sim_sense_sensors` for a step with a failure in force: the same
    readings (:func:`sitl.sensors.sense_step`, the same draws, sensor state and sensors new in
    ``fields``), then ``sim.failures.apply``, then framed into the simulator core ``sim``'s
    buffers (HIL_GPS first when one is sent) and recorded in its sensors row k. Returns
    (HIL_SENSOR length, HIL_GPS length or 0)."""
    su = sim.suite
    tr = truth(t_us * 1e-6, sim.x, sim.u, sim.p, sim.w, sim.pn)
    imu, gps = sense_step(
        su.ps,
        su.state,
        su.ring,
        z,
        zg,
        k,
        gps_due,
        su.latency_steps,
        sim.x,
        tr[TRUTH_FX],
        tr[TRUTH_FZ],
        sim.p[P_V],
        sim.geo,
        sim.period_us * 1e-6,
        fields,
    )
    imu, gps = sim.failures.apply(t_us, imu, gps if gps_due else None)
    sent = gps is not None
    sensor_row_into(sim.sensor_rows[k], t_us, imu, gps if sent else su.last_gps.copy(), sent, su.last_gps)
    seq, n_gps = sim.frames_framed, 0
    if gps is not None:
        n_gps = hil.gps_frame_into(sim._buf_gps, t_us, gps, 0, 0, seq, sim.sysid, sim.compid, sim._ids[3])
        seq += 1
    return hil.sensor_frame_into(sim._buf, t_us, imu, 0, seq, sim.sysid, sim.compid, sim._ids[3]), n_gps
