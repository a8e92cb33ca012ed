"""Telemetry streams and the messages a ground station may request: rates per link
(MAV_CMD_SET_MESSAGE_INTERVAL / GET_MESSAGE_INTERVAL / REQUEST_MESSAGE), HEARTBEAT,
AUTOPILOT_VERSION, HOME_POSITION, SYS_STATUS and the vehicle telemetry of a
:class:`autopilot.core.Snapshot` (sources in the package docstring)."""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mav

from autopilot import signals as sig
from autopilot.ground_station import modes
from autopilot.ground_station.missions import mission_current
from autopilot.ground_station.wire import clamp_i32
from autopilot.sensor_health import ALL_BITS
from sitl.aircraft import R2D as DEG_PER_RAD
from sitl.link.hil import I16, I32, round_wire

#: Default stream rates [Hz] per link; 0 = only on request.
STREAM_DEFAULT_HZ: dict[int, float] = {
    mav.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    mav.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
    mav.MAVLINK_MSG_ID_HOME_POSITION: 0.2,
    mav.MAVLINK_MSG_ID_ATTITUDE: 10.0,
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
    mav.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
    mav.MAVLINK_MSG_ID_VFR_HUD: 4.0,
    mav.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT: 4.0,
    mav.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 4.0,
    mav.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT: 2.0,
    mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 0.0,
    mav.MAVLINK_MSG_ID_ALTITUDE: 1.0,
    mav.MAVLINK_MSG_ID_DEBUG_FLOAT_ARRAY: 0.0,
    mav.MAVLINK_MSG_ID_FLIGHT_INFORMATION: 0.0,
}
NEEDS_STATE = frozenset(STREAM_DEFAULT_HZ) - {mav.MAVLINK_MSG_ID_SYS_STATUS, mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
                                                 mav.MAVLINK_MSG_ID_MISSION_CURRENT, mav.MAVLINK_MSG_ID_HOME_POSITION,
                                                 mav.MAVLINK_MSG_ID_FLIGHT_INFORMATION}
MIN_INTERVAL_S = 0.005   # 200 Hz per stream at most
MAX_INTERVAL_US = 2**31 - 1   # longest interval accepted [µs] (MESSAGE_INTERVAL's int32)
NAMED_VALUES = ("H_CMD", "H_D", "HD_DOT", "Z_H", "Z_MU", "Z_TH", "Z_Q", "XMU_R", "XTH_R", "XQ_R",
                "DMU_HAT", "DQ_HAT", "DELTA1", "EMU_ERR", "EQ_ERR")
_NV_INDEX = {"H_D": sig.H_D, "HD_DOT": sig.H_D_DOT, "Z_H": sig.Z_H, "Z_MU": sig.Z_MU, "Z_TH": sig.Z_THETA,
             "Z_Q": sig.Z_Q, "XMU_R": sig.X_MU_R, "XTH_R": sig.X_THETA_R, "XQ_R": sig.X_Q_R,
             "DMU_HAT": sig.D_MU_HAT, "DQ_HAT": sig.D_Q_HAT, "DELTA1": sig.DELTA1}

SENSORS = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL | mav.MAV_SYS_STATUS_SENSOR_GPS
           | mav.MAV_SYS_STATUS_AHRS | mav.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
           | mav.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | mav.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
           | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mav.MAV_SYS_STATUS_PREARM_CHECK)


# ---------------------------------------------------------------------------- rates

def tick(gcs, link_id: int, link, now: float, snap) -> None:
    """Send every stream of ``link`` due at ``now`` (those that need a state only once there is one)."""
    for msgid, iv in link.interval_s.items():
        if iv <= 0 or now < link.due[msgid]:
            continue
        due = link.due[msgid] + iv
        link.due[msgid] = due if due > now else now + iv
        if snap.state is None and msgid in NEEDS_STATE:
            continue
        for m in telemetry(gcs, msgid, snap):
            gcs.send(link_id, m)


