"""The HIL wire contract: message layout, units, channel map and flags, for both processes.

The simulator defines the HIL interface (as PX4's simulator does); the autopilot imports
this module. There is one codec: MAVLink 2 frames of ``HIL_STATE`` (#90), ``HIL_SENSOR``
(#107), ``HIL_GPS`` (#113) and ``HIL_ACTUATOR_CONTROLS`` (#93) packed from pymavlink's own
generated message layout (struct format, field order, CRC_EXTRA), with the X.25
(CRC-16/MCRF4XX) checksum. Packing,
parsing, CRC and validation are compiled (numba) so that each core's hot path is one call to
decode and one step kernel that also frames the reply; the Python API is built on the same
functions. Frames are byte-identical to pymavlink's (tested).

Units. SI and radians inside; MAVLink units only here:
    HIL_STATE: time_usec [µs of simulation time], attitude [rad, float32], rates
    [rad/s, float32], lat/lon [degE7], alt [mm AMSL], vx/vy/vz [cm/s NED], x/y/zacc [mG,
    body-frame specific force, 1 g = 9.80665 m/s²]. Integers are rounded half away from zero
    and clamped to their field's range.
    HIL_SENSOR (#107, sensor-level HIL, :mod:`sitl.sensors`): time_usec [µs], x/y/zacc
    [m/s², body FRD specific force], x/y/zgyro [rad/s, body FRD], x/y/zmag [gauss, body
    FRD], abs_pressure and diff_pressure [hPa on the wire, Pa decoded], pressure_alt [m],
    temperature [°C], all float32; fields_updated (uint32 bitmask, :class:`SensorUpdated`),
    id (extension, uint8). Decoded as float64[N_IMU] indexed by IMU_*.
    HIL_GPS (#113): lat/lon [degE7], alt [mm AMSL], vn/ve/vd [cm/s NED], vel [cm/s ground
    speed of (vn, ve)], cog [cdeg, 0..35999, course of (vn, ve)], eph/epv [cm: MAVLink calls them
    HDOP/VDOP × 100, but PX4's simulator receiver reads them as cm (eph · 1e-2 → metres) and
    jMAVSim and Gazebo send standard deviations in cm, so we map eph = σ_h [m] · 100],
    fix_type, satellites_visible, id and yaw [cdeg, 0 = unknown] (extensions). Decoded as
    float64[N_GPS] indexed by GPS_* (vel, cog and yaw are not decoded: vn, ve carry them).
    HIL_ACTUATOR_CONTROLS channel map (default, configurable): controls[0] elevator δ1LR,
    [1] outboard tailerons δ2LR, [2] split drag rudders δ3, each normalised to [−1, 1]
    against its limit; [3] throttle 0..1; the rest 0. mode = SAFETY_ARMED | HIL_ENABLED;
    flags bit 0 = lockstep.

Receive-path validation (what a receiver accepts beyond a well-formed frame: finite,
physically possible values) is one table at the end of this module, used by both cores.

Conversions are compiled functions, so the in-process loop that skips the bytes
(``wire=True`` in :mod:`sitl.flight.in_process`) quantises exactly as the frames do.
"""

from __future__ import annotations

import enum
import math
import struct
import sys
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit
from pymavlink.dialects.v20 import common as mavlink2

from sitl.aircraft import (
    ELEVATOR_LIMIT_RAD,
    MU,
    RUDDER_LIMIT_RAD,
    TAILERON_LIMIT_RAD,
    THETA,
    U_DELTA1,
    U_DELTA2,
    U_DELTA3,
    U_THROTTLE,
    Q,
)
from sitl.link.framing import CRC_LEN, HEADER_V2, IFLAG_SIGNED, MIN_FRAME_V2, SIGNATURE_LEN, STX_V2
from sitl.parameters import ParamBlock, param

MSG_HIL_STATE = mavlink2.MAVLink_hil_state_message
MSG_HIL_ACTUATOR_CONTROLS = mavlink2.MAVLink_hil_actuator_controls_message
MSG_HEARTBEAT = mavlink2.MAVLink_heartbeat_message
MSG_TIMESYNC = mavlink2.MAVLink_timesync_message
MSG_HIL_SENSOR = mavlink2.MAVLink_hil_sensor_message
MSG_HIL_GPS = mavlink2.MAVLink_hil_gps_message

MODE_ARMED_HIL = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED | mavlink2.MAV_MODE_FLAG_HIL_ENABLED
FLAG_LOCKSTEP = mavlink2.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP

G0_M_S2 = 9.80665          # MAVLink's 1 g for mG fields
EARTH_RADIUS_M = 6378137.0

#: Default IDs: the simulator and the autopilot differ from a GCS (255) and from each other.
SIM_SYSID, SIM_COMPID = 1, mavlink2.MAV_COMP_ID_ALL + 0 or 0
SIM_COMPID = 200            # not a MAV_COMP_ID a GCS would use
AUTOPILOT_SYSID, AUTOPILOT_COMPID = 1, mavlink2.MAV_COMP_ID_AUTOPILOT1


