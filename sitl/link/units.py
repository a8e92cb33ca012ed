"""SI ↔ wire units of the HIL link, compiled (numba): the one conversion both processes use.

Integers are rounded half away from zero (exactly: no ``floor(v + 0.5)`` double rounding
just below 0.5) and clamped to their field's range (before rounding: the old kernel's
``floor`` of a value beyond 2⁶³ wrapped to the other end), NaN → 0 and ±inf → the range's end, so every
SI value packs (pymavlink's ``struct`` would refuse an out-of-range one; tested against
pymavlink's packing). Floats go out as float32. Units: :mod:`sitl.link.hil`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sitl.aircraft import U_DELTA1, U_DELTA2, U_DELTA3, U_THROTTLE
from sitl.link.contract import (
    CM_ELEVATOR,
    CM_ELEVATOR_LIM,
    CM_RUDDER,
    CM_RUDDER_LIM,
    CM_TAILERON,
    CM_TAILERON_LIM,
    CM_THROTTLE,
    G0_M_S2,
    GPS_ALT_M,
    GPS_EPH_M,
    GPS_EPV_M,
    GPS_FIX,
    GPS_LAT_DEG,
    GPS_LON_DEG,
    GPS_SATS,
    GPS_VD,
    GPS_VE,
    GPS_VN,
    HS_ALT,
    HS_PITCH,
    HS_PITCHSPEED,
    HS_VX,
    HS_VY,
    HS_VZ,
    HS_XACC,
    HS_ZACC,
    M_FX,
    M_FZ,
    M_H,
    M_PITCH,
    M_Q,
    M_VD,
    M_VE,
    M_VN,
    N_MEAS,
)

I16 = 32767.0
I32 = 2147483647.0
U16 = 65535.0
U32 = 4294967295.0
#: mG per m/s² (MAVLink's 1 g = G0_M_S2 for the mG fields).
MG_PER_M_S2 = 1000.0 / G0_M_S2


@njit(cache=True, error_model="numpy")
def round_wire(v: float, lo: float, hi: float) -> int:
    """``v`` rounded half away from zero and clamped to [lo, hi]; NaN → 0, ±inf → hi / lo."""
    if not math.isfinite(v):
        v = 0.0 if math.isnan(v) else (hi if v > 0 else lo)
    v = min(max(v, lo), hi)   # first: the bounds are integers, and floor of a huge v overflows int64
    a = abs(v)
    r = math.floor(a)
    if a - r >= 0.5:          # exact (a − floor(a) is), unlike floor(a + 0.5) just below 0.5
        r += 1
    return int(-r if v < 0.0 else r)


def wire_altitude_m(alt_m: float) -> float:
    """``alt_m`` [m] as HIL_STATE's ``alt`` carries it (mm), read back [m]."""
    return round_wire(alt_m * 1000.0, -I32, I32) * 1e-3


@njit(cache=True, error_model="numpy")
def f32(v: float) -> float:
    """``v`` as the float32 the wire carries (as a float64)."""
    return float(np.float32(v))


@njit(cache=True, error_model="numpy")
def state_fields(t_us: int, roll: float, pitch: float, yaw: float, p: float, q: float, r: float,
                 lat_deg: float, lon_deg: float, alt_m: float, vn: float, ve: float, vd: float,
                 fx: float, fy: float, fz: float):
    """SI → the 16 HIL_STATE field values (wire units, quantised as the frame carries them),
    in field order (HS_*): attitude [rad] and rates [rad/s] as float32, lat/lon [deg → degE7],
    alt [m → mm], velocity NED [m/s → cm/s], body specific force [m/s² → mG]. The simulator's
    HIL_STATE and the autopilot's snapshot of its INS estimate both come from here."""
    return (t_us, f32(roll), f32(pitch), f32(yaw), f32(p), f32(q), f32(r),
            round_wire(lat_deg * 1e7, -I32, I32), round_wire(lon_deg * 1e7, -I32, I32),
            round_wire(alt_m * 1000.0, -I32, I32),
            round_wire(vn * 100.0, -I16, I16), round_wire(ve * 100.0, -I16, I16),
            round_wire(vd * 100.0, -I16, I16),
            round_wire(fx * MG_PER_M_S2, -I16, I16), round_wire(fy * MG_PER_M_S2, -I16, I16),
            round_wire(fz * MG_PER_M_S2, -I16, I16))


