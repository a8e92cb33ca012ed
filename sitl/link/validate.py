"""Receive-path validation of the HIL link: what a receiver accepts beyond a well-formed frame
(finite, physically possible values), one table used by both cores, compiled."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sitl.link.contract import (
    C_NOT_FINITE,
    C_OUT_OF_RANGE,
    DROP_OF_CODE,
    G0_M_S2,
    GPS_ALT_M,
    GPS_FIX,
    GPS_FIX_MAX,
    GPS_LAT_DEG,
    GPS_LON_DEG,
    GPS_VD,
    GPS_VE,
    GPS_VN,
    IMU_ALT_M,
    IMU_AX,
    IMU_FIELDS,
    IMU_GX,
    IMU_MX,
    IMU_P_ABS_PA,
    IMU_P_DIFF_PA,
    IMU_TEMP_DEGC,
    N_GPS,
    OK,
    Drop,
)

# The one table of what a receiver accepts beyond a well-formed frame. A decoded message
# outside it is dropped and counted as Drop.NOT_FINITE (a NaN/inf float) or
# Drop.OUT_OF_RANGE (physically impossible). The bounds are wide on purpose: they reject
# garbage and impossible states, never an unusual but real flight.
#
#   HIL_STATE             |roll|, |pitch|, |yaw|          ≤ π (+ float32 rounding)   [rad]
#                         |rollspeed|, |pitchspeed|, |yawspeed| ≤ 20                  [rad/s]
#                         |lat| ≤ 90°, |lon| ≤ 180°                                   [degE7]
#                         |alt| ≤ 1e6 m                                               [mm]
#                         |(vx, vy, vz)| ≤ 300 m/s                                    [cm/s]
#                         |(xacc, yacc, zacc)| ≤ 30 g                                 [mG]
#   HIL_SENSOR            all 13 floats finite
#                         |x/y/zacc| ≤ 30 g                                           [m/s²]
#                         |x/y/zgyro| ≤ 20                                            [rad/s]
#                         |x/y/zmag| ≤ 16 (magnetometers saturate at ±8..16 G)        [gauss]
#                         0 ≤ abs_pressure ≤ 2e5, |diff_pressure| ≤ 2e5               [Pa]
#                         |pressure_alt| ≤ 1e6                                        [m]
#                         −100 ≤ temperature ≤ 200                                    [°C]
#                         (fields_updated: any bits)
#   HIL_GPS               |lat| ≤ 90°, |lon| ≤ 180°, |alt| ≤ 1e6 m, |(vn, ve, vd)| ≤ 300 m/s,
#                         fix_type ≤ GPS_FIX_MAX (integers: always finite)
#   HIL_ACTUATOR_CONTROLS |controls[i]| ≤ 1 (+ float32 rounding), all 16 finite       [-]

ANGLE_MAX_RAD = math.pi * (1.0 + 1e-6)
RATE_MAX_RAD_S = 20.0
LAT_MAX_DEGE7 = 900_000_000
LON_MAX_DEGE7 = 1_800_000_000
ALT_MAX_MM = 1_000_000_000
SPEED_MAX_CM_S = 30_000
ACC_MAX_MG = 30_000
CONTROL_MAX = 1.0 + 1e-6
ACC_MAX_M_S2 = ACC_MAX_MG * G0_M_S2 * 1e-3
MAG_MAX_GAUSS = 16.0
PRESSURE_MAX_PA = 2e5
TEMP_MIN_DEGC, TEMP_MAX_DEGC = -100.0, 200.0
ALT_MAX_M = ALT_MAX_MM * 1e-3
SPEED_MAX_M_S = SPEED_MAX_CM_S * 1e-2


@njit(cache=True)
def state_code(v: np.ndarray) -> int:
    """0, C_NOT_FINITE or C_OUT_OF_RANGE for HIL_STATE fields ``v`` (float64[16], wire order)."""
    roll, pitch, yaw, p, q, r = v[1], v[2], v[3], v[4], v[5], v[6]
    # one test for six floats: a sum of float32 values cannot overflow a double, so it is
    # non-finite exactly when one of them is (inf − inf gives NaN)
    if not math.isfinite(roll + pitch + yaw + p + q + r):
        return C_NOT_FINITE
    a, w = ANGLE_MAX_RAD, RATE_MAX_RAD_S
    if abs(roll) > a or abs(pitch) > a or abs(yaw) > a or abs(p) > w or abs(q) > w or abs(r) > w:
        return C_OUT_OF_RANGE
    if abs(v[7]) > LAT_MAX_DEGE7 or abs(v[8]) > LON_MAX_DEGE7 or abs(v[9]) > ALT_MAX_MM:
        return C_OUT_OF_RANGE
    # integers of at most 16 bits: the squares and their sum are exact in a double
    if v[10] * v[10] + v[11] * v[11] + v[12] * v[12] > SPEED_MAX_CM_S * SPEED_MAX_CM_S:
        return C_OUT_OF_RANGE
    if v[13] * v[13] + v[14] * v[14] + v[15] * v[15] > ACC_MAX_MG * ACC_MAX_MG:
        return C_OUT_OF_RANGE
    return OK


@njit(cache=True)
def controls_code(c: np.ndarray) -> int:
    """0, C_NOT_FINITE or C_OUT_OF_RANGE for the 16 controls of HIL_ACTUATOR_CONTROLS."""
    total = 0.0
    for i in range(c.size):
        total += c[i]
    if not math.isfinite(total):   # 16 float32 values cannot overflow a double either
        return C_NOT_FINITE
    if c.max() > CONTROL_MAX or c.min() < -CONTROL_MAX:
        return C_OUT_OF_RANGE
    return OK


@njit(cache=True)
def sensor_code(v: np.ndarray) -> int:
    """0, C_NOT_FINITE or C_OUT_OF_RANGE for a decoded HIL_SENSOR ``v`` (float64[N_IMU])."""
    total = 0.0
    for i in range(IMU_FIELDS):
        total += v[i]
    if not math.isfinite(total):   # 13 float32 values (two × 100) cannot overflow a double
        return C_NOT_FINITE
    for i in range(3):
        if (abs(v[IMU_AX + i]) > ACC_MAX_M_S2 or abs(v[IMU_GX + i]) > RATE_MAX_RAD_S
                or abs(v[IMU_MX + i]) > MAG_MAX_GAUSS):
            return C_OUT_OF_RANGE
    if not 0.0 <= v[IMU_P_ABS_PA] <= PRESSURE_MAX_PA or abs(v[IMU_P_DIFF_PA]) > PRESSURE_MAX_PA:
        return C_OUT_OF_RANGE
    if abs(v[IMU_ALT_M]) > ALT_MAX_M or not TEMP_MIN_DEGC <= v[IMU_TEMP_DEGC] <= TEMP_MAX_DEGC:
        return C_OUT_OF_RANGE
    return OK


@njit(cache=True)
def gps_code(v: np.ndarray) -> int:
    """0, C_NOT_FINITE or C_OUT_OF_RANGE for a decoded HIL_GPS ``v`` (float64[N_GPS])."""
    total = 0.0
    for i in range(N_GPS):
        total += v[i]
    if not math.isfinite(total):   # never from the wire (integers); from a caller's vector
        return C_NOT_FINITE
    if abs(v[GPS_LAT_DEG]) > 90.0 or abs(v[GPS_LON_DEG]) > 180.0 or abs(v[GPS_ALT_M]) > ALT_MAX_M:
        return C_OUT_OF_RANGE
    speed2 = v[GPS_VN] * v[GPS_VN] + v[GPS_VE] * v[GPS_VE] + v[GPS_VD] * v[GPS_VD]
    if speed2 > SPEED_MAX_M_S * SPEED_MAX_M_S or v[GPS_FIX] > GPS_FIX_MAX:
        return C_OUT_OF_RANGE
    return OK


def check_sensor(v) -> Drop | None:
    """Drop.NOT_FINITE / Drop.OUT_OF_RANGE for an impossible decoded HIL_SENSOR vector, else None."""
    return DROP_OF_CODE[sensor_code(np.asarray(v, dtype=np.float64))]


def check_gps(v) -> Drop | None:
    """Drop.NOT_FINITE / Drop.OUT_OF_RANGE for an impossible decoded HIL_GPS vector, else None."""
    return DROP_OF_CODE[gps_code(np.asarray(v, dtype=np.float64))]


def check_state(v: tuple) -> Drop | None:
    """Drop.NOT_FINITE / Drop.OUT_OF_RANGE for an impossible HIL_STATE (``Frame.fields``), else None."""
    return DROP_OF_CODE[state_code(np.array(v, dtype=np.float64))]


def check_controls(v: tuple) -> Drop | None:
    """Drop.NOT_FINITE / Drop.OUT_OF_RANGE for HIL_ACTUATOR_CONTROLS ``Frame.fields``, else None."""
    return DROP_OF_CODE[controls_code(np.array(v[2:18], dtype=np.float64))]