@dataclass(frozen=True)
class ChannelMap(ParamBlock):
    """Which control channel drives which effector, and the normalisation limits."""

    ch_elevator: float = param(0, 0, 15, "-", "controls[] index of δ1LR", "HIL_CH_ELEV")
    ch_taileron: float = param(1, 0, 15, "-", "controls[] index of δ2LR", "HIL_CH_TAIL")
    ch_rudder: float = param(2, 0, 15, "-", "controls[] index of δ3", "HIL_CH_RUDD")
    ch_throttle: float = param(3, 0, 15, "-", "controls[] index of throttle", "HIL_CH_THR")
    elevator_limit_rad: float = param(ELEVATOR_LIMIT_RAD, 0.01, 1.5, "rad", "δ1LR at |control| = 1", "HIL_ELEV_LIM")
    taileron_limit_rad: float = param(TAILERON_LIMIT_RAD, 0.01, 1.5, "rad", "δ2LR at |control| = 1", "HIL_TAIL_LIM")
    rudder_limit_rad: float = param(RUDDER_LIMIT_RAD, 0.01, 1.5, "rad", "δ3 at |control| = 1", "HIL_RUDD_LIM")

    def __post_init__(self) -> None:
        super().__post_init__()
        chans = [self.ch_elevator, self.ch_taileron, self.ch_rudder, self.ch_throttle]
        if len(set(chans)) != 4 or any(c != int(c) for c in chans):
            from sitl.parameters import ParameterError

            raise ParameterError(f"channel map needs four distinct integer channels, got {chans}")


#: Kernel-side indices of ChannelMap.to_array() (field order).
CM_ELEVATOR, CM_TAILERON, CM_RUDDER, CM_THROTTLE, CM_ELEVATOR_LIM, CM_TAILERON_LIM, CM_RUDDER_LIM = range(7)


@dataclass(frozen=True)
class Geodesy(ParamBlock):
    """Where the straight, wings-level track starts and which way it points."""

    lat0_deg: float = param(47.397742, -89.0, 89.0, "deg", "start latitude", "SIM_LAT0")
    lon0_deg: float = param(8.545594, -180.0, 180.0, "deg", "start longitude", "SIM_LON0")
    heading_rad: float = param(0.0, -math.pi, math.pi, "rad", "track heading (0 = north)", "SIM_HDG")


# ---------------------------------------------------------------- sensor-level HIL vectors
#
# The decoded HIL_SENSOR and HIL_GPS messages, SI (what :mod:`sitl.sensors` produces and the
# autopilot's estimator reads). Body axes are FRD (x forward, y right, z down) as MAVLink's.

#: HIL_SENSOR, decoded: specific force [m/s²], body rates [rad/s], magnetic field [gauss],
#: absolute and differential pressure [Pa], pressure altitude [m], temperature [°C], and
#: fields_updated (the uint32 bitmask as a float64; exact).
(IMU_AX, IMU_AY, IMU_AZ, IMU_GX, IMU_GY, IMU_GZ, IMU_MX, IMU_MY, IMU_MZ, IMU_P_ABS_PA,
 IMU_P_DIFF_PA, IMU_ALT_M, IMU_TEMP_DEGC, IMU_FIELDS) = range(14)
N_IMU = 14

#: HIL_GPS, decoded: latitude, longitude [deg], altitude [m AMSL], velocity [m/s NED],
#: horizontal and vertical position accuracy [m] (eph, epv; see the module docstring),
#: fix type (GPS_FIX_TYPE) and satellites visible.
GPS_LAT_DEG, GPS_LON_DEG, GPS_ALT_M, GPS_VN, GPS_VE, GPS_VD, GPS_EPH_M, GPS_EPV_M, GPS_FIX, GPS_SATS = range(10)
N_GPS = 10


def _updated(name: str, bit: int) -> int:
    """A HIL_SENSOR_UPDATED_FLAGS value from the installed dialect (older ones lack the enum)."""
    return int(getattr(mavlink2, "HIL_SENSOR_UPDATED_" + name, 1 << bit))


class SensorUpdated(enum.IntFlag):
    """HIL_SENSOR ``fields_updated`` bits (MAVLink's HIL_SENSOR_UPDATED_FLAGS): which fields
    hold a new sample; RESET (bit 31) says the sensors were (re-)initialised (the first
    sample of a simulation), so the receiver restarts its estimator."""

    XACC = _updated("XACC", 0)
    YACC = _updated("YACC", 1)
    ZACC = _updated("ZACC", 2)
    XGYRO = _updated("XGYRO", 3)
    YGYRO = _updated("YGYRO", 4)
    ZGYRO = _updated("ZGYRO", 5)
    XMAG = _updated("XMAG", 6)
    YMAG = _updated("YMAG", 7)
    ZMAG = _updated("ZMAG", 8)
    ABS_PRESSURE = _updated("ABS_PRESSURE", 9)
    DIFF_PRESSURE = _updated("DIFF_PRESSURE", 10)
    PRESSURE_ALT = _updated("PRESSURE_ALT", 11)
    TEMPERATURE = _updated("TEMPERATURE", 12)
    RESET = _updated("RESET", 31)


