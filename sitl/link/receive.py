"""The compiled receive path of the HIL link: one MAVLink 2 frame parsed (framing, CRC,
length), unpacked into SI vectors and validated in one call per datagram, with the refusal
counted per :class:`sitl.link.contract.Drop` kind; :func:`decode` is the Python API on the
same kernels."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from sitl.link.codec import (
    AC_CRC,
    AC_ID,
    AC_LEN,
    ACTUATOR_OUTPUT_STATUS,
    AO_CRC,
    AO_ID,
    AO_LEN,
    GP_CRC,
    GP_ID,
    GP_LEN,
    HB_CRC,
    HB_ID,
    HB_LEN,
    HEARTBEAT,
    HIL_ACTUATOR_CONTROLS,
    HIL_GPS,
    HIL_SENSOR,
    HIL_STATE,
    SE_CRC,
    SE_ID,
    SE_LEN,
    ST_CRC,
    ST_ID,
    ST_LEN,
    TIMESYNC,
    TS_CRC,
    TS_ID,
    TS_LEN,
)
from sitl.link.contract import (
    ACTUATORS_CODE,
    C_BAD_CRC,
    C_BAD_LENGTH,
    C_NOT_FINITE,
    C_NOT_MAVLINK2,
    C_SIGNED,
    C_TOO_SHORT,
    C_UNKNOWN_MSG,
    C_WRONG_SOURCE,
    DROP_OF_CODE,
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
    HEARTBEAT_CODE,
    IMU_AX,
    IMU_FIELDS,
    IMU_P_ABS_PA,
    IMU_P_DIFF_PA,
    MSG_HEARTBEAT,
    MSG_TIMESYNC,
    N_GPS,
    N_IMU,
    OK,
    TIMESYNC_CODE,
    Drop,
)
from sitl.link.framing import CRC_LEN, HEADER_V2, IFLAG_SIGNED, MIN_FRAME_V2, SIGNATURE_LEN, STX_V2, x25
from sitl.link.validate import controls_code, gps_code, sensor_code, state_code


@njit(cache=True)
def parse_frame(data, signed: bool = False) -> tuple:
    """(code, msgid, seq, sysid, compid, payload zero-padded to the message's length) of one
    MAVLink 2 frame of a HIL-link message; ``code`` 0 or a framing Drop code. Never raises.

    ``signed``: the link guard has checked the frame's signature block
    (:meth:`sitl.link.hil_link.HilLinkGuard.accept`), which is skipped here; else a signed
    frame is refused (SIGNED: nothing checked its signature)."""
    empty = np.zeros(0, np.uint8)
    size = len(data)
    if size < MIN_FRAME_V2:
        return C_TOO_SHORT, 0, 0, 0, 0, empty
    if data[0] != STX_V2:
        return C_NOT_MAVLINK2, 0, 0, 0, 0, empty
    n = np.int64(data[1])
    incompat = data[2]
    if incompat & ~IFLAG_SIGNED:
        return C_BAD_LENGTH, 0, 0, 0, 0, empty
    total = HEADER_V2 + n + CRC_LEN + (SIGNATURE_LEN if incompat & IFLAG_SIGNED else 0)
    if size != total or n == 0:
        return C_BAD_LENGTH, 0, 0, 0, 0, empty
    msgid = np.int64(data[7]) | (np.int64(data[8]) << 8) | (np.int64(data[9]) << 16)
    if msgid == ST_ID:
        crc_extra, length = ST_CRC, ST_LEN
    elif msgid == AC_ID:
        crc_extra, length = AC_CRC, AC_LEN
    elif msgid == HB_ID:
        crc_extra, length = HB_CRC, HB_LEN
    elif msgid == TS_ID:
        crc_extra, length = TS_CRC, TS_LEN
    elif msgid == SE_ID:
        crc_extra, length = SE_CRC, SE_LEN
    elif msgid == GP_ID:
        crc_extra, length = GP_CRC, GP_LEN
    elif msgid == AO_ID:
        crc_extra, length = AO_CRC, AO_LEN
    else:
        return C_UNKNOWN_MSG, msgid, 0, 0, 0, empty
    crc = np.int64(data[10 + n]) | (np.int64(data[11 + n]) << 8)
    if x25(data, 1, 10 + n, crc_extra) != crc:
        return C_BAD_CRC, msgid, 0, 0, 0, empty
    if incompat & IFLAG_SIGNED and not signed:
        return C_SIGNED, msgid, 0, 0, 0, empty
    if n > length:
        return C_BAD_LENGTH, msgid, 0, 0, 0, empty
    pl = np.zeros(length + (-length) % 8, np.uint8)   # rounded up to 8 for the views
    for i in range(n):
        pl[i] = data[10 + i]
    return OK, msgid, np.int64(data[4]), np.int64(data[5]), np.int64(data[6]), pl


@njit(cache=True)
def unpack_state(pl: np.ndarray):
    """HIL_STATE payload → (time_usec, float64[16] of every field in wire order; [0] = time_usec)."""
    v = np.empty(16)
    t = pl[0:8].view(np.uint64)[0]
    v[0] = t
    f = pl[8:32].view(np.float32)
    for i in range(6):
        v[1 + i] = f[i]
    i4 = pl[32:44].view(np.int32)
    for i in range(3):
        v[7 + i] = i4[i]
    i2 = pl[44:56].view(np.int16)
    for i in range(6):
        v[10 + i] = i2[i]
    return t, v


@njit(cache=True)
def unpack_controls(pl: np.ndarray):
    """HIL_ACTUATOR_CONTROLS payload → (time_usec, flags, float64[16] controls, mode)."""
    q = pl[0:16].view(np.uint64)
    c = pl[16:80].view(np.float32).astype(np.float64)
    return q[0], q[1], c, np.int64(pl[80])


@njit(cache=True)
def unpack_sensor(pl: np.ndarray):
    """HIL_SENSOR payload → (time_usec, float64[N_IMU] decoded: SI, pressures in Pa)."""
    v = np.empty(N_IMU)
    t = pl[0:8].view(np.uint64)[0]
    f = pl[8:60].view(np.float32)
    for i in range(13):
        v[IMU_AX + i] = f[i]
    v[IMU_P_ABS_PA] *= 100.0            # hPa → Pa (exact for a float32 value)
    v[IMU_P_DIFF_PA] *= 100.0
    v[IMU_FIELDS] = pl[60:64].view(np.uint32)[0]
    return t, v


@njit(cache=True)
def unpack_gps(pl: np.ndarray):
    """HIL_GPS payload → (time_usec, float64[N_GPS] decoded: deg, m, m/s NED, m)."""
    v = np.empty(N_GPS)
    t = pl[0:8].view(np.uint64)[0]
    i4 = pl[8:20].view(np.int32)
    v[GPS_LAT_DEG] = i4[0] * 1e-7
    v[GPS_LON_DEG] = i4[1] * 1e-7
    v[GPS_ALT_M] = i4[2] * 1e-3
    u2 = pl[20:26].view(np.uint16)
    v[GPS_EPH_M] = u2[0] * 1e-2
    v[GPS_EPV_M] = u2[1] * 1e-2
    i2 = pl[26:32].view(np.int16)
    v[GPS_VN] = i2[0] * 1e-2
    v[GPS_VE] = i2[1] * 1e-2
    v[GPS_VD] = i2[2] * 1e-2
    v[GPS_FIX] = pl[34]
    v[GPS_SATS] = pl[35]
    return t, v


@njit(cache=True)
def _other_message(msgid: int, pl: np.ndarray, sy: int, co: int, sysid: int, compid: int, v: np.ndarray) -> int:
    """Receive-path code of a HIL-link frame that is not the expected message: a heartbeat
    (ignored), a TIMESYNC from the expected peer (tc1, ts1 written to v[0], v[1]) or a Drop code."""
    if msgid == HB_ID:
        return HEARTBEAT_CODE
    if msgid != TS_ID:
        return C_UNKNOWN_MSG
    if sy != sysid or co != compid:
        return C_WRONG_SOURCE
    q = pl[0:16].view(np.int64)
    v[0] = q[0]
    v[1] = q[1]
    return TIMESYNC_CODE


@njit(cache=True)
def _actuators(pl: np.ndarray, sy: int, co: int, sysid: int, compid: int, v: np.ndarray) -> int:
    """An ACTUATOR_OUTPUT_STATUS from the expected peer (the effectors the plant holds, SI:
    :func:`sitl.link.codec.encode_actuator_output_status`): v[0:4] = actuator[0:4], v[4] = time_usec."""
    if sy != sysid or co != compid:
        return C_WRONG_SOURCE
    a = pl[12:28].view(np.float32)
    for i in range(4):
        v[i] = a[i]
        if not math.isfinite(v[i]):
            return C_NOT_FINITE
    v[4] = pl[0:8].view(np.uint64)[0]
    return ACTUATORS_CODE


class Frame(NamedTuple):
    msgid: int
    seq: int
    sysid: int
    compid: int
    fields: tuple  # in wire order


_LAYOUTS = {HIL_STATE.msgid: HIL_STATE, HIL_ACTUATOR_CONTROLS.msgid: HIL_ACTUATOR_CONTROLS,
            MSG_HEARTBEAT.id: HEARTBEAT, MSG_TIMESYNC.id: TIMESYNC, HIL_SENSOR.msgid: HIL_SENSOR,
            HIL_GPS.msgid: HIL_GPS, ACTUATOR_OUTPUT_STATUS.msgid: ACTUATOR_OUTPUT_STATUS}


def decode(data: bytes, signed: bool = False) -> Frame | Drop:
    """Parse exactly one MAVLink 2 frame of a HIL-link message; never raises (``signed``:
    :func:`parse_frame`)."""
    code, msgid, seq, sysid, compid, pl = parse_frame(data, signed)
    if code != OK:
        return DROP_OF_CODE[code]
    if msgid == ST_ID:
        t, v = unpack_state(pl)
        fields = (int(t), *(float(x) for x in v[1:7]), *(int(x) for x in v[7:16]))
    elif msgid == AC_ID:
        t, fl, c, mode = unpack_controls(pl)
        fields = (int(t), int(fl), *(float(x) for x in c), int(mode))
    else:
        layout = _LAYOUTS[msgid]
        fields = layout.packer.unpack(pl[:layout.length].tobytes())
    return Frame(msgid, seq, sysid, compid, fields)


# ---------------------------------------------------------------- compiled receive path

@njit(cache=True)
def decode_state(data, sysid: int, compid: int, signed: bool = False):
    """A datagram on the autopilot's HIL link → (code, time_usec, float64[16] fields in wire
    order). ``code``: 0 a sound HIL_STATE from (sysid, compid); HEARTBEAT_CODE; TIMESYNC_CODE
    (fields[0:2] = tc1, ts1); else the Drop code, checked in the order of :func:`decode`, then
    message, source, content. ``signed``: :func:`parse_frame`."""
    code, msgid, _, sy, co, pl = parse_frame(data, signed)
    none = np.zeros(16)
    if code != OK:
        return code, np.uint64(0), none
    if msgid == AO_ID:
        return _actuators(pl, sy, co, sysid, compid, none), np.uint64(0), none
    if msgid != ST_ID:
        return _other_message(msgid, pl, sy, co, sysid, compid, none), np.uint64(0), none
    if sy != sysid or co != compid:
        return C_WRONG_SOURCE, np.uint64(0), none
    t, v = unpack_state(pl)
    return state_code(v), t, v


@njit(cache=True)
def decode_controls(data, sysid: int, compid: int, signed: bool = False):
    """A datagram on the simulator's HIL link → (code, time_usec, float64[16] controls), as
    :func:`decode_state` for HIL_ACTUATOR_CONTROLS."""
    code, msgid, _, sy, co, pl = parse_frame(data, signed)
    none = np.zeros(16)
    if code != OK:
        return code, np.uint64(0), none
    if msgid != AC_ID:
        return _other_message(msgid, pl, sy, co, sysid, compid, none), np.uint64(0), none
    if sy != sysid or co != compid:
        return C_WRONG_SOURCE, np.uint64(0), none
    t, _, c, _ = unpack_controls(pl)
    return controls_code(c), t, c


@njit(cache=True)
def _decode_sensors(data, sysid: int, compid: int, sensor: bool, gps: bool, signed: bool):
    """The receive path of the sensor-level link: HIL_SENSOR if ``sensor``, HIL_GPS if
    ``gps``, checked in the order of :func:`decode_state` (framing, message, source,
    content) → (code, msgid, time_usec, decoded vector); ``signed``: :func:`parse_frame`."""
    code, msgid, _, sy, co, pl = parse_frame(data, signed)
    none = np.zeros(N_IMU)
    if code != OK:
        return code, msgid, np.uint64(0), none
    if msgid == AO_ID:
        return _actuators(pl, sy, co, sysid, compid, none), msgid, np.uint64(0), none
    if not ((sensor and msgid == SE_ID) or (gps and msgid == GP_ID)):
        return _other_message(msgid, pl, sy, co, sysid, compid, none), msgid, np.uint64(0), none
    if sy != sysid or co != compid:
        return C_WRONG_SOURCE, msgid, np.uint64(0), none
    if msgid == SE_ID:
        t, v = unpack_sensor(pl)
        return sensor_code(v), msgid, t, v
    t, v = unpack_gps(pl)
    return gps_code(v), msgid, t, v


@njit(cache=True)
def decode_sensor_frame(data, sysid: int, compid: int, signed: bool = False):
    """A datagram on the autopilot's sensor-level HIL link → (code, msgid, time_usec, v):
    one call for either message. ``code`` as :func:`decode_state` (0 a sound HIL_SENSOR or
    HIL_GPS from (sysid, compid); HEARTBEAT_CODE; TIMESYNC_CODE with v[0:2] = tc1, ts1; else
    the Drop code). ``msgid`` tells which vector ``v`` is: float64[N_IMU] for HIL_SENSOR
    (IMU_*), float64[N_GPS] for HIL_GPS (GPS_*)."""
    return _decode_sensors(data, sysid, compid, True, True, signed)


@njit(cache=True)
def decode_hil_sensor(data, sysid: int, compid: int, signed: bool = False):
    """(code, time_usec, float64[N_IMU]) as :func:`decode_state`, for HIL_SENSOR alone (a
    HIL_GPS is UNKNOWN_MSG here)."""
    code, _, t, v = _decode_sensors(data, sysid, compid, True, False, signed)
    return code, t, v


@njit(cache=True)
def decode_hil_gps(data, sysid: int, compid: int, signed: bool = False):
    """(code, time_usec, float64[N_GPS]) as :func:`decode_state`, for HIL_GPS alone (a
    HIL_SENSOR is UNKNOWN_MSG here)."""
    code, _, t, v = _decode_sensors(data, sysid, compid, False, True, signed)
    return code, t, v[:N_GPS].copy()
