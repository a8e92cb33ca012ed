"""The compiled MAVLink 2 encoders of the HIL link: message layouts from pymavlink's generated
classes, and HIL_STATE, HIL_ACTUATOR_CONTROLS, HIL_SENSOR, HIL_GPS and TIMESYNC framed into a
buffer (the hot path) or as bytes (the Python API on the same kernels). Frames are
byte-identical to pymavlink's (tests/test_hil_codec.py). Decoding: :mod:`sitl.link.receive`.
"""

from __future__ import annotations

import struct
import sys
from typing import NamedTuple

import numpy as np
from numba import njit

from sitl.link.contract import (
    IMU_ALT_M,
    IMU_AX,
    IMU_FIELDS,
    IMU_P_ABS_PA,
    IMU_P_DIFF_PA,
    IMU_TEMP_DEGC,
    MSG_ACTUATOR_OUTPUT_STATUS,
    MSG_HEARTBEAT,
    MSG_HIL_ACTUATOR_CONTROLS,
    MSG_HIL_GPS,
    MSG_HIL_SENSOR,
    MSG_HIL_STATE,
    MSG_TIMESYNC,
    N_GPS,
    N_IMU,
)
from sitl.link.framing import FRAME_MAX, IFLAG_SIGNED, SIGNATURE_LEN, STX_V2, x25
from sitl.link.units import U32, gps_to_wire, round_wire

assert sys.byteorder == "little"  # the compiled codec reads and writes fields as native numbers


class MessageLayout(NamedTuple):
    """What the codec needs of one message, taken from pymavlink's generated class."""

    msgid: int
    crc_extra: int
    packer: struct.Struct       # wire order
    wire_order: tuple[int, ...]  # field index (declaration order) of each wire slot
    length: int


def layout_of(cls: type) -> MessageLayout:
    """Layout from pymavlink's generated message class (format, orders, CRC_EXTRA)."""
    packer = struct.Struct(cls.unpacker.format)
    return MessageLayout(cls.id, cls.crc_extra, packer, tuple(cls.orders), packer.size)


HIL_STATE = layout_of(MSG_HIL_STATE)
HIL_ACTUATOR_CONTROLS = layout_of(MSG_HIL_ACTUATOR_CONTROLS)
HEARTBEAT = layout_of(MSG_HEARTBEAT)
TIMESYNC = layout_of(MSG_TIMESYNC)
HIL_SENSOR = layout_of(MSG_HIL_SENSOR)
HIL_GPS = layout_of(MSG_HIL_GPS)
ACTUATOR_OUTPUT_STATUS = layout_of(MSG_ACTUATOR_OUTPUT_STATUS)
HIL_STATE_PACK = struct.Struct("<Q6f3i6h")  # = pymavlink's '<Qffffffiiihhhhhh' (wire order = declaration order)
# The compiled codec below reads and writes these layouts at fixed offsets; pymavlink's
# generated format is the contract, checked here at import:
assert HIL_STATE.packer.format == "<Qffffffiiihhhhhh" and HIL_STATE.wire_order == tuple(range(16))
assert HIL_ACTUATOR_CONTROLS.packer.format == "<QQ16fB"  # time_usec, flags, controls[16], mode
# time_usec, 13 floats (acc, gyro, mag, abs/diff pressure, pressure_alt, temperature),
# fields_updated, id (extension)
assert HIL_SENSOR.packer.format == "<QfffffffffffffIB" and HIL_SENSOR.wire_order == tuple(range(16))
# time_usec, lat lon alt, eph epv vel, vn ve vd, cog, fix_type satellites_visible, id (ext.),
# yaw (ext., at an odd offset: written byte by byte)
assert HIL_GPS.packer.format == "<QiiiHHHhhhHBBBH"
assert ACTUATOR_OUTPUT_STATUS.packer.format == "<QI32f"  # time_usec, active, actuator[32]
assert TIMESYNC.packer.format.startswith("<qq")  # tc1, ts1 [ns] (newer definitions append target ids)