# Plain ints of the groups, for compiled code and for tests.
UPDATED_ACCEL = int(SensorUpdated.XACC | SensorUpdated.YACC | SensorUpdated.ZACC)
UPDATED_GYRO = int(SensorUpdated.XGYRO | SensorUpdated.YGYRO | SensorUpdated.ZGYRO)
UPDATED_MAG = int(SensorUpdated.XMAG | SensorUpdated.YMAG | SensorUpdated.ZMAG)
UPDATED_BARO = int(SensorUpdated.ABS_PRESSURE | SensorUpdated.PRESSURE_ALT | SensorUpdated.TEMPERATURE)
UPDATED_DIFF_PRESSURE = int(SensorUpdated.DIFF_PRESSURE)
UPDATED_ALL = UPDATED_ACCEL | UPDATED_GYRO | UPDATED_MAG | UPDATED_BARO | UPDATED_DIFF_PRESSURE
UPDATED_RESET = int(SensorUpdated.RESET)
assert UPDATED_ALL == 0x1FFF and UPDATED_RESET == 1 << 31


class Protocol(enum.Enum):
    """What the simulator sends each step: ``STATE`` a HIL_STATE (the state the plant has);
    ``SENSORS`` a HIL_SENSOR (+ a HIL_GPS when due, sent before it) as a real flight
    controller in HIL reads them. Either way the autopilot answers each step (the HIL_STATE or
    the HIL_SENSOR) with one HIL_ACTUATOR_CONTROLS of the same time_usec."""

    STATE = "state"
    SENSORS = "sensors"


#: GPS_FIX_TYPE of a 3D fix, and the largest fix type MAVLink defines.
GPS_FIX_3D = mavlink2.GPS_FIX_TYPE_3D_FIX
GPS_FIX_MAX = mavlink2.GPS_FIX_TYPE_ENUM_END - 1


# ---------------------------------------------------------------- compiled conversions

@njit(cache=True)
def _round_int(v: float, lo: float, hi: float) -> int:
    if not math.isfinite(v):
        v = 0.0 if math.isnan(v) else (hi if v > 0 else lo)
    r = math.floor(v + 0.5) if v >= 0.0 else -math.floor(-v + 0.5)
    return int(min(max(r, lo), hi))


@njit(cache=True)
def _f32(v: float) -> float:
    return float(np.float32(v))


I16 = 32767.0
I32 = 2147483647.0


@njit(cache=True)
def velocity_ned(v_m_s: float, mu: float, hdg: float) -> tuple[float, float, float]:
    """Velocity [m/s NED] of airspeed ``v_m_s`` at flight-path angle ``mu`` along heading
    ``hdg`` [rad] (no wind, wings level)."""
    vh = v_m_s * math.cos(mu)
    return vh * math.cos(hdg), vh * math.sin(hdg), -v_m_s * math.sin(mu)


@njit(cache=True)
def lat_lon_deg(north_m: float, east_m: float, geo: np.ndarray) -> tuple[float, float]:
    """Latitude, longitude [deg] of a point ``north_m``, ``east_m`` from the start (flat
    earth, sphere of EARTH_RADIUS_M; ``geo`` = :meth:`Geodesy.to_array`)."""
    lat0 = geo[0] * math.pi / 180.0
    lat = geo[0] + (north_m / EARTH_RADIUS_M) * 180.0 / math.pi
    lon = geo[1] + (east_m / (EARTH_RADIUS_M * math.cos(lat0))) * 180.0 / math.pi
    return lat, lon


@njit(cache=True)
def state_to_wire(t_us: int, x: np.ndarray, track_m: float, v_m_s: float, fx: float, fz: float,
                  geo: np.ndarray):
    """Plant state → HIL_STATE field values (wire units, already quantised), in field order."""
    theta = x[THETA]
    hdg = geo[2]
    vn, ve, vd = velocity_ned(v_m_s, x[MU], hdg)
    lat, lon = lat_lon_deg(track_m * math.cos(hdg), track_m * math.sin(hdg), geo)
    mg = 1000.0 / G0_M_S2
    return (t_us, 0.0, _f32(theta), _f32(hdg), 0.0, _f32(x[Q]), 0.0,
            _round_int(lat * 1e7, -I32, I32), _round_int(lon * 1e7, -I32, I32),
            _round_int(x[0] * 1000.0, -I32, I32),
            _round_int(vn * 100.0, -I16, I16), _round_int(ve * 100.0, -I16, I16),
            _round_int(vd * 100.0, -I16, I16),
            _round_int(fx * mg, -I16, I16), 0, _round_int(fz * mg, -I16, I16))


