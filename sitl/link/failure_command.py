"""The failure-injection command on the wire: MAVLink's FAILURE_UNIT (sensor units) and
FAILURE_TYPE, and MAV_CMD_INJECT_FAILURE (#420) as a COMMAND_LONG the autopilot forwards to
the simulator on the HIL link (:mod:`sitl.sensor_failures` applies it; the HIL link guard
checks its peer and signature first, as for every frame). Both processes import this module:
it is part of the link's contract."""

from __future__ import annotations

import enum
import math

from pymavlink.dialects.v20 import common as mav

from sitl.link import framing

MAV_CMD_INJECT_FAILURE = mav.MAV_CMD_INJECT_FAILURE  # 420


class FailureUnit(enum.IntEnum):
    """MAVLink's FAILURE_UNIT, the sensor units (values from pymavlink's common dialect)."""

    GYRO = mav.FAILURE_UNIT_SENSOR_GYRO
    ACCEL = mav.FAILURE_UNIT_SENSOR_ACCEL
    MAG = mav.FAILURE_UNIT_SENSOR_MAG
    BARO = mav.FAILURE_UNIT_SENSOR_BARO
    GPS = mav.FAILURE_UNIT_SENSOR_GPS
    AIRSPEED = mav.FAILURE_UNIT_SENSOR_AIRSPEED

    @property
    def key(self) -> str:
        return self.name.lower()


class FailureType(enum.IntEnum):
    """MAVLink's FAILURE_TYPE."""

    OK = mav.FAILURE_TYPE_OK
    OFF = mav.FAILURE_TYPE_OFF
    STUCK = mav.FAILURE_TYPE_STUCK
    GARBAGE = mav.FAILURE_TYPE_GARBAGE
    WRONG = mav.FAILURE_TYPE_WRONG
    SLOW = mav.FAILURE_TYPE_SLOW
    DELAYED = mav.FAILURE_TYPE_DELAYED
    INTERMITTENT = mav.FAILURE_TYPE_INTERMITTENT

    @property
    def key(self) -> str:
        return self.name.lower()


_COMMAND_LONG = mav.MAVLink_command_long_message
_CL_FORMAT = _COMMAND_LONG.unpacker  # wire order: param1..7, command, target sys/comp, confirmation


def encode_inject(
    unit: int, ftype: int, instance: int, seq: int, sysid: int, compid: int, target_sysid: int, target_compid: int
) -> bytes:
    """The COMMAND_LONG (MAV_CMD_INJECT_FAILURE) the autopilot forwards to the simulator on
    the HIL link (pymavlink packs it: a rare frame, not the hot path)."""
    m = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    m.seq = seq & 0xFF
    msg = _COMMAND_LONG(
        target_sysid,
        target_compid,
        MAV_CMD_INJECT_FAILURE,
        0,
        float(unit),
        float(ftype),
        float(instance),
        0.0,
        0.0,
        0.0,
        0.0,
    )
    return bytes(msg.pack(m))


def decode_inject(data: bytes, sysid: int, compid: int) -> tuple[int, int, int] | None:
    """(unit, type, instance) of an unsigned MAVLink 2 COMMAND_LONG MAV_CMD_INJECT_FAILURE
    from (``sysid``, ``compid``) with a sound CRC, else None (the HIL link guard has already
    checked the peer and stripped a signature)."""
    if len(data) < framing.MIN_FRAME_V2 or data[0] != framing.STX_V2 or data[2] != 0:
        return None
    n = data[1]
    if len(data) != framing.HEADER_V2 + n + framing.CRC_LEN or framing.msgid_of(data) != _COMMAND_LONG.id:
        return None
    crc = data[10 + n] | data[11 + n] << 8
    if framing.x25_crc(data[1 : 10 + n] + bytes([_COMMAND_LONG.crc_extra])) != crc:
        return None
    if data[5] != sysid or data[6] != compid:
        return None
    size = _CL_FORMAT.size
    p = _CL_FORMAT.unpack(data[10 : 10 + n].ljust(size, b"\0")[:size])
    if p[7] != MAV_CMD_INJECT_FAILURE or not all(math.isfinite(x) for x in p[:3]):
        return None
    return int(round(p[0])), int(round(p[1])), int(round(p[2]))


__all__ = ["MAV_CMD_INJECT_FAILURE", "FailureUnit", "FailureType", "encode_inject", "decode_inject"]