def next_due(link, t: float) -> float:
    """The earlier of ``t`` and the next stream due on ``link`` [s wall]."""
    for msgid, iv in link.interval_s.items():
        if iv > 0 and link.due[msgid] < t:
            t = link.due[msgid]
    return t


def reset(link) -> None:
    """Default rates on a new link, every stream due at once."""
    for msgid, hz in STREAM_DEFAULT_HZ.items():
        link.interval_s[msgid] = 1.0 / hz if hz > 0 else 0.0
        link.due[msgid] = -math.inf


def set_interval(gcs, link_id: int, msgid: int, interval_us: float) -> int:
    """MAV_CMD_SET_MESSAGE_INTERVAL: < 0 off, 0 the default, else at most 1/MIN_INTERVAL_S; the MAV_RESULT."""
    link = gcs.links[link_id]
    if msgid not in link.interval_s:
        return mav.MAV_RESULT_UNSUPPORTED
    if not (math.isfinite(interval_us) and interval_us <= MAX_INTERVAL_US):
        return mav.MAV_RESULT_DENIED        # NaN, ±inf, or longer than MESSAGE_INTERVAL can say
    if interval_us < 0:
        link.interval_s[msgid] = 0.0
    elif interval_us == 0:
        hz = STREAM_DEFAULT_HZ[msgid]
        link.interval_s[msgid] = 1.0 / hz if hz > 0 else 0.0
    else:
        link.interval_s[msgid] = max(interval_us * 1e-6, MIN_INTERVAL_S)
    link.due[msgid] = gcs.last_now if gcs.last_now is not None else -math.inf
    return mav.MAV_RESULT_ACCEPTED


def requested(gcs, msgid: int, snap):
    """Messages answering a request for ``msgid``: None unsupported, [] not available yet."""
    if msgid == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
        return [autopilot_version(gcs)]
    if msgid == mav.MAVLINK_MSG_ID_HEARTBEAT:
        return [heartbeat(gcs)]
    if msgid in STREAM_DEFAULT_HZ:
        if snap.state is None and msgid in NEEDS_STATE:
            return []
        return telemetry(gcs, msgid, snap)
    return None


# ---------------------------------------------------------------------------- messages

def heartbeat(gcs):
    base = (mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_HIL_ENABLED
            | mav.MAV_MODE_FLAG_GUIDED_ENABLED)
    if gcs.flying:
        base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
    if gcs.mission_active:
        base |= mav.MAV_MODE_FLAG_AUTO_ENABLED
    status = (mav.MAV_STATE_CRITICAL if gcs.failsafe else
              mav.MAV_STATE_ACTIVE if gcs.flying else mav.MAV_STATE_STANDBY)
    return mav.MAVLink_heartbeat_message(mav.MAV_TYPE_FIXED_WING, mav.MAV_AUTOPILOT_GENERIC, base,
                                         modes.custom_mode(gcs), status, 3)


def autopilot_version(gcs):
    caps = (mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT)
    a, b, c = gcs.config.version
    sw = (a << 24) | (b << 16) | (c << 8) | mav.FIRMWARE_VERSION_TYPE_DEV
    return mav.MAVLink_autopilot_version_message(caps, sw, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
                                                 0x5A5C_E000_0000_0000 | gcs.config.sysid)