@njit(cache=True)
def wire_to_measurement(pitch: float, pitchspeed: float, alt_mm: int, vx_cm_s: int, vy_cm_s: int,
                        vz_cm_s: int, xacc_mg: int, zacc_mg: int) -> np.ndarray:
    """HIL_STATE fields → estimator measurement [h, v_n, v_e, v_d, θ, q, f_x, f_z] (SI)."""
    m = np.empty(8)
    m[0] = alt_mm * 1e-3
    m[1] = vx_cm_s * 1e-2
    m[2] = vy_cm_s * 1e-2
    m[3] = vz_cm_s * 1e-2
    m[4] = pitch
    m[5] = pitchspeed
    m[6] = xacc_mg * (G0_M_S2 * 1e-3)
    m[7] = zacc_mg * (G0_M_S2 * 1e-3)
    return m


@njit(cache=True)
def _norm(v: float, lim: float, lo: float) -> float:
    if math.isnan(v):
        return 0.0
    return _f32(min(max(v / lim, lo), 1.0))


@njit(cache=True)
def actuators_to_controls(u: np.ndarray, cmap: np.ndarray) -> np.ndarray:
    """Effector commands [δ1, δ2, δ3 rad, throttle] → 16 normalised float32 controls."""
    c = np.zeros(16)
    c[int(cmap[CM_ELEVATOR])] = _norm(u[U_DELTA1], cmap[CM_ELEVATOR_LIM], -1.0)
    c[int(cmap[CM_TAILERON])] = _norm(u[U_DELTA2], cmap[CM_TAILERON_LIM], -1.0)
    c[int(cmap[CM_RUDDER])] = _norm(u[U_DELTA3], cmap[CM_RUDDER_LIM], -1.0)
    c[int(cmap[CM_THROTTLE])] = _norm(u[U_THROTTLE], 1.0, 0.0)
    return c


@njit(cache=True)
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


# ---------------------------------------------------------------- MAVLink 2 framing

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
_HIL_STATE_PACK = struct.Struct("<Q6f3i6h")  # = pymavlink's '<Qffffffiiihhhhhh' (wire order = declaration order)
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
assert TIMESYNC.packer.format.startswith("<qq")  # tc1, ts1 [ns] (newer definitions append target ids)

# Compile-time constants of the compiled codec (msgid, CRC_EXTRA, payload length).
_ST_ID, _ST_CRC, _ST_LEN = HIL_STATE.msgid, HIL_STATE.crc_extra, HIL_STATE.length
_AC_ID, _AC_CRC, _AC_LEN = HIL_ACTUATOR_CONTROLS.msgid, HIL_ACTUATOR_CONTROLS.crc_extra, HIL_ACTUATOR_CONTROLS.length
_HB_ID, _HB_CRC, _HB_LEN = HEARTBEAT.msgid, HEARTBEAT.crc_extra, HEARTBEAT.length
_TS_ID, _TS_CRC, _TS_LEN = TIMESYNC.msgid, TIMESYNC.crc_extra, TIMESYNC.length
_SE_ID, _SE_CRC, _SE_LEN = HIL_SENSOR.msgid, HIL_SENSOR.crc_extra, HIL_SENSOR.length
_GP_ID, _GP_CRC, _GP_LEN = HIL_GPS.msgid, HIL_GPS.crc_extra, HIL_GPS.length
#: Longest frame the compiled encoders write [bytes] (header 10 + payload + CRC 2).
FRAME_MAX = HEADER_V2 + max(_ST_LEN, _AC_LEN, _SE_LEN, _GP_LEN) + CRC_LEN


# ---------------------------------------------------------------- compiled codec
#
# The frames of the hot path are packed and parsed in compiled code (one call per side per
# step instead of a dozen Python calls: measured, sitl/flight/bench.py). The Python API below
# (frame, encode_*, decode, check_*) is built on the same compiled functions, so there is one
# codec, and the tests hold it byte-identical to pymavlink.

@njit(cache=True)
def _x25(buf: np.ndarray, start: int, stop: int, extra: int) -> int:
    """MAVLink's X.25 CRC of ``buf[start:stop]`` followed by the byte ``extra``."""
    crc = 0xFFFF
    for i in range(start, stop + 1):
        b = buf[i] if i < stop else extra
        tmp = (b ^ crc) & 0xFF
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


@njit(cache=True)
def _finish_frame(buf: np.ndarray, length: int, msgid: int, crc_extra: int, seq: int, sysid: int,
                  compid: int) -> int:
    """Header and CRC around the payload already in ``buf[10:10 + length]``, trailing zeros
    stripped (MAVLink 2; one byte kept); returns the frame length [bytes]."""
    n = length
    while n > 1 and buf[9 + n] == 0:
        n -= 1
    buf[0] = STX_V2
    buf[1] = n
    buf[2] = 0
    buf[3] = 0
    buf[4] = seq & 0xFF
    buf[5] = sysid & 0xFF
    buf[6] = compid & 0xFF
    buf[7] = msgid & 0xFF
    buf[8] = (msgid >> 8) & 0xFF
    buf[9] = (msgid >> 16) & 0xFF
    crc = _x25(buf, 1, 10 + n, crc_extra)
    buf[10 + n] = crc & 0xFF
    buf[11 + n] = crc >> 8
    return 12 + n


