"""The HIL wire contract's vocabulary: messages, ids, flags, the channel map, the layouts of
the decoded vectors (HIL_STATE fields, HIL_SENSOR, HIL_GPS, the estimator's measurement) and
the receive path's refusal kinds. Units and the whole contract: :mod:`sitl.link.hil`.

Every layout here is named once and imported by whoever indexes it (the codec, the
simulator, the autopilot's core, INS and ground-station streams, the in-process loop).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from sitl.aircraft import ELEVATOR_LIMIT_RAD, RUDDER_LIMIT_RAD, TAILERON_LIMIT_RAD
from sitl.parameters import ParamBlock, param

MSG_HIL_STATE = mavlink2.MAVLink_hil_state_message
MSG_HIL_ACTUATOR_CONTROLS = mavlink2.MAVLink_hil_actuator_controls_message
MSG_HEARTBEAT = mavlink2.MAVLink_heartbeat_message
MSG_TIMESYNC = mavlink2.MAVLink_timesync_message
MSG_HIL_SENSOR = mavlink2.MAVLink_hil_sensor_message
MSG_HIL_GPS = mavlink2.MAVLink_hil_gps_message
MSG_ACTUATOR_OUTPUT_STATUS = mavlink2.MAVLink_actuator_output_status_message

MODE_ARMED_HIL = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED | mavlink2.MAV_MODE_FLAG_HIL_ENABLED
FLAG_LOCKSTEP = mavlink2.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP

G0_M_S2 = 9.80665          # MAVLink's 1 g for mG fields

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



#: HIL_STATE (#90) fields, in declaration order = wire order (the 16 values of
#: :func:`sitl.link.units.state_fields`, of :func:`sitl.link.receive.decode_state` and of
#: :attr:`autopilot.core.Snapshot.state`): time_usec [µs], roll, pitch, yaw [rad], roll,
#: pitch, yaw rates [rad/s], lat, lon [degE7], alt [mm], vx, vy, vz [cm/s NED], x/y/zacc [mG].
(HS_TIME_USEC, HS_ROLL, HS_PITCH, HS_YAW, HS_ROLLSPEED, HS_PITCHSPEED, HS_YAWSPEED, HS_LAT, HS_LON, HS_ALT,
 HS_VX, HS_VY, HS_VZ, HS_XACC, HS_YACC, HS_ZACC) = range(16)
N_HS = 16
#: The float fields (float32 on the wire) and the integer ones, as slices of the 16.
HS_FLOATS, HS_INTS = slice(HS_ROLL, HS_YAWSPEED + 1), slice(HS_LAT, N_HS)

#: The autopilot estimator's measurement vector (:func:`sitl.link.units.wire_to_measurement`,
#: :func:`autopilot.ins.measurement`), SI: altitude [m], velocity NED [m/s], pitch [rad],
#: pitch rate [rad/s], body specific force x, z [m/s²].
M_H, M_VN, M_VE, M_VD, M_PITCH, M_Q, M_FX, M_FZ = range(8)
N_MEAS = 8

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


# Integer codes of the compiled receive path: 0 accepted, HEARTBEAT (ignored uncounted), or
# the 1-based index of a Drop kind in DROP_OF_CODE.
OK = 0
HEARTBEAT_CODE = -1
#: A TIMESYNC (#111) from the expected peer: fields[0] = tc1, fields[1] = ts1 [ns].
TIMESYNC_CODE = -2
#: An ACTUATOR_OUTPUT_STATUS (#375) from the expected peer: fields[0:4] = the effectors the
#: plant holds (:func:`sitl.link.codec.encode_actuator_output_status`), fields[4] = time_usec.
ACTUATORS_CODE = -3
(C_TOO_SHORT, C_NOT_MAVLINK2, C_BAD_LENGTH, C_BAD_CRC, C_SIGNED, C_UNKNOWN_MSG, C_WRONG_SOURCE,
 C_NOT_FINITE, C_OUT_OF_RANGE, C_STALE_TIME) = range(1, 11)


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

