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

This module is the contract's one import for the cores; the code is split by concern:

    contract     messages, ids, flags, channel map, the decoded vectors' layouts, Drop kinds
    units        SI ↔ wire (rounding, clamping, float32): the one conversion both sides use
    framing      MAVLink 2 framing constants and the X.25 CRC
    codec        the compiled encoders (frames byte-identical to pymavlink's)
    signed_flag  the signed flag's CRC patch (signing is the link's, not the codec's)
    validate     what a receiver accepts beyond a well-formed frame
    receive      the compiled receive path and :func:`decode`

Geodesy (where the track is on the Earth) is the plant's: :mod:`sitl.geodesy`.
"""

from __future__ import annotations

from sitl.link.codec import (
    AC_CRC,
    AC_ID,
    AC_LEN,
    ACTUATOR_OUTPUT_STATUS,
    AO_ACTIVE,
    AO_ID,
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
    HIL_STATE_PACK,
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
    MessageLayout,
    controls_frame_into,
    encode_actuator_output_status,
    encode_hil_actuator_controls,
    encode_hil_gps,
    encode_hil_sensor,
    encode_hil_state,
    encode_timesync,
    frame,
    gps_frame_into,
    layout_of,
    sensor_frame_into,
    state_frame_into,
)
from sitl.link.contract import (
    ACTUATORS_CODE,
    AUTOPILOT_COMPID,
    AUTOPILOT_SYSID,
    C_BAD_CRC,
    C_BAD_LENGTH,
    C_NOT_FINITE,
    C_NOT_MAVLINK2,
    C_OUT_OF_RANGE,
    C_SIGNED,
    C_STALE_TIME,
    C_TOO_SHORT,
    C_UNKNOWN_MSG,
    C_WRONG_SOURCE,
    CM_ELEVATOR,
    CM_ELEVATOR_LIM,
    CM_RUDDER,
    CM_RUDDER_LIM,
    CM_TAILERON,
    CM_TAILERON_LIM,
    CM_THROTTLE,
    DROP_OF_CODE,
    FLAG_LOCKSTEP,
    G0_M_S2,
    GPS_ALT_M,
    GPS_EPH_M,
    GPS_EPV_M,
    GPS_FIX,
    GPS_FIX_3D,
    GPS_FIX_MAX,
    GPS_LAT_DEG,
    GPS_LON_DEG,
    GPS_SATS,
    GPS_VD,
    GPS_VE,
    GPS_VN,
    HEARTBEAT_CODE,
    HS_ALT,
    HS_FLOATS,
    HS_INTS,
    HS_LAT,
    HS_LON,
    HS_PITCH,
    HS_PITCHSPEED,
    HS_ROLL,
    HS_ROLLSPEED,
    HS_TIME_USEC,
    HS_VX,
    HS_VY,
    HS_VZ,
    HS_XACC,
    HS_YACC,
    HS_YAW,
    HS_YAWSPEED,
    HS_ZACC,
    IMU_ALT_M,
    IMU_AX,
    IMU_AY,
    IMU_AZ,
    IMU_FIELDS,
    IMU_GX,
    IMU_GY,
    IMU_GZ,
    IMU_MX,
    IMU_MY,
    IMU_MZ,
    IMU_P_ABS_PA,
    IMU_P_DIFF_PA,
    IMU_TEMP_DEGC,
    M_FX,
    M_FZ,
    M_H,
    M_PITCH,
    M_Q,
    M_VD,
    M_VE,
    M_VN,
    MODE_ARMED_HIL,
    MSG_ACTUATOR_OUTPUT_STATUS,
    MSG_HEARTBEAT,
    MSG_HIL_ACTUATOR_CONTROLS,
    MSG_HIL_GPS,
    MSG_HIL_SENSOR,
    MSG_HIL_STATE,
    MSG_TIMESYNC,
    N_GPS,
    N_HS,
    N_IMU,
    N_MEAS,
    OK,
    SIM_COMPID,
    SIM_SYSID,
    TIMESYNC_CODE,
    UPDATED_ACCEL,
    UPDATED_ALL,
    UPDATED_BARO,
    UPDATED_DIFF_PRESSURE,
    UPDATED_GYRO,
    UPDATED_MAG,
    UPDATED_RESET,
    ChannelMap,
    Drop,
    Protocol,
    SensorUpdated,
)
from sitl.link.framing import FRAME_MAX, IFLAG_SIGNED, x25_crc
from sitl.link.receive import (
    Frame,
    decode,
    decode_controls,
    decode_hil_gps,
    decode_hil_sensor,
    decode_sensor_frame,
    decode_state,
    parse_frame,
    unpack_controls,
    unpack_gps,
    unpack_sensor,
    unpack_state,
)
from sitl.link.signed_flag import (
    SIGNED_FLAG_CRC_DELTA,
    with_signed_flag,
    without_signature,
)
from sitl.link.units import (
    I16,
    I32,
    MG_PER_M_S2,
    U16,
    U32,
    actuators_to_controls,
    controls_to_actuators,
    f32,
    gps_to_wire,
    round_wire,
    state_fields,
    state_measurement,
    wire_to_measurement,
)
from sitl.link.validate import (
    ACC_MAX_M_S2,
    ACC_MAX_MG,
    ALT_MAX_M,
    ALT_MAX_MM,
    ANGLE_MAX_RAD,
    CONTROL_MAX,
    LAT_MAX_DEGE7,
    LON_MAX_DEGE7,
    MAG_MAX_GAUSS,
    PRESSURE_MAX_PA,
    RATE_MAX_RAD_S,
    SPEED_MAX_CM_S,
    SPEED_MAX_M_S,
    TEMP_MAX_DEGC,
    TEMP_MIN_DEGC,
    check_controls,
    check_gps,
    check_sensor,
    check_state,
    controls_code,
    gps_code,
    sensor_code,
    state_code,
)

__all__ = [
    "ACTUATOR_OUTPUT_STATUS", "AO_ACTIVE", "AO_ID", "encode_actuator_output_status", "ACTUATORS_CODE",
    "MSG_ACTUATOR_OUTPUT_STATUS", "FRAME_MAX", "IFLAG_SIGNED", "x25_crc",
    "AUTOPILOT_COMPID", "AUTOPILOT_SYSID", "C_BAD_CRC", "C_BAD_LENGTH", "C_NOT_FINITE",
    "C_NOT_MAVLINK2", "C_OUT_OF_RANGE", "C_SIGNED", "C_STALE_TIME", "C_TOO_SHORT", "C_UNKNOWN_MSG", "C_WRONG_SOURCE",
    "CM_ELEVATOR", "CM_ELEVATOR_LIM", "CM_RUDDER", "CM_RUDDER_LIM", "CM_TAILERON", "CM_TAILERON_LIM", "CM_THROTTLE",
    "DROP_OF_CODE", "FLAG_LOCKSTEP", "G0_M_S2", "GPS_ALT_M", "GPS_EPH_M", "GPS_EPV_M", "GPS_FIX", "GPS_FIX_3D",
    "GPS_FIX_MAX", "GPS_LAT_DEG", "GPS_LON_DEG", "GPS_SATS", "GPS_VD", "GPS_VE", "GPS_VN", "HEARTBEAT_CODE", "HS_ALT",
    "HS_FLOATS", "HS_INTS", "HS_LAT", "HS_LON", "HS_PITCH", "HS_PITCHSPEED", "HS_ROLL", "HS_ROLLSPEED",
    "HS_TIME_USEC", "HS_VX", "HS_VY", "HS_VZ", "HS_XACC", "HS_YACC", "HS_YAW", "HS_YAWSPEED", "HS_ZACC", "IMU_ALT_M",
    "IMU_AX", "IMU_AY", "IMU_AZ", "IMU_FIELDS", "IMU_GX", "IMU_GY", "IMU_GZ", "IMU_MX", "IMU_MY", "IMU_MZ",
    "IMU_P_ABS_PA", "IMU_P_DIFF_PA", "IMU_TEMP_DEGC", "M_FX", "M_FZ", "M_H", "M_PITCH", "M_Q", "M_VD", "M_VE", "M_VN",
    "MODE_ARMED_HIL", "MSG_HEARTBEAT", "MSG_HIL_ACTUATOR_CONTROLS", "MSG_HIL_GPS", "MSG_HIL_SENSOR", "MSG_HIL_STATE",
    "MSG_TIMESYNC", "N_GPS", "N_HS", "N_IMU", "N_MEAS", "OK", "SIM_COMPID", "SIM_SYSID", "TIMESYNC_CODE",
    "UPDATED_ACCEL", "UPDATED_ALL", "UPDATED_BARO", "UPDATED_DIFF_PRESSURE", "UPDATED_GYRO", "UPDATED_MAG",
    "UPDATED_RESET", "ChannelMap", "Drop", "Protocol", "SensorUpdated", "I16", "I32", "MG_PER_M_S2", "U16", "U32",
    "actuators_to_controls", "controls_to_actuators", "f32", "gps_to_wire", "round_wire", "state_fields",
    "state_measurement", "wire_to_measurement", "AC_CRC", "AC_ID", "AC_LEN", "GP_CRC", "GP_ID", "GP_LEN", "HB_CRC",
    "HB_ID", "HB_LEN", "HEARTBEAT", "HIL_ACTUATOR_CONTROLS", "HIL_GPS", "HIL_SENSOR", "HIL_STATE", "HIL_STATE_PACK",
    "SE_CRC", "SE_ID", "SE_LEN", "ST_CRC", "ST_ID", "ST_LEN", "TIMESYNC", "TS_CRC", "TS_ID", "TS_LEN",
    "controls_frame_into", "encode_hil_actuator_controls", "encode_hil_gps", "encode_hil_sensor", "encode_hil_state",
    "encode_timesync", "frame", "gps_frame_into", "layout_of", "MessageLayout", "sensor_frame_into",
    "state_frame_into", "SIGNED_FLAG_CRC_DELTA", "with_signed_flag", "without_signature", "ACC_MAX_M_S2",
    "ACC_MAX_MG", "ALT_MAX_M", "ALT_MAX_MM", "ANGLE_MAX_RAD", "CONTROL_MAX", "LAT_MAX_DEGE7", "LON_MAX_DEGE7",
    "MAG_MAX_GAUSS", "PRESSURE_MAX_PA", "RATE_MAX_RAD_S", "SPEED_MAX_CM_S", "SPEED_MAX_M_S", "TEMP_MAX_DEGC",
    "TEMP_MIN_DEGC", "check_controls", "check_gps", "check_sensor", "check_state", "controls_code", "gps_code",
    "sensor_code", "state_code", "decode", "decode_controls", "decode_hil_gps", "decode_hil_sensor",
    "decode_sensor_frame", "decode_state", "Frame", "parse_frame", "unpack_controls", "unpack_gps", "unpack_sensor",
    "unpack_state"
]