@njit(cache=True)
def _put(buf: np.ndarray, at: int, payload: np.ndarray) -> None:
    for i in range(payload.size):
        buf[at + i] = payload[i]


@njit(cache=True)
def state_frame_into(buf: np.ndarray, fields, seq: int, sysid: int, compid: int) -> int:
    """HIL_STATE frame of ``fields`` (the 16 values of :func:`state_to_wire`, wire order)
    written into ``buf`` (≥ FRAME_MAX bytes); returns its length."""
    pl = np.zeros(_ST_LEN, np.uint8)   # aligned: fields are views at their natural offsets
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
    return _finish_frame(buf, _ST_LEN, _ST_ID, _ST_CRC, seq, sysid, compid)


@njit(cache=True)
def controls_frame_into(buf: np.ndarray, time_usec: int, controls: np.ndarray, mode: int, flags: int,
                        seq: int, sysid: int, compid: int) -> int:
    """HIL_ACTUATOR_CONTROLS frame (16 ``controls``) written into ``buf``; returns its length."""
    pl = np.zeros(_AC_LEN + 7, np.uint8)   # rounded up to 8 for the views
    q = pl[0:16].view(np.uint64)
    q[0] = time_usec
    q[1] = flags
    c = pl[16:80].view(np.float32)
    for i in range(16):
        c[i] = controls[i]
    pl[80] = mode
    _put(buf, 10, pl[:_AC_LEN])
    return _finish_frame(buf, _AC_LEN, _AC_ID, _AC_CRC, seq, sysid, compid)


U16 = 65535.0
U32 = 4294967295.0


@njit(cache=True)
def sensor_frame_into(buf: np.ndarray, time_usec: int, v: np.ndarray, sensor_id: int, seq: int,
                      sysid: int, compid: int) -> int:
    """HIL_SENSOR frame of the decoded vector ``v`` (float64[N_IMU], SI: pressures in Pa go
    out in hPa; fields_updated rounded and clamped to uint32) written into ``buf``
    (≥ FRAME_MAX bytes); returns its length."""
    pl = np.zeros(_SE_LEN + (-_SE_LEN) % 8, np.uint8)   # rounded up to 8 for the views
    pl[0:8].view(np.uint64)[0] = np.uint64(time_usec)
    f = pl[8:60].view(np.float32)
    for i in range(9):
        f[i] = v[IMU_AX + i]
    f[9] = v[IMU_P_ABS_PA] / 100.0      # exact inverse of the decoder's × 100 on float32 values
    f[10] = v[IMU_P_DIFF_PA] / 100.0
    f[11] = v[IMU_ALT_M]
    f[12] = v[IMU_TEMP_DEGC]
    pl[60:64].view(np.uint32)[0] = np.uint32(_round_int(v[IMU_FIELDS], 0.0, U32))
    pl[64] = sensor_id & 0xFF
    _put(buf, 10, pl[:_SE_LEN])
    return _finish_frame(buf, _SE_LEN, _SE_ID, _SE_CRC, seq, sysid, compid)


@njit(cache=True)
def gps_to_wire(v: np.ndarray):
    """Decoded HIL_GPS vector (float64[N_GPS], SI) → the integer wire fields (lat, lon [degE7],
    alt [mm], eph, epv [cm], vel [cm/s], vn, ve, vd [cm/s], cog [cdeg], fix_type, satellites),
    rounded half away from zero and clamped to each field's range. vel and cog are those of
    the rounded (vn, ve) [cm/s], cog in [0, 36000), so decoding and encoding again gives the
    same frame."""
    vn = _round_int(v[GPS_VN] * 100.0, -I16, I16)
    ve = _round_int(v[GPS_VE] * 100.0, -I16, I16)
    cog_deg = math.atan2(ve, vn) * 180.0 / math.pi
    if cog_deg < 0.0:
        cog_deg += 360.0
    cog = _round_int(cog_deg * 100.0, 0.0, 36000.0)
    if cog == 36000:
        cog = 0
    return (_round_int(v[GPS_LAT_DEG] * 1e7, -I32, I32), _round_int(v[GPS_LON_DEG] * 1e7, -I32, I32),
            _round_int(v[GPS_ALT_M] * 1000.0, -I32, I32),
            _round_int(v[GPS_EPH_M] * 100.0, 0.0, U16), _round_int(v[GPS_EPV_M] * 100.0, 0.0, U16),
            _round_int(math.hypot(vn, ve), 0.0, U16), vn, ve,
            _round_int(v[GPS_VD] * 100.0, -I16, I16), cog,
            _round_int(v[GPS_FIX], 0.0, 255.0), _round_int(v[GPS_SATS], 0.0, 255.0))


