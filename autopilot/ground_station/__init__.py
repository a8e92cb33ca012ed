"""The ground-station link (sans-IO): monitor, tune and command the autopilot over MAVLink 2.

:class:`GroundStation` speaks to QGroundControl, MAVProxy and MAVSDK as a PX4 or ArduPilot
vehicle would, over any number of links (one UDP socket per client, opened by the shell).
It never touches a socket or a clock, in the style of aioquic:

    gcs.receive_datagram(link, data, addr, now, snap)   # bytes from a client
    gcs.handle_timer(now, snap)                          # at gcs.get_timer()
    gcs.datagrams_to_send(limit) -> [(link, bytes, addr)]  # what the shell sends, ≤ limit at a time
    gcs.has_output() -> bool                             # more waits to be sent
    gcs.next_event() -> ParamsChanged | AltitudeTarget | StoreParams | LoadParams | None

``now`` is wall time [s] (heartbeats, stream rates, link timeouts); ``snap`` is the
:class:`autopilot.core.Snapshot` of the autopilot between two control steps
(``core.snapshot(now)``: sim time, the last HIL_STATE, the controller outputs and controls,
the stale-stream failsafe). Telemetry is stamped with sim time (``time_boot_ms``).
Events are requests for the autopilot core, which the shell applies between control steps,
never inside one: a flight is deterministic given the (logged) times at which they applied.

Outgoing messages are queued and framed (packed, signed) only when the shell takes them
with :meth:`GroundStation.datagrams_to_send`, and a PARAM_REQUEST_LIST is a cursor that
yields one PARAM_VALUE at a time, so the shell can spread the work over event-loop turns
and serve its HIL link in between (PX4 also streams the list rather than bursting it).

Wire contract (sysid/compid of the autopilot, default 1/1 = MAV_COMP_ID_AUTOPILOT1):

* HEARTBEAT 1 Hz: MAV_TYPE_FIXED_WING, MAV_AUTOPILOT_GENERIC, base_mode CUSTOM_MODE_ENABLED |
  HIL_ENABLED | GUIDED_ENABLED (| SAFETY_ARMED while the controller flies, | AUTO_ENABLED
  while a mission flies), custom_mode bits 0-15 = :class:`autopilot.controller.ControllerKind`
  (0 ESO backstepping, 1 ACFB, 2 PID) and, once the controller flies, PX4's main / sub mode in
  bits 16-31 (:mod:`.modes`: POSCTL the scenario's schedule, AUTO.LOITER "Hold" a ground-station
  target, AUTO.MISSION the mission), system_status STANDBY / ACTIVE / CRITICAL (failsafe).
* Streams (default rate [Hz], per link, MAV_CMD_SET_MESSAGE_INTERVAL / REQUEST_MESSAGE):
  SYS_STATUS 1, EXTENDED_SYS_STATE 1, MISSION_CURRENT 1, HOME_POSITION 0.2, ATTITUDE 10,
  GLOBAL_POSITION_INT 5, GPS_RAW_INT 1, ALTITUDE 1, VFR_HUD 4, NAV_CONTROLLER_OUTPUT 4,
  SERVO_OUTPUT_RAW 4, NAMED_VALUE_FLOAT 2 (the whole set below each time), and on request only:
  ATTITUDE_QUATERNION, DEBUG_FLOAT_ARRAY, FLIGHT_INFORMATION (sim time, UTC times 0).
  GPS_RAW_INT: the position flown on, a 3D fix once there is one, satellites 255 and eph/epv
  UINT16_MAX (unknown: the receiver's quality is not on our wire).
  Sources: altitude and climb rate are the estimator's ĥ and V sin μ̂; attitude, rates,
  position and velocity the HIL_STATE received; airspeed |v| of HIL_STATE (no wind); home is
  the start point at 0 m AMSL, so relative altitude = altitude.
  NAV_CONTROLLER_OUTPUT: nav_pitch = θ_r [deg], alt_error = h_d − ĥ [m] (reference-filter
  altitude minus estimate). SERVO_OUTPUT_RAW: the HIL_ACTUATOR_CONTROLS just sent, as PWM
  1500 + 500 c (bipolar channels) and 1000 + 1000 c (throttle); unmapped channels 0.
* Controller internals (NAMED_VALUE_FLOAT, time_boot_ms = sim time; ESO law only for the
  last two): H_CMD altitude command [m], H_D / HD_DOT reference-filter output [m, m/s],
  Z_H / Z_MU / Z_TH / Z_Q tracking errors h − h_d [m], μ − x_μr [rad], θ − x_θr [rad],
  q − x_qr [rad/s], XMU_R / XTH_R / XQ_R differentiator (FTCD) outputs [rad/s, rad/s,
  rad/s²], DMU_HAT / DQ_HAT ESO disturbance estimates [rad/s, rad/s²], DELTA1 elevator
  [rad], EMU_ERR / EQ_ERR ESO observation errors μ − μ̂ [rad], q − q̂ [rad/s].
  DEBUG_FLOAT_ARRAY name "CTRL", array_id 1: data[0:21] = the output row in
  :data:`autopilot.signals.NAMES` order, data[21] = H_CMD, data[22:24] = EMU_ERR, EQ_ERR.
* Parameters: the rows of ``ControllerParams.parameter_table()`` in index order, all
  MAV_PARAM_TYPE_REAL32. PARAM_SET is bounds-checked; rejected values echo the old value and
  a STATUSTEXT says why (WARNING and milder texts are rate-limited: TEXT_BURST, then
  TEXT_RATE_HZ); accepted ones are echoed on every link and apply from the next
  control step. A value equal to the current one in float32 changes nothing (a client that
  writes back what it read does not perturb the flight). CTRL_KIND cannot change in flight.
  MAV_CMD_PREFLIGHT_STORAGE param1 = 1 writes the changed parameters (a StoreParams event),
  0 reads them back, 2 restores the defaults. MAVLink FTP is NAKed (MAVProxy falls back to
  the parameter protocol at once).
* Modes (MAV_CMD_DO_SET_MODE, param2/param3 = PX4 main/sub mode as MAVSDK sends them,
  :mod:`.modes`): Hold (4.3) holds ĥ and pauses a mission, Mission (4.4) starts or resumes it;
  param2 0/1/2 with sub mode 0 selects the controller kind (CTRL_KIND, not in flight).
* Commands: every COMMAND_LONG / COMMAND_INT is answered with COMMAND_ACK to its sender
  (UNSUPPORTED for unknown ones). Altitude targets: MAV_CMD_DO_CHANGE_ALTITUDE,
  MAV_CMD_DO_REPOSITION (altitude part; the straight track has no lateral guidance),
  SET_POSITION_TARGET_GLOBAL_INT (altitude), MISSION_ITEM(_INT) with current = 2 (guided)
  or 3 (change altitude, MAVProxy's ``changealt``). Targets outside [alt_min, alt_max] are
  refused. Each target is the input of the reference filter.
* Signing (``signing``: an :class:`sitl.signing.Signing`, from ``--signing-key-file`` or
  ``SAUCER_SITL_SIGNING_KEY``): every frame sent on every link is signed (link_id = link
  index) and only frames correctly signed with the key are accepted — no exception (ArduPilot
  lets unsigned RADIO_STATUS through for SiK radios; there are none on UDP links). A dropped
  frame (``unsigned``, ``bad_signature``, ``replayed``, ``stale``) is counted per link
  (``rejected_<kind>``), logged and announced by STATUSTEXT once per burst, and has no effect
  at all: no ACK (as ArduPilot), no liveness, no peer learnt. SETUP_SIGNING is ignored
  (with a STATUSTEXT). Without a key, signed frames are accepted unchecked, as pymavlink does.
* Sensor failures (sensors mode): MAV_CMD_INJECT_FAILURE is ACKed and forwarded to the
  simulator (:mod:`.failures`); SYS_STATUS carries the INS's sensor health, a STATUSTEXT each change.
* Mission: an altitude profile of NAV_WAYPOINT items flown in order (acceptance radius
  param2, default 2 m; hold param1 [s of sim time]) after MAV_CMD_MISSION_START; fence and
  rally lists are empty (uploads refused) so clients do not time out.
* Failsafe: reported (HEARTBEAT system_status CRITICAL, SYS_STATUS health, a STATUSTEXT) while
  the core's stale-stream failsafe is in force (``Snapshot.stale``: no new HIL_STATE for the
  core's ``stale_timeout_s``) or the controller output is not finite; "HIL link regained" after.
* Receive path (hostile input): a datagram is judged whole before parsing
  (:mod:`autopilot.gcs_filter`); a refused one is dropped unparsed and counted per kind
  (report ``dropped``, link ``drop:<kind>``, SYS_STATUS errors_comm), logged and told in a
  STATUSTEXT once per kind per DROP_LOG_S. Parsed messages are checked field by field:
  NaN/±inf or out-of-range values, ids, frames and intervals are refused with a reason
  (``param_rejected``, ``target_rejected``, ``command_refused``); frames for another
  system are ignored (``not_for_us``); PARAM_REQUEST_LIST is answered at most once per
  PARAM_LIST_MIN_S per link (``param_list_throttled``), so no request is a reply flood.

Layout: one module per service, dispatched from :data:`.link.HANDLERS` (message id → handler):
:mod:`.link` the :class:`GroundStation` shell (links, receive path, timers, framing, signing),
:mod:`.params` parameters and ``.parm`` files, :mod:`.commands` COMMAND_LONG/INT,
:mod:`.targets` altitude targets, :mod:`.modes` flight modes, :mod:`.missions` the mission protocol, :mod:`.streams`
telemetry streams and requested messages, :mod:`.statustext` STATUSTEXT chunks and rate
limit, :mod:`.ftp` the FTP NAK, :mod:`.events` the core's requests and :class:`GcsConfig`,
:mod:`.wire` MAVLink field helpers.
"""