# Compile-time constants of the compiled codec (msgid, CRC_EXTRA, payload length).
ST_ID, ST_CRC, ST_LEN = HIL_STATE.msgid, HIL_STATE.crc_extra, HIL_STATE.length
AC_ID, AC_CRC, AC_LEN = HIL_ACTUATOR_CONTROLS.msgid, HIL_ACTUATOR_CONTROLS.crc_extra, HIL_ACTUATOR_CONTROLS.length
HB_ID, HB_CRC, HB_LEN = HEARTBEAT.msgid, HEARTBEAT.crc_extra, HEARTBEAT.length
TS_ID, TS_CRC, TS_LEN = TIMESYNC.msgid, TIMESYNC.crc_extra, TIMESYNC.length
SE_ID, SE_CRC, SE_LEN = HIL_SENSOR.msgid, HIL_SENSOR.crc_extra, HIL_SENSOR.length
GP_ID, GP_CRC, GP_LEN = HIL_GPS.msgid, HIL_GPS.crc_extra, HIL_GPS.length
AO_ID, AO_CRC, AO_LEN = ACTUATOR_OUTPUT_STATUS.msgid, ACTUATOR_OUTPUT_STATUS.crc_extra, ACTUATOR_OUTPUT_STATUS.length
#: ACTUATOR_OUTPUT_STATUS ``active`` of the simulator's: actuator[0:4] are the effectors.
AO_ACTIVE = 0b1111


@njit(cache=True)
def _finish_frame(buf: np.ndarray, length: int, msgid: int, crc_extra: int, seq: int, sysid: int,
                  compid: int, incompat: int = 0) -> int:
    """Header and CRC around the payload already in ``buf[10:10 + length]``, trailing zeros
    stripped (MAVLink 2; one byte kept); returns the frame length [bytes].

    ``incompat`` IFLAG_SIGNED (a signed link): the flag is in the header and under the CRC,
    and the 13-byte signature block after the CRC is left zeroed and counted in the length,
    for the link to fill in place (:meth:`sitl.link.signing.Signing.sign_frame`): signing
    then costs one hash, no re-framing. Any other ``incompat`` bit is ignored."""
    n = length
    while n > 1 and buf[9 + n] == 0:
        n -= 1
    buf[0] = STX_V2
    buf[1] = n
    signed = incompat & IFLAG_SIGNED
    buf[2] = signed
    buf[3] = 0
    buf[4] = seq & 0xFF
    buf[5] = sysid & 0xFF
    buf[6] = compid & 0xFF
    buf[7] = msgid & 0xFF
    buf[8] = (msgid >> 8) & 0xFF
    buf[9] = (msgid >> 16) & 0xFF
    crc = x25(buf, 1, 10 + n, crc_extra)
    buf[10 + n] = crc & 0xFF
    buf[11 + n] = crc >> 8
    if signed:
        for i in range(12 + n, 12 + n + SIGNATURE_LEN):
            buf[i] = 0
        return 12 + n + SIGNATURE_LEN
    return 12 + n


@njit(cache=True)
def _put(buf: np.ndarray, at: int, payload: np.ndarray) -> None:
    for i in range(payload.size):
        buf[at + i] = payload[i]


@njit(cache=True)
def state_frame_into(buf: np.ndarray, fields, seq: int, sysid: int, compid: int, incompat: int = 0) -> int:
    """HIL_STATE frame of ``fields`` (the 16 values of :func:`state_to_wire`, wire order)
    written into ``buf`` (≥ FRAME_MAX bytes); returns its length (``incompat``: :func:`_finish_frame`)."""
    pl = np.zeros(ST_LEN, np.uint8)   # aligned: fields are views at their natural offsets
    pl[0:8].view(np.uint64)[0] = fields[0]
    f = pl[8:32].view(np.float32)
    f[0] = fields[1]
    f[1] = fields[2]
    f[2] = fields[3]
    f[3] = fields[4]
    f[4] = fields[5]
    f[5] = fields[6]
    i4 = pl[32:44].view(np.int32)
    i4[0] = fields[7]
    i4[1] = fields[8]
    i4[2] = fields[9]
    i2 = pl[44:56].view(np.int16)
    i2[0] = fields[10]
    i2[1] = fields[11]
    i2[2] = fields[12]
    i2[3] = fields[13]
    i2[4] = fields[14]
    i2[5] = fields[15]
    _put(buf, 10, pl)
    return _finish_frame(buf, ST_LEN, ST_ID, ST_CRC, seq, sysid, compid, incompat)