@njit(cache=True)
def gps_frame_into(buf: np.ndarray, time_usec: int, v: np.ndarray, gps_id: int, yaw_cdeg: int,
                   seq: int, sysid: int, compid: int) -> int:
    """HIL_GPS frame of the decoded vector ``v`` (float64[N_GPS], SI; :func:`gps_to_wire`)
    with extensions id and yaw [cdeg, 0 = unknown] written into ``buf``; returns its length."""
    lat, lon, alt, eph, epv, vel, vn, ve, vd, cog, fix, sats = gps_to_wire(v)
    pl = np.zeros(_GP_LEN + (-_GP_LEN) % 8, np.uint8)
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
    _put(buf, 10, pl[:_GP_LEN])
    return _finish_frame(buf, _GP_LEN, _GP_ID, _GP_CRC, seq, sysid, compid)


@njit(cache=True)
def _signed_flag_crc_deltas() -> np.ndarray:
    """What setting ``incompat_flags`` bit 0 (IFLAG_SIGNED) does to a MAVLink 2 frame's CRC,
    per payload length n (0..255). The X.25 CRC is linear over GF(2): flipping one input bit
    changes the CRC by a value that depends only on how many bytes follow it (here n + 8:
    the rest of the header, the payload and CRC_EXTRA), not on the message or CRC_EXTRA."""
    out = np.zeros(256, np.int64)
    buf = np.zeros(12 + 255, np.uint8)
    for n in range(256):
        buf[2] = 0
        plain = _x25(buf, 1, 10 + n, 0)
        buf[2] = IFLAG_SIGNED
        out[n] = plain ^ _x25(buf, 1, 10 + n, 0)
    return out


#: The CRC change of the signed flag per payload length (:func:`_signed_flag_crc_deltas`).
SIGNED_FLAG_CRC_DELTA: tuple[int, ...] = tuple(int(d) for d in _signed_flag_crc_deltas())
_SIGNED_BYTE, _UNSIGNED_BYTE = bytes((IFLAG_SIGNED,)), bytes((0,))


def with_signed_flag(frame: bytes) -> bytes:
    """An unsigned MAVLink 2 frame with IFLAG_SIGNED set and its CRC changed to match: ready
    for :meth:`sitl.signing.Signing.sign_frame` to append the signature block (the
    compiled encoders frame unsigned; signing is the link's, not the codec's). Unchanged if
    not such a frame.

    Per frame on the hot path of a signed link, so no compiled call (a numba call taking
    bytes costs more than this whole function) and no CRC pass: the CRC is corrected by the
    flag's known delta. A wrong CRC stays wrong (the receiver still refuses it)."""
    if len(frame) < MIN_FRAME_V2 or frame[0] != STX_V2 or frame[2] != 0 or len(frame) != MIN_FRAME_V2 + frame[1]:
        return frame
    crc = (frame[-2] | frame[-1] << 8) ^ SIGNED_FLAG_CRC_DELTA[frame[1]]
    return b"".join((frame[:2], _SIGNED_BYTE, frame[3:-2], crc.to_bytes(2, "little")))


def without_signature(frame: bytes) -> bytes:
    """A signed MAVLink 2 frame (its signature already checked) as the unsigned frame the
    cores parse: block dropped, IFLAG_SIGNED cleared, CRC changed to match (as
    :func:`with_signed_flag`; a wrong CRC stays wrong, and the core refuses it). Unchanged if
    not such a frame."""
    if (len(frame) < MIN_FRAME_V2 + SIGNATURE_LEN or frame[0] != STX_V2 or frame[2] != IFLAG_SIGNED
            or len(frame) != MIN_FRAME_V2 + SIGNATURE_LEN + frame[1]):
        return frame
    crc = (frame[-15] | frame[-14] << 8) ^ SIGNED_FLAG_CRC_DELTA[frame[1]]
    return b"".join((frame[:2], _UNSIGNED_BYTE, frame[3:-15], crc.to_bytes(2, "little")))


# Integer codes of the compiled receive path: 0 accepted, HEARTBEAT (ignored uncounted), or
# the 1-based index of a Drop kind in DROP_OF_CODE.
OK = 0
HEARTBEAT_CODE = -1
#: A TIMESYNC (#111) from the expected peer: fields[0] = tc1, fields[1] = ts1 [ns].
TIMESYNC_CODE = -2
(C_TOO_SHORT, C_NOT_MAVLINK2, C_BAD_LENGTH, C_BAD_CRC, C_SIGNED, C_UNKNOWN_MSG, C_WRONG_SOURCE,
 C_NOT_FINITE, C_OUT_OF_RANGE, C_STALE_TIME) = range(1, 11)