def home(gcs):
    c = gcs.config
    return mav.MAVLink_home_position_message(int(round(c.lat0_deg * 1e7)), int(round(c.lon0_deg * 1e7)),
                                             int(round(c.home_alt_m * 1000)), 0.0, 0.0, 0.0,
                                             [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)


def sys_status(gcs, snap):
    """SYS_STATUS; in sensors mode the sensor units' health bits are the INS's
    (:mod:`autopilot.sensor_health`) and mag, baro and airspeed are present too."""
    present = SENSORS if snap.sensors_health < 0 else SENSORS | ALL_BITS
    healthy = present | mav.MAV_SYS_STATUS_GEOFENCE   # no fence: never breached
    if snap.sensors_health >= 0:
        healthy &= ~ALL_BITS | snap.sensors_health
    if gcs.failsafe:
        healthy &= ~(mav.MAV_SYS_STATUS_SENSOR_GPS | mav.MAV_SYS_STATUS_AHRS
                     | mav.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL)
    errors = sum(ln.stats["rx_errors"] for ln in gcs.links)
    return mav.MAVLink_sys_status_message(present, present, healthy, 0, 65535, -1, -1, 0,
                                          min(errors, 65535), min(snap.hil_rejected, 65535), 0, 0, 0)


def gps_raw_int(snap, ground_speed: float, course_deg: float):
    """GPS_RAW_INT of the position the autopilot flies on (state mode: the HIL_STATE's; sensors
    mode: the INS's, at the last fix): a 3D fix once there is a position (lat/lon not both 0),
    else NO_FIX. The receiver's quality is not on our wire, so satellites_visible is 255 and
    eph / epv UINT16_MAX, MAVLink's "unknown" (common.xml GPS_RAW_INT)."""
    s = snap.state
    fix = mav.GPS_FIX_TYPE_NO_FIX if s.lat_deg == 0 and s.lon_deg == 0 else mav.GPS_FIX_TYPE_3D_FIX
    vel = min(int(round(ground_speed * 100)), 65534)
    cog = int(round(course_deg * 100)) % 36000
    alt_mm = round_wire(s.alt_m * 1000.0, -I32, I32)
    return mav.MAVLink_gps_raw_int_message(max(snap.time_usec, 0), fix, *lat_lon_e7(s), alt_mm, 65535, 65535, vel, cog,
                                           255)


def lat_lon_e7(s) -> tuple[int, int]:
    """Latitude, longitude [deg] → MAVLink's [degE7], rounded and clamped as the HIL codec does
    (:func:`sitl.link.hil.round_wire`): a HIL_STATE's position comes back to the integer it was."""
    return round_wire(s.lat_deg * 1e7, -I32, I32), round_wire(s.lon_deg * 1e7, -I32, I32)


def velocity_cm_s(s) -> tuple[int, int, int]:
    """Velocity north-east-down [m/s] → MAVLink's int16 [cm/s], as the HIL codec rounds it."""
    return tuple(round_wire(v * 100.0, -I16, I16) for v in (s.v_n_m_s, s.v_e_m_s, s.v_d_m_s))


def servo_pwm(snap) -> list[int]:
    """SERVO_OUTPUT_RAW's 16 PWM values [µs] of the snapshot's controls: 1500 + 500 c on the
    bipolar channels, 1000 + 1000 c on the throttle's, 0 on unmapped ones."""
    pwm = [0] * 16
    controls = snap.controls
    for k, ch in enumerate(snap.channels):
        c = controls[ch]
        if math.isfinite(c):
            pwm[ch] = int(round(1000 + 1000 * c)) if k == 3 else int(round(1500 + 500 * c))
    return pwm


def telemetry(gcs, msgid: int, snap) -> list:
    """The message(s) of stream ``msgid`` for this snapshot."""
    if msgid == mav.MAVLINK_MSG_ID_SYS_STATUS:
        return [sys_status(gcs, snap)]
    if msgid == mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
        landed = mav.MAV_LANDED_STATE_IN_AIR if gcs.flying else mav.MAV_LANDED_STATE_UNDEFINED
        return [mav.MAVLink_extended_sys_state_message(mav.MAV_VTOL_STATE_FW, landed)]
    if msgid == mav.MAVLINK_MSG_ID_MISSION_CURRENT:
        return [mission_current(gcs)]
    if msgid == mav.MAVLINK_MSG_ID_HOME_POSITION:
        return [home(gcs)]
    if msgid == mav.MAVLINK_MSG_ID_FLIGHT_INFORMATION:
        # sim time since boot; the UTC arming / take-off times are unknown (0): the vehicle
        # has no wall clock of its own and is airborne from its first state
        return [mav.MAVLink_flight_information_message(max(snap.time_usec, 0) // 1000 & 0xFFFFFFFF, 0, 0, 0)]
    s, out = snap.state, snap.out
    t_ms = max(snap.time_usec, 0) // 1000 & 0xFFFFFFFF
    h = out[sig.H_EST]
    v_n, v_e, v_d = s.v_n_m_s, s.v_e_m_s, s.v_d_m_s
    airspeed = math.sqrt(v_n * v_n + v_e * v_e + v_d * v_d)
    climb = airspeed * math.sin(out[sig.MU_EST])
    hdg_deg = (s.yaw_rad * DEG_PER_RAD) % 360.0
    rates = (s.rollspeed_rad_s, s.pitchspeed_rad_s, s.yawspeed_rad_s)
    if msgid == mav.MAVLINK_MSG_ID_ATTITUDE:
        return [mav.MAVLink_attitude_message(t_ms, s.roll_rad, s.pitch_rad, s.yaw_rad, *rates)]
    if msgid == mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
        return [mav.MAVLink_attitude_quaternion_message(t_ms, *quaternion(s.roll_rad, s.pitch_rad, s.yaw_rad),
                                                        *rates)]
    if msgid == mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
        alt_mm = clamp_i32(h * 1000.0)
        rel_mm = clamp_i32((h - gcs.config.home_alt_m) * 1000.0)
        return [mav.MAVLink_global_position_int_message(t_ms, *lat_lon_e7(s), alt_mm, rel_mm, *velocity_cm_s(s),
                                                        int(round(hdg_deg * 100)) % 36000)]
    if msgid == mav.MAVLINK_MSG_ID_GPS_RAW_INT:
        return [gps_raw_int(snap, math.hypot(v_n, v_e), hdg_deg)]
    if msgid == mav.MAVLINK_MSG_ID_VFR_HUD:
        throttle = snap.controls[snap.channels[3]]
        return [mav.MAVLink_vfr_hud_message(airspeed, math.hypot(v_n, v_e), int(round(hdg_deg)) % 360,
                                            int(round(min(max(throttle, 0.0), 1.0) * 100)), h, climb)]
    if msgid == mav.MAVLINK_MSG_ID_ALTITUDE:
        rel = h - gcs.config.home_alt_m
        return [mav.MAVLink_altitude_message(snap.time_usec, h, h, rel, rel, math.nan, math.nan)]
    if msgid == mav.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT:
        return [mav.MAVLink_nav_controller_output_message(0.0, out[sig.THETA_R] * DEG_PER_RAD, int(round(hdg_deg)),
                                                          int(round(hdg_deg)), 0, out[sig.H_D] - h, 0.0, 0.0)]
    if msgid == mav.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW:
        return [mav.MAVLink_servo_output_raw_message(snap.time_usec & 0xFFFFFFFF, 0, *servo_pwm(snap))]
    if msgid == mav.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT:
        values = {name: out[i] for name, i in _NV_INDEX.items()}
        values["H_CMD"] = snap.h_cmd_m
        if snap.eso_err is not None:
            values["EMU_ERR"], values["EQ_ERR"] = snap.eso_err
        return [mav.MAVLink_named_value_float_message(t_ms, n.encode(), values[n])
                for n in NAMED_VALUES if n in values]
    if msgid == mav.MAVLINK_MSG_ID_DEBUG_FLOAT_ARRAY:
        data = [0.0] * 58
        data[:sig.N_OUT] = out
        data[sig.N_OUT] = snap.h_cmd_m
        if snap.eso_err is not None:
            data[sig.N_OUT + 1], data[sig.N_OUT + 2] = snap.eso_err
        return [mav.MAVLink_debug_float_array_message(snap.time_usec, b"CTRL", 1, data)]
    return []


def quaternion(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """Hamilton quaternion (w, x, y, z) of ZYX Euler angles [rad]."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)