@njit(cache=True)
def controls_frame_into(buf: np.ndarray, time_usec: int, controls: np.ndarray, mode: int, flags: int,
                        seq: int, sysid: int, compid: int, incompat: int = 0) -> int:
    """HIL_ACTUATOR_CONTROLS frame (16 ``controls``) written into ``buf``; returns its length
    (``incompat``: :func:`_finish_frame`)."""
    pl = np.zeros(AC_LEN + 7, np.uint8)   # rounded up to 8 for the views
    q = pl[0:16].view(np.uint64)
    q[0] = time_usec
    q[1] = flags
    c = pl[16:80].view(np.float32)
    for i in range(16):
        c[i] = controls[i]
    pl[80] = mode
    _put(buf, 10, pl[:AC_LEN])
    return _finish_frame(buf, AC_LEN, AC_ID, AC_CRC, seq, sysid, compid, incompat)



@njit(cache=True)
def sensor_frame_into(buf: np.ndarray, time_usec: int, v: np.ndarray, sensor_id: int, seq: int,
                      sysid: int, compid: int, incompat: int = 0) -> int:
    """HIL_SENSOR frame of the decoded vector ``v`` (float64[N_IMU], SI: pressures in Pa go
    out in hPa; fields_updated rounded and clamped to uint32) written into ``buf``
    (≥ FRAME_MAX bytes); returns its length."""
    pl = np.zeros(SE_LEN + (-SE_LEN) % 8, np.uint8)   # rounded up to 8 for the views
    pl[0:8].view(np.uint64)[0] = np.uint64(time_usec)
    f = pl[8:60].view(np.float32)
    for i in range(9):
        f[i] = v[IMU_AX + i]
    f[9] = v[IMU_P_ABS_PA] / 100.0      # exact inverse of the decoder's × 100 on float32 values
    f[10] = v[IMU_P_DIFF_PA] / 100.0
    f[11] = v[IMU_ALT_M]
    f[12] = v[IMU_TEMP_DEGC]
    pl[60:64].view(np.uint32)[0] = np.uint32(round_wire(v[IMU_FIELDS], 0.0, U32))
    pl[64] = sensor_id & 0xFF
    _put(buf, 10, pl[:SE_LEN])
    return _finish_frame(buf, SE_LEN, SE_ID, SE_CRC, seq, sysid, compid, incompat)


@njit(cache=True)
def gps_frame_into(buf: np.ndarray, time_usec: int, v: np.ndarray, gps_id: int, yaw_cdeg: int,
                   seq: int, sysid: int, compid: int, incompat: int = 0) -> int:
    """HIL_GPS frame of the decoded vector ``v`` (float64[N_GPS], SI; :func:`gps_to_wire`)
    with extensions id and yaw [cdeg, 0 = unknown] written into ``buf``; returns its length."""
    lat, lon, alt, eph, epv, vel, vn, ve, vd, cog, fix, sats = gps_to_wire(v)
    pl = np.zeros(GP_LEN + (-GP_LEN) % 8, np.uint8)
    pl[0:8].view(np.uint64)[0] = np.uint64(time_usec)
    i4 = pl[8:20].view(np.int32)
    i4[0] = lat
    i4[1] = lon
    i4[2] = alt
    u2 = pl[20:26].view(np.uint16)
    u2[0] = eph
    u2[1] = epv
    u2[2] = vel
    i2 = pl[26:32].view(np.int16)
    i2[0] = vn
    i2[1] = ve
    i2[2] = vd
    pl[32:34].view(np.uint16)[0] = cog
    pl[34] = fix
    pl[35] = sats
    pl[36] = gps_id & 0xFF
    pl[37] = yaw_cdeg & 0xFF
    pl[38] = (yaw_cdeg >> 8) & 0xFF
    _put(buf, 10, pl[:GP_LEN])
    return _finish_frame(buf, GP_LEN, GP_ID, GP_CRC, seq, sysid, compid, incompat)