@njit(cache=True, error_model="numpy")
def wire_to_measurement(pitch: float, pitchspeed: float, alt_mm: int, vx_cm_s: int, vy_cm_s: int,
                        vz_cm_s: int, xacc_mg: int, zacc_mg: int) -> np.ndarray:
    """HIL_STATE fields → estimator measurement (M_*: [h, v_n, v_e, v_d, θ, q, f_x, f_z], SI)."""
    m = np.empty(N_MEAS)
    m[M_H] = alt_mm * 1e-3
    m[M_VN] = vx_cm_s * 1e-2
    m[M_VE] = vy_cm_s * 1e-2
    m[M_VD] = vz_cm_s * 1e-2
    m[M_PITCH] = pitch
    m[M_Q] = pitchspeed
    m[M_FX] = xacc_mg * (G0_M_S2 * 1e-3)
    m[M_FZ] = zacc_mg * (G0_M_S2 * 1e-3)
    return m


@njit(cache=True, error_model="numpy", inline="always")
def state_measurement(f) -> np.ndarray:
    """The estimator measurement of the 16 HIL_STATE fields ``f`` (HS_*; :func:`wire_to_measurement`)."""
    return wire_to_measurement(f[HS_PITCH], f[HS_PITCHSPEED], f[HS_ALT], f[HS_VX], f[HS_VY], f[HS_VZ],
                               f[HS_XACC], f[HS_ZACC])


@njit(cache=True, error_model="numpy")
def _norm(v: float, lim: float, lo: float) -> float:
    if math.isnan(v):
        return 0.0
    return f32(min(max(v / lim, lo), 1.0))


@njit(cache=True, error_model="numpy", inline="always")
def actuators_to_controls(u: np.ndarray, cmap: np.ndarray) -> np.ndarray:
    """Effector commands [δ1, δ2, δ3 rad, throttle] → 16 normalised float32 controls."""
    c = np.zeros(16)
    c[int(cmap[CM_ELEVATOR])] = _norm(u[U_DELTA1], cmap[CM_ELEVATOR_LIM], -1.0)
    c[int(cmap[CM_TAILERON])] = _norm(u[U_DELTA2], cmap[CM_TAILERON_LIM], -1.0)
    c[int(cmap[CM_RUDDER])] = _norm(u[U_DELTA3], cmap[CM_RUDDER_LIM], -1.0)
    c[int(cmap[CM_THROTTLE])] = _norm(u[U_THROTTLE], 1.0, 0.0)
    return c


@njit(cache=True, error_model="numpy", inline="always")
def controls_to_actuators(c: np.ndarray, cmap: np.ndarray) -> np.ndarray:
    """16 controls → effector commands [δ1, δ2, δ3 rad, throttle]; NaN → 0, clamped."""
    u = np.zeros(4)
    lims = (cmap[CM_ELEVATOR_LIM], cmap[CM_TAILERON_LIM], cmap[CM_RUDDER_LIM], 1.0)
    los = (-1.0, -1.0, -1.0, 0.0)
    for i in range(4):
        v = c[int(cmap[i])]
        if not math.isfinite(v):
            v = 0.0
        u[i] = min(max(v, los[i]), 1.0) * lims[i]
    return u



@njit(cache=True, error_model="numpy")
def gps_to_wire(v: np.ndarray):
    """Decoded HIL_GPS vector (float64[N_GPS], SI) → the integer wire fields (lat, lon [degE7],
    alt [mm], eph, epv [cm], vel [cm/s], vn, ve, vd [cm/s], cog [cdeg], fix_type, satellites),
    rounded half away from zero and clamped to each field's range. vel and cog are those of
    the rounded (vn, ve) [cm/s], cog in [0, 36000), so decoding and encoding again gives the
    same frame."""
    vn = round_wire(v[GPS_VN] * 100.0, -I16, I16)
    ve = round_wire(v[GPS_VE] * 100.0, -I16, I16)
    cog_deg = math.atan2(ve, vn) * 180.0 / math.pi
    if cog_deg < 0.0:
        cog_deg += 360.0
    cog = round_wire(cog_deg * 100.0, 0.0, 36000.0)
    if cog == 36000:
        cog = 0
    return (round_wire(v[GPS_LAT_DEG] * 1e7, -I32, I32), round_wire(v[GPS_LON_DEG] * 1e7, -I32, I32),
            round_wire(v[GPS_ALT_M] * 1000.0, -I32, I32),
            round_wire(v[GPS_EPH_M] * 100.0, 0.0, U16), round_wire(v[GPS_EPV_M] * 100.0, 0.0, U16),
            round_wire(math.hypot(vn, ve), 0.0, U16), vn, ve,
            round_wire(v[GPS_VD] * 100.0, -I16, I16), cog,
            round_wire(v[GPS_FIX], 0.0, 255.0), round_wire(v[GPS_SATS], 0.0, 255.0))

