"""Sensor health of the autopilot in sensors mode (issue 21, item 2): what the INS can notice
of a failed sensor, and what it stops fusing (sans-IO, on the samples' own time).

Checks, per HIL_SENSOR sample and HIL_GPS fix, in the spirit of PX4's DataValidator
(src/modules/sensors/data_validator/DataValidator.cpp, v1.14: a timeout, a value stuck for
VALUE_EQUAL_COUNT_DEFAULT = 100 samples) and EKF2's innovation gates (EKF2_BARO_GATE,
EKF2_GPS_P_GATE, EKF2_GPS_V_GATE: 5 σ):

* timeout: no new sample of a unit (its ``fields_updated`` bits clear) for
  :data:`TIMEOUT_S`, no HIL_GPS fix for GPS_TIMEOUT_S → "off";
* stuck: the unit's fields bit-for-bit equal for :data:`STUCK_SAMPLES` samples in a row
  (3 fixes for GPS) in a sensor that has shown its noise: real sensors have noise → "stuck".
  The check arms once the sample-to-sample change of the first field has flipped sign in
  more than :data:`NOISY_FLIPS` of the samples (an exponential average over ~100): a
  noiseless simulated sensor changes smoothly or not at all and is never called stuck;
* implausible: |specific force| beyond :data:`ACCEL_MAX_M_S2` or |rate| beyond
  :data:`GYRO_MAX_RAD_S` on any axis (this airframe flies within 2 g and 60 °/s) → "implausible";
* innovation: a barometer sample with |z − ĥ − b̂| > GATE_SIGMA √(P + R) is not fused (the
  sample reaches the INS with its baro bits cleared); GPS altitude or vertical speed beyond
  the same gate: the fix is not fused. :data:`REJECTS_UNHEALTHY` in a row → "innovation".

An unhealthy barometer is not fused at all (the height comes from the IMU and the GPS
altitude); without GPS the INS keeps its barometric height and inertial velocity. A unit is
healthy again after :data:`RECOVER_S` of good samples. Healthy flights do not change: a
sample is gated only when its innovation is beyond 5 σ (none in the paper flight:
tests/test_sensor_failures.py). ``events``: every change, for STATUSTEXT and
``failures.json``; :meth:`health_bits`: SYS_STATUS ``onboard_control_sensors_health``.
"""

from __future__ import annotations

import numpy as np
from pymavlink.dialects.v20 import common as mav

from autopilot import ins
from sitl.link import hil

UNITS = ("gyro", "accel", "mag", "baro", "airspeed", "gps")
#: SYS_STATUS sensor bit of each unit.
SENSOR_BIT = {
    "gyro": mav.MAV_SYS_STATUS_SENSOR_3D_GYRO,
    "accel": mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL,
    "mag": mav.MAV_SYS_STATUS_SENSOR_3D_MAG,
    "baro": mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE,
    "airspeed": mav.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE,
    "gps": mav.MAV_SYS_STATUS_SENSOR_GPS,
}
ALL_BITS = sum(SENSOR_BIT.values())
_IMU = {
    "gyro": (hil.IMU_GX, 3, hil.UPDATED_GYRO),
    "accel": (hil.IMU_AX, 3, hil.UPDATED_ACCEL),
    "mag": (hil.IMU_MX, 3, hil.UPDATED_MAG),
    "baro": (hil.IMU_P_ABS_PA, 1, hil.UPDATED_BARO),
    "airspeed": (hil.IMU_P_DIFF_PA, 1, hil.UPDATED_DIFF_PRESSURE),
}
TIMEOUT_S = 0.2
GPS_TIMEOUT_S = 0.5  # 5 fixes at 10 Hz
STUCK_SAMPLES = 100  # PX4 DataValidator VALUE_EQUAL_COUNT_DEFAULT
NOISY_FLIPS = 0.3  # white noise flips the sign of its differences 2 samples in 3
GPS_STUCK_FIXES = 3
ACCEL_MAX_M_S2 = 6.0 * hil.G0_M_S2
GYRO_MAX_RAD_S = 5.0
GATE_SIGMA = 5.0
REJECTS_UNHEALTHY = 10  # baro samples (10 ms) or GPS fixes (1 s) gated in a row
RECOVER_S = 1.0