@njit(cache=True)
def parse_frame(data) -> tuple:
    """(code, msgid, seq, sysid, compid, payload zero-padded to the message's length) of one
    MAVLink 2 frame of a HIL-link message; ``code`` 0 or a framing Drop code. Never raises."""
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
    if msgid == _ST_ID:
        crc_extra, length = _ST_CRC, _ST_LEN
    elif msgid == _AC_ID:
        crc_extra, length = _AC_CRC, _AC_LEN
    elif msgid == _HB_ID:
        crc_extra, length = _HB_CRC, _HB_LEN
    elif msgid == _TS_ID:
        crc_extra, length = _TS_CRC, _TS_LEN
    elif msgid == _SE_ID:
        crc_extra, length = _SE_CRC, _SE_LEN
    elif msgid == _GP_ID:
        crc_extra, length = _GP_CRC, _GP_LEN
    else:
        return C_UNKNOWN_MSG, msgid, 0, 0, 0, empty
    crc = np.int64(data[10 + n]) | (np.int64(data[11 + n]) << 8)
    if _x25(data, 1, 10 + n, crc_extra) != crc:
        return C_BAD_CRC, msgid, 0, 0, 0, empty
    if incompat & IFLAG_SIGNED:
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
    if msgid == _HB_ID:
        return HEARTBEAT_CODE
    if msgid != _TS_ID:
        return C_UNKNOWN_MSG
    if sy != sysid or co != compid:
        return C_WRONG_SOURCE
    q = pl[0:16].view(np.int64)
    v[0] = q[0]
    v[1] = q[1]
    return TIMESYNC_CODE


def encode_timesync(tc1_ns: int, ts1_ns: int, seq: int, sysid: int, compid: int) -> bytes:
    """TIMESYNC (#111) frame: a request has tc1 = 0 and ts1 = the sender's clock; the answer
    carries tc1 = the answerer's clock and ts1 echoed (MAVLink's time synchronisation)."""
    payload = TIMESYNC.packer.pack(int(tc1_ns), int(ts1_ns), *([0] * (len(TIMESYNC.wire_order) - 2)))
    return frame(TIMESYNC, payload, seq, sysid, compid)


def x25_crc(data: bytes) -> int:
    """CRC-16/MCRF4XX (MAVLink's X.25) of ``data`` (the compiled codec's CRC)."""
    if not data:
        return 0xFFFF
    return _x25(np.frombuffer(data, np.uint8), 0, len(data) - 1, data[-1])


def frame(layout: MessageLayout, payload: bytes, seq: int, sysid: int, compid: int) -> bytes:
    """A MAVLink 2 frame around ``payload`` (trailing zeros stripped, as MAVLink 2 requires)."""
    buf = np.zeros(12 + len(payload), np.uint8)
    buf[10:10 + len(payload)] = np.frombuffer(payload, np.uint8)
    n = _finish_frame(buf, len(payload), layout.msgid, layout.crc_extra, seq, sysid, compid)
    return buf[:n].tobytes()


def encode_hil_state(fields: tuple, seq: int, sysid: int, compid: int) -> bytes:
    """HIL_STATE frame from the 16 field values of :func:`state_to_wire`."""
    buf = np.empty(FRAME_MAX, np.uint8)
    n = state_frame_into(buf, (np.uint64(fields[0]), *(float(v) for v in fields[1:7]),
                               *(int(v) for v in fields[7:16])), seq, sysid, compid)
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


class Drop(enum.Enum):
    """Why a datagram was not accepted (counted per kind by the receiver)."""

    TOO_SHORT = "too_short"
    NOT_MAVLINK2 = "not_mavlink2"       # wrong magic (MAVLink 1 frames land here)
    BAD_LENGTH = "bad_length"
    BAD_CRC = "bad_crc"
    SIGNED = "signed_unexpected"
    UNKNOWN_MSG = "unknown_msgid"
    WRONG_SOURCE = "wrong_source"
    NOT_FINITE = "not_finite"
    OUT_OF_RANGE = "out_of_range"
    STALE_TIME = "stale_time"


#: The Drop kind of each compiled receive-path code (index = code; 0 and HEARTBEAT_CODE: none).
DROP_OF_CODE = (None, *Drop)
assert [DROP_OF_CODE[c] for c in (C_TOO_SHORT, C_BAD_CRC, C_STALE_TIME)] == [
    Drop.TOO_SHORT, Drop.BAD_CRC, Drop.STALE_TIME]


class Frame(NamedTuple):
    msgid: int
    seq: int
    sysid: int
    compid: int
    fields: tuple  # in wire order


_LAYOUTS = {HIL_STATE.msgid: HIL_STATE, HIL_ACTUATOR_CONTROLS.msgid: HIL_ACTUATOR_CONTROLS,
            MSG_HEARTBEAT.id: HEARTBEAT, MSG_TIMESYNC.id: TIMESYNC, HIL_SENSOR.msgid: HIL_SENSOR,
            HIL_GPS.msgid: HIL_GPS}