def encode_timesync(tc1_ns: int, ts1_ns: int, seq: int, sysid: int, compid: int) -> bytes:
    """TIMESYNC (#111) frame: a request has tc1 = 0 and ts1 = the sender's clock; the answer
    carries tc1 = the answerer's clock and ts1 echoed (MAVLink's time synchronisation)."""
    payload = TIMESYNC.packer.pack(int(tc1_ns), int(ts1_ns), *([0] * (len(TIMESYNC.wire_order) - 2)))
    return frame(TIMESYNC, payload, seq, sysid, compid)



def encode_actuator_output_status(time_usec: int, u, seq: int, sysid: int, compid: int) -> bytes:
    """ACTUATOR_OUTPUT_STATUS (#375) from the simulator: the effectors the plant holds at
    ``time_usec``, actuator[0:4] = δ1LR, δ2LR, δ3 [rad], throttle [0-1] (SI, as the plant
    flies them, not the autopilot's normalised controls: a restarted autopilot re-engages on
    the elevator being flown; :mod:`autopilot.rejoin`). Sent while the autopilot is silent."""
    payload = ACTUATOR_OUTPUT_STATUS.packer.pack(int(time_usec), AO_ACTIVE, *(float(x) for x in u[:4]), *([0.0] * 28))
    return frame(ACTUATOR_OUTPUT_STATUS, payload, seq, sysid, compid)


def frame(layout: MessageLayout, payload: bytes, seq: int, sysid: int, compid: int) -> bytes:
    """A MAVLink 2 frame around ``payload`` (trailing zeros stripped, as MAVLink 2 requires)."""
    buf = np.zeros(12 + len(payload), np.uint8)
    buf[10:10 + len(payload)] = np.frombuffer(payload, np.uint8)
    n = _finish_frame(buf, len(payload), layout.msgid, layout.crc_extra, seq, sysid, compid)
    return buf[:n].tobytes()


def encode_hil_state(fields: tuple, seq: int, sysid: int, compid: int, incompat: int = 0) -> bytes:
    """HIL_STATE frame from the 16 field values of :func:`state_to_wire` (``incompat``:
    :func:`_finish_frame`)."""
    buf = np.empty(FRAME_MAX, np.uint8)
    n = state_frame_into(buf, (np.uint64(fields[0]), *(float(v) for v in fields[1:7]),
                               *(int(v) for v in fields[7:16])), seq, sysid, compid, int(incompat))
    return buf[:n].tobytes()


def encode_hil_sensor(time_usec: int, v, seq: int, sysid: int, compid: int, sensor_id: int = 0) -> bytes:
    """HIL_SENSOR frame of the decoded vector ``v`` (N_IMU values, SI; see IMU_*)."""
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (N_IMU,):
        raise ValueError(f"HIL_SENSOR needs {N_IMU} values, got {a.shape}")
    buf = np.empty(FRAME_MAX, np.uint8)
    n = sensor_frame_into(buf, np.uint64(time_usec), a, sensor_id, seq, sysid, compid)
    return buf[:n].tobytes()


def encode_hil_gps(time_usec: int, v, seq: int, sysid: int, compid: int, gps_id: int = 0,
                   yaw_cdeg: int = 0) -> bytes:
    """HIL_GPS frame of the decoded vector ``v`` (N_GPS values, SI; see GPS_*)."""
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (N_GPS,):
        raise ValueError(f"HIL_GPS needs {N_GPS} values, got {a.shape}")
    buf = np.empty(FRAME_MAX, np.uint8)
    n = gps_frame_into(buf, np.uint64(time_usec), a, gps_id, yaw_cdeg, seq, sysid, compid)
    return buf[:n].tobytes()


def encode_hil_actuator_controls(time_usec: int, controls, mode: int, flags: int, seq: int,
                                 sysid: int, compid: int) -> bytes:
    """HIL_ACTUATOR_CONTROLS frame; ``controls`` has 16 floats."""
    buf = np.empty(FRAME_MAX, np.uint8)
    c = np.asarray(controls, dtype=np.float64)
    if c.shape != (16,):
        raise ValueError(f"HIL_ACTUATOR_CONTROLS needs 16 controls, got {c.shape}")
    n = controls_frame_into(buf, np.uint64(time_usec), c, mode, np.uint64(flags), seq, sysid, compid)
    return buf[:n].tobytes()