class SensorHealth:
    """Health of each sensor unit from the samples the autopilot receives (module docstring)."""

    def __init__(self) -> None:
        self.reason: dict[str, str | None] = dict.fromkeys(UNITS)  # None: healthy
        self.last_new_us = dict.fromkeys(UNITS, -1)
        self.last: dict[str, tuple | None] = dict.fromkeys(UNITS)
        self.same = dict.fromkeys(UNITS, 0)
        self.diff = dict.fromkeys(UNITS, 0.0)  # last change of the first field
        self.flips = dict.fromkeys(UNITS, 0.0)  # average rate of sign flips of that change
        self.noisy = dict.fromkeys(UNITS, False)  # the stuck check is armed
        self.rejects = dict.fromkeys(UNITS, 0)
        self.good_since_us: dict[str, int | None] = dict.fromkeys(UNITS)
        self.events: list[dict] = []  # every change: t_s, unit, healthy, reason
        self.pending: list[str] = []  # event lines for the core's log, drained by the core
        self.gated = {"baro": 0, "gps": 0}  # samples not fused by the innovation gates

    def health_bits(self) -> int:
        """SYS_STATUS onboard_control_sensors_health bits of the sensor units."""
        return sum(SENSOR_BIT[u] for u in UNITS if self.reason[u] is None)

    def _set(self, unit: str, t_us: int, reason: str | None) -> None:
        if reason is not None:
            self.good_since_us[unit] = None
            if self.reason[unit] is None:
                self.reason[unit] = reason
                self._change(unit, t_us, reason)
            return
        if self.reason[unit] is None:
            return
        if self.good_since_us[unit] is None:
            self.good_since_us[unit] = t_us
        elif t_us - self.good_since_us[unit] >= RECOVER_S * 1e6:
            self.reason[unit] = None
            self._change(unit, t_us, None)

    def _change(self, unit: str, t_us: int, reason: str | None) -> None:
        what = {"off": "no data", "stuck": "stuck", "implausible": "implausible", "innovation": "innovations rejected"}
        if reason is None:
            text = f"{unit} healthy again"
        elif unit == "gps":
            text = f"GPS {what[reason]}: height from baro, velocity from IMU"
        elif unit == "baro":
            text = f"baro {what[reason]}: not fused, height from IMU + GPS"
        else:
            text = f"{unit} {what[reason]}"
        self.events.append(
            {"t_s": t_us * 1e-6, "unit": unit, "healthy": reason is None, "reason": reason, "text": text}
        )
        self.pending.append(f"sensor health at t={t_us * 1e-6:.3f} s: {text}")

    def on_sample(self, t_us: int, v: np.ndarray, s_ins: np.ndarray, p_ins: np.ndarray) -> np.ndarray:
        """A HIL_SENSOR sample ``v`` (IMU_* layout) before it is fused: the checks; returns the
        sample to fuse (baro bits cleared when the barometer is unhealthy or gated)."""
        bits = int(v[hil.IMU_FIELDS])
        for unit, (i0, n, ubits) in _IMU.items():
            if bits & ubits:
                self.last_new_us[unit] = t_us
                vals = tuple(v[i0 : i0 + n].tolist())
                self.same[unit] = self.same[unit] + 1 if vals == self.last[unit] else 0
                last = self.last[unit]
                if last is not None and not self.noisy[unit]:
                    d = vals[0] - last[0]
                    self.flips[unit] = 0.99 * self.flips[unit] + (0.01 if d * self.diff[unit] < 0.0 else 0.0)
                    self.diff[unit] = d if d != 0.0 else self.diff[unit]
                    self.noisy[unit] = self.flips[unit] > NOISY_FLIPS
                self.last[unit] = vals
                reason = None
                if self.same[unit] >= STUCK_SAMPLES and self.noisy[unit]:
                    reason = "stuck"
                elif unit == "accel" and max(abs(x) for x in vals) > ACCEL_MAX_M_S2:
                    reason = "implausible"
                elif unit == "gyro" and max(abs(x) for x in vals) > GYRO_MAX_RAD_S:
                    reason = "implausible"
                elif unit == "baro" and self.reason["baro"] == "innovation" and self.rejects["baro"]:
                    reason = "innovation"
                self._set(unit, t_us, reason)
            elif self.last_new_us[unit] >= 0 and t_us - self.last_new_us[unit] > TIMEOUT_S * 1e6:
                self._set(unit, t_us, "off")
        if self.last_new_us["gps"] >= 0 and t_us - self.last_new_us["gps"] > GPS_TIMEOUT_S * 1e6:
            self._set("gps", t_us, "off")
        if bits & hil.UPDATED_BARO and s_ins[ins.S_INIT] != 0.0:
            if self.reason["baro"] in ("stuck", "off", "implausible") or not self._baro_ok(t_us, v, s_ins, p_ins):
                v = v.copy()
                v[hil.IMU_FIELDS] = float(bits & ~hil.UPDATED_BARO)
        return v

    def _baro_ok(self, t_us: int, v: np.ndarray, s: np.ndarray, p: np.ndarray) -> bool:
        """The barometer's innovation within the gate (:func:`autopilot.ins.ins_imu`'s update)."""
        pm = s[ins.S_P : ins.S_P + ins.N_X * ins.N_X]
        n = ins.N_X
        hh, hb, bb = pm[ins.X_H * n + ins.X_H], pm[ins.X_H * n + ins.X_BB], pm[ins.X_BB * n + ins.X_BB]
        z = v[hil.IMU_ALT_M] - p[ins.P_BARO_TAU] * s[ins.X_VD]
        nu = z - s[ins.X_H] - s[ins.X_BB]
        ok = nu * nu <= GATE_SIGMA**2 * (hh + 2.0 * hb + bb + p[ins.P_BARO_NSE] ** 2)
        return self._gate("baro", t_us, ok)

    def _gate(self, unit: str, t_us: int, ok: bool) -> bool:
        if ok:
            self.rejects[unit] = 0
            return True
        self.gated[unit] += 1
        self.rejects[unit] += 1
        if self.rejects[unit] >= REJECTS_UNHEALTHY:
            self._set(unit, t_us, "innovation")
        return False

    def on_gps(self, t_us: int, g: np.ndarray, s: np.ndarray, p: np.ndarray, period_s: float) -> bool:
        """A HIL_GPS fix: the checks; True when it is to be fused."""
        self.last_new_us["gps"] = t_us
        vals = (g[hil.GPS_LAT_DEG], g[hil.GPS_LON_DEG], g[hil.GPS_ALT_M], g[hil.GPS_VD])
        self.same["gps"] = self.same["gps"] + 1 if vals == self.last["gps"] else 0
        self.last["gps"] = vals
        if self.same["gps"] >= GPS_STUCK_FIXES - 1:
            self._set("gps", t_us, "stuck")
            return False
        if s[ins.S_INIT] == 0.0 or s[ins.S_VEL_ALIGNED] == 0.0:
            self._set("gps", t_us, None)
            return True
        back = min(int(round(p[ins.P_GPS_DELAY] / period_s)), ins.RING - 1, int(s[ins.S_K]))
        past = ins.delayed(s, back)
        pm = s[ins.S_P : ins.S_P + ins.N_X * ins.N_X]
        r_alt = max(g[hil.GPS_EPV_M], p[ins.P_GPS_ALT_NSE]) ** 2
        r_v = p[ins.P_GPS_VEL_NSE] ** 2
        nu_h = g[hil.GPS_ALT_M] - past[ins.R_H]
        nu_v = g[hil.GPS_VD] - past[ins.R_VD]
        ok = nu_h * nu_h <= GATE_SIGMA**2 * (
            pm[ins.X_H * ins.N_X + ins.X_H] + r_alt
        ) and nu_v * nu_v <= GATE_SIGMA**2 * (pm[ins.X_VD * ins.N_X + ins.X_VD] + r_v)
        ok = self._gate("gps", t_us, ok)
        if ok and self.reason["gps"] in ("off", "stuck", "innovation"):
            self._set("gps", t_us, None)
        return ok

    def report(self) -> dict:
        return {
            "events": list(self.events),
            "unhealthy": {u: r for u, r in self.reason.items() if r},
            "gated": dict(self.gated),
        }


def unhealthy_text(bits: int) -> str:
    """Names of the units whose bit is clear in ``bits``."""
    return ", ".join(u for u in UNITS if not bits & SENSOR_BIT[u]) or "none"


__all__ = ["SensorHealth", "SENSOR_BIT", "ALL_BITS", "UNITS", "unhealthy_text", "GATE_SIGMA", "STUCK_SAMPLES"]