def decode(data: bytes) -> Frame | Drop:
    """Parse exactly one MAVLink 2 frame of a HIL-link message; never raises."""
    code, msgid, seq, sysid, compid, pl = parse_frame(data)
    if code != OK:
        return DROP_OF_CODE[code]
    if msgid == _ST_ID:
        t, v = unpack_state(pl)
        fields = (int(t), *(float(x) for x in v[1:7]), *(int(x) for x in v[7:16]))
    elif msgid == _AC_ID:
        t, fl, c, mode = unpack_controls(pl)
        fields = (int(t), int(fl), *(float(x) for x in c), int(mode))
    else:
        layout = _LAYOUTS[msgid]
        fields = layout.packer.unpack(pl[:layout.length].tobytes())
    return Frame(msgid, seq, sysid, compid, fields)


# ---------------------------------------------------------------- receive-path validation
#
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


# ---------------------------------------------------------------- compiled receive path

@njit(cache=True)
def decode_state(data, sysid: int, compid: int):
    """A datagram on the autopilot's HIL link → (code, time_usec, float64[16] fields in wire
    order). ``code``: 0 a sound HIL_STATE from (sysid, compid); HEARTBEAT_CODE; TIMESYNC_CODE
    (fields[0:2] = tc1, ts1); else the Drop code, checked in the order of :func:`decode`, then
    message, source, content."""
    code, msgid, _, sy, co, pl = parse_frame(data)
    none = np.zeros(16)
    if code != OK:
        return code, np.uint64(0), none
    if msgid != _ST_ID:
        return _other_message(msgid, pl, sy, co, sysid, compid, none), np.uint64(0), none
    if sy != sysid or co != compid:
        return C_WRONG_SOURCE, np.uint64(0), none
    t, v = unpack_state(pl)
    return state_code(v), t, v


@njit(cache=True)
def decode_controls(data, sysid: int, compid: int):
    """A datagram on the simulator's HIL link → (code, time_usec, float64[16] controls), as
    :func:`decode_state` for HIL_ACTUATOR_CONTROLS."""
    code, msgid, _, sy, co, pl = parse_frame(data)
    none = np.zeros(16)
    if code != OK:
        return code, np.uint64(0), none
    if msgid != _AC_ID:
        return _other_message(msgid, pl, sy, co, sysid, compid, none), np.uint64(0), none
    if sy != sysid or co != compid:
        return C_WRONG_SOURCE, np.uint64(0), none
    t, _, c, _ = unpack_controls(pl)
    return controls_code(c), t, c


@njit(cache=True)
def _decode_sensors(data, sysid: int, compid: int, sensor: bool, gps: bool):
    """The receive path of the sensor-level link: HIL_SENSOR if ``sensor``, HIL_GPS if
    ``gps``, checked in the order of :func:`decode_state` (framing, message, source,
    content) → (code, msgid, time_usec, decoded vector)."""
    code, msgid, _, sy, co, pl = parse_frame(data)
    none = np.zeros(N_IMU)
    if code != OK:
        return code, msgid, np.uint64(0), none
    if not ((sensor and msgid == _SE_ID) or (gps and msgid == _GP_ID)):
        return _other_message(msgid, pl, sy, co, sysid, compid, none), msgid, np.uint64(0), none
    if sy != sysid or co != compid:
        return C_WRONG_SOURCE, msgid, np.uint64(0), none
    if msgid == _SE_ID:
        t, v = unpack_sensor(pl)
        return sensor_code(v), msgid, t, v
    t, v = unpack_gps(pl)
    return gps_code(v), msgid, t, v


@njit(cache=True)
def decode_sensor_frame(data, sysid: int, compid: int):
    """A datagram on the autopilot's sensor-level HIL link → (code, msgid, time_usec, v):
    one call for either message. ``code`` as :func:`decode_state` (0 a sound HIL_SENSOR or
    HIL_GPS from (sysid, compid); HEARTBEAT_CODE; TIMESYNC_CODE with v[0:2] = tc1, ts1; else
    the Drop code). ``msgid`` tells which vector ``v`` is: float64[N_IMU] for HIL_SENSOR
    (IMU_*), float64[N_GPS] for HIL_GPS (GPS_*)."""
    return _decode_sensors(data, sysid, compid, True, True)


@njit(cache=True)
def decode_hil_sensor(data, sysid: int, compid: int):
    """(code, time_usec, float64[N_IMU]) as :func:`decode_state`, for HIL_SENSOR alone (a
    HIL_GPS is UNKNOWN_MSG here)."""
    code, _, t, v = _decode_sensors(data, sysid, compid, True, False)
    return code, t, v


@njit(cache=True)
def decode_hil_gps(data, sysid: int, compid: int):
    """(code, time_usec, float64[N_GPS]) as :func:`decode_state`, for HIL_GPS alone (a
    HIL_SENSOR is UNKNOWN_MSG here)."""
    code, _, t, v = _decode_sensors(data, sysid, compid, False, True)
    return code, t, v[:N_GPS].copy()