from pymavlink.dialects.v20 import common as mav

from autopilot.core import Snapshot
from autopilot.ground_station.events import (
    ALT_MAX_M,
    ALT_MIN_M,
    AltitudeTarget,
    GcsConfig,
    LoadParams,
    ParamsChanged,
    StoreParams,
)
from autopilot.ground_station.failures import InjectFailure
from autopilot.ground_station.ftp import FTP_ERR_FAIL, FTP_ERR_FILE_NOT_FOUND, FTP_ERR_UNKNOWN_COMMAND, FTP_NAK
from autopilot.ground_station.link import DROP_LOG_S, HANDLERS, HEARTBEAT_S, GroundStation
from autopilot.ground_station.missions import (
                                               MISSION_STATE_ACTIVE,
                                               MISSION_STATE_COMPLETE,
                                               MISSION_STATE_NO_MISSION,
                                               MISSION_STATE_NOT_STARTED,
)
from autopilot.ground_station.params import PARAM_LIST_MIN_S, apply_param_file, format_param_file, parse_param_file
from autopilot.ground_station.statustext import TEXT_BURST, TEXT_RATE_HZ
from autopilot.ground_station.streams import NAMED_VALUES, STREAM_DEFAULT_HZ
from autopilot.ground_station.wire import REAL32, f32

#: The vehicle as the ground station sees it: the core's read-only snapshot.
VehicleSnapshot = Snapshot

__all__ = ["GroundStation", "GcsConfig", "ALT_MIN_M", "ALT_MAX_M", "VehicleSnapshot", "ParamsChanged",
           "AltitudeTarget", "StoreParams", "InjectFailure",
           "LoadParams", "format_param_file", "parse_param_file", "apply_param_file", "STREAM_DEFAULT_HZ",
           "HANDLERS", "mav", "NAMED_VALUES", "REAL32", "f32", "DROP_LOG_S", "HEARTBEAT_S", "PARAM_LIST_MIN_S",
           "TEXT_BURST", "TEXT_RATE_HZ", "FTP_NAK", "FTP_ERR_FAIL", "FTP_ERR_UNKNOWN_COMMAND",
           "FTP_ERR_FILE_NOT_FOUND", "MISSION_STATE_NO_MISSION", "MISSION_STATE_NOT_STARTED",
           "MISSION_STATE_ACTIVE", "MISSION_STATE_COMPLETE"]
