"""The ground-station link (sans-IO): monitor, tune and command the autopilot over MAVLink 2.

:class:`GroundStation` speaks to QGroundControl, MAVProxy and MAVSDK as a PX4 or ArduPilot
vehicle would, over any number of links (one UDP socket per client, opened by the shell).
It never touches a socket or a clock, in the style of aioquic:

    gcs.receive_datagram(link, data, addr, now, snap)   # bytes from a client
    gcs.handle_timer(now, snap)                          # at gcs.get_timer()
    gcs.datagrams_to_send(limit) -> [(link, bytes, addr)]  # what the shell sends, ≤ limit at a time
    gcs.has_output() -> bool                             # more waits to be sent
    gcs.next_event() -> ParamsChanged | AltitudeTarget | StoreParams | LoadParams | None

``now`` is wall time [s] (heartbeats, stream rates, link and HIL timeouts); ``snap`` is a
:class:`VehicleSnapshot` of the autopilot between two control steps (sim time, the last
HIL_STATE, the controller outputs). Telemetry is stamped with sim time (``time_boot_ms``).
Events are requests for the autopilot core, which the shell applies between control steps,
never inside one: a flight is deterministic given the (logged) times at which they applied.

Outgoing messages are queued and framed (packed, signed) only when the shell takes them
with :meth:`GroundStation.datagrams_to_send`, and a PARAM_REQUEST_LIST is a cursor that
yields one PARAM_VALUE at a time, so the shell can spread the work over event-loop turns
and serve its HIL link in between (PX4 also streams the list rather than bursting it).

Wire contract (sysid/compid of the autopilot, default 1/1 = MAV_COMP_ID_AUTOPILOT1):

* HEARTBEAT 1 Hz: MAV_TYPE_FIXED_WING, MAV_AUTOPILOT_GENERIC, base_mode CUSTOM_MODE_ENABLED |
  HIL_ENABLED | GUIDED_ENABLED (| SAFETY_ARMED while the controller flies, | AUTO_ENABLED
  while a mission flies), custom_mode = :class:`autopilot.controller.ControllerKind`
  (0 ESO backstepping, 1 ACFB, 2 PID), system_status STANDBY / ACTIVE / CRITICAL (failsafe).
* Streams (default rate [Hz], per link, MAV_CMD_SET_MESSAGE_INTERVAL / REQUEST_MESSAGE):
  SYS_STATUS 1, EXTENDED_SYS_STATE 1, MISSION_CURRENT 1, HOME_POSITION 0.2, ATTITUDE 10,
  GLOBAL_POSITION_INT 5, VFR_HUD 4, NAV_CONTROLLER_OUTPUT 4, SERVO_OUTPUT_RAW 4,
  NAMED_VALUE_FLOAT 2 (the whole set below each time), and on request only:
  ATTITUDE_QUATERNION, ALTITUDE, DEBUG_FLOAT_ARRAY.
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
* Commands: every COMMAND_LONG / COMMAND_INT is answered with COMMAND_ACK to its sender
  (UNSUPPORTED for unknown ones). Altitude targets: MAV_CMD_DO_CHANGE_ALTITUDE,
  MAV_CMD_DO_REPOSITION (altitude part; the straight track has no lateral guidance),
  SET_POSITION_TARGET_GLOBAL_INT (altitude), MISSION_ITEM(_INT) with current = 2 (guided)
  or 3 (change altitude, MAVProxy's ``changealt``). Targets outside [alt_min, alt_max] are
  refused. Each target is the input of the reference filter.
* Signing (``signing``: an :class:`autopilot.signing.Signing`, from ``--signing-key-file`` or
  ``SAUCER_SITL_SIGNING_KEY``): every frame sent on every link is signed (link_id = link
  index) and only frames correctly signed with the key are accepted — no exception (ArduPilot
  lets unsigned RADIO_STATUS through for SiK radios; there are none on UDP links). A dropped
  frame (``unsigned``, ``bad_signature``, ``replayed``, ``stale``) is counted per link
  (``rejected_<kind>``), logged and announced by STATUSTEXT once per burst, and has no effect
  at all: no ACK (as ArduPilot), no liveness, no peer learnt. SETUP_SIGNING is ignored
  (with a STATUSTEXT). Without a key, signed frames are accepted unchecked, as pymavlink does.
* Mission: an altitude profile of NAV_WAYPOINT items flown in order (acceptance radius
  param2, default 2 m; hold param1 [s of sim time]) after MAV_CMD_MISSION_START; fence and
  rally lists are empty (uploads refused) so clients do not time out.
* Receive path (hostile input): a datagram is judged whole before parsing
  (:mod:`autopilot.gcs_filter`); a refused one is dropped unparsed and counted per kind
  (report ``dropped``, link ``drop:<kind>``, SYS_STATUS errors_comm), logged and told in a
  STATUSTEXT once per kind per DROP_LOG_S. Parsed messages are checked field by field:
  NaN/±inf or out-of-range values, ids, frames and intervals are refused with a reason
  (``param_rejected``, ``target_rejected``, ``command_refused``); frames for another
  system are ignored (``not_for_us``); PARAM_REQUEST_LIST is answered at most once per
  PARAM_LIST_MIN_S per link (``param_list_throttled``), so no request is a reply flood.
"""

from __future__ import annotations

import math
import struct
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import NamedTuple

from pymavlink.dialects.v20 import common as mav

from autopilot import eso, eso_backstepping
from autopilot import signals as sig
from autopilot.controller import ControllerKind, ControllerParams
from autopilot.core import command_at
from autopilot.gcs_filter import GcsDrop, classify
from autopilot.signing import Signing, Verdict
from sitl import hil
from sitl.parameters import ParameterError
from sitl.ratelimit import BurstLog

__all__ = ["GroundStation", "GcsConfig", "VehicleSnapshot", "snapshot_of", "ParamsChanged",
           "AltitudeTarget", "StoreParams", "LoadParams", "format_param_file", "parse_param_file",
           "apply_param_file", "STREAM_DEFAULT_HZ"]

REAL32 = mav.MAV_PARAM_TYPE_REAL32
DEG_PER_RAD = 180.0 / math.pi

# MISSION_STATE (not in pymavlink's common yet)
MISSION_STATE_NO_MISSION, MISSION_STATE_NOT_STARTED, MISSION_STATE_ACTIVE, MISSION_STATE_COMPLETE = 1, 2, 3, 5

# FTP opcodes (MAVLink FTP protocol)
FTP_NAK = 129
FTP_ERR_FAIL, FTP_ERR_UNKNOWN_COMMAND, FTP_ERR_FILE_NOT_FOUND = 1, 7, 10

#: Default stream rates [Hz] per link; 0 = only on request.
STREAM_DEFAULT_HZ: dict[int, float] = {
    mav.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    mav.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
    mav.MAVLINK_MSG_ID_HOME_POSITION: 0.2,
    mav.MAVLINK_MSG_ID_ATTITUDE: 10.0,
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
    mav.MAVLINK_MSG_ID_VFR_HUD: 4.0,
    mav.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT: 4.0,
    mav.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 4.0,
    mav.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT: 2.0,
    mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 0.0,
    mav.MAVLINK_MSG_ID_ALTITUDE: 0.0,
    mav.MAVLINK_MSG_ID_DEBUG_FLOAT_ARRAY: 0.0,
}
NEEDS_STATE = frozenset(STREAM_DEFAULT_HZ) - {mav.MAVLINK_MSG_ID_SYS_STATUS, mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
                                                 mav.MAVLINK_MSG_ID_MISSION_CURRENT, mav.MAVLINK_MSG_ID_HOME_POSITION}
MIN_INTERVAL_S = 0.005   # 200 Hz per stream at most
MAX_INTERVAL_US = 2**31 - 1   # longest interval accepted [µs] (MESSAGE_INTERVAL's int32)
DROP_LOG_S = 1.0         # a dropped-datagram kind is logged (and told) at most once per this [s wall]
TEXT_BURST, TEXT_RATE_HZ = 20, 2.0   # STATUSTEXT rate limit for WARNING and milder (see _text)
PARAM_LIST_MIN_S = 0.5   # PARAM_REQUEST_LIST answered at most once per this, per link [s wall]
HEARTBEAT_S = 1.0
NAMED_VALUES = ("H_CMD", "H_D", "HD_DOT", "Z_H", "Z_MU", "Z_TH", "Z_Q", "XMU_R", "XTH_R", "XQ_R",
                "DMU_HAT", "DQ_HAT", "DELTA1", "EMU_ERR", "EQ_ERR")
_NV_INDEX = {"H_D": sig.H_D, "HD_DOT": sig.H_D_DOT, "Z_H": sig.Z_H, "Z_MU": sig.Z_MU, "Z_TH": sig.Z_THETA,
             "Z_Q": sig.Z_Q, "XMU_R": sig.X_MU_R, "XTH_R": sig.X_THETA_R, "XQ_R": sig.X_Q_R,
             "DMU_HAT": sig.D_MU_HAT, "DQ_HAT": sig.D_Q_HAT, "DELTA1": sig.DELTA1}

SENSORS = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL | mav.MAV_SYS_STATUS_SENSOR_GPS
           | mav.MAV_SYS_STATUS_AHRS | mav.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
           | mav.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | mav.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
           | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mav.MAV_SYS_STATUS_PREARM_CHECK)
ESO_ERR_CONVERGED = (2e-3, 2e-2)   # |μ − μ̂| [rad], |q − q̂| [rad/s] for "ESO converged"
ESO_DWELL_US = 1_000_000           # ... held for this long in sim time


def f32(v: float) -> float:
    """``v`` rounded to float32 (what a REAL32 parameter carries)."""
    return struct.unpack("<f", struct.pack("<f", v))[0]


# ---------------------------------------------------------------------------- inputs / events

class VehicleSnapshot(NamedTuple):
    """The autopilot between two control steps (read-only; built by :func:`snapshot_of`)."""

    time_usec: int                 # sim time of the last control step [µs]; -1 before the first
    steps: int                     # control steps taken
    state: tuple | None            # last HIL_STATE fields (wire units, declaration order)
    out: tuple | None              # last controller output row (autopilot.signals order)
    servo_pwm: tuple               # 16 PWM values [µs] of the last controls (0: unmapped)
    throttle: float                # last throttle command 0..1
    h_cmd_m: float                 # altitude command in force (schedule or ground station) [m]
    eso_err: tuple | None          # (μ − μ̂ [rad], q − q̂ [rad/s]) of the ESO law, else None
    hil_silent_s: float            # wall time since the last HIL_STATE [s] (inf before)
    kind: int                      # ControllerKind flying
    hil_rejected: int              # HIL datagrams the core refused


def snapshot_of(core, state_frame: bytes | None, hil_silent_s: float) -> VehicleSnapshot:
    """Snapshot of an :class:`autopilot.core.AutopilotCore` and the last HIL_STATE frame it answered."""
    t_us = core.last_time_usec
    h_cmd = core.h_cmd_override if core.h_cmd_override is not None else \
        float(command_at(core.cmds, max(t_us, 0) * 1e-6, core.h0))
    rejected = sum(core.rejected.values())
    if not core.rows or state_frame is None:
        return VehicleSnapshot(-1, 0, None, None, (0,) * 16, 0.0, h_cmd, None, math.inf, core.kind, rejected)
    f = hil.decode(state_frame)
    state = f.fields if isinstance(f, hil.Frame) else None
    pwm = [0] * 16
    throttle = 0.0
    r = hil.decode(core.last_reply)
    if isinstance(r, hil.Frame):
        controls = r.fields[2:18]
        cmap = core.cmap
        for k in range(4):
            ch = int(cmap[k])
            c = controls[ch]
            if not math.isfinite(c):
                continue
            pwm[ch] = int(round(1000 + 1000 * c)) if k == 3 else int(round(1500 + 500 * c))
        throttle = float(controls[int(cmap[3])])
    err = None
    if core.kind == ControllerKind.ESO:
        s = core.s_ctrl
        err = (float(s[eso_backstepping.S_MU_PREV] - s[eso_backstepping.S_ESO_MU + eso.XHAT]),
               float(s[eso_backstepping.S_Q_PREV] - s[eso_backstepping.S_ESO_Q + eso.XHAT]))
    return VehicleSnapshot(t_us, len(core.rows), state, tuple(float(v) for v in core.rows[-1]), tuple(pwm),
                           throttle, h_cmd, err, hil_silent_s, core.kind, rejected)


@dataclass(frozen=True)
class ParamsChanged:
    """Apply ``params`` from the next control step (``name`` = ``value`` changed)."""

    params: ControllerParams
    name: str
    value: float


@dataclass(frozen=True)
class AltitudeTarget:
    """New altitude command [m AMSL] for the reference filter."""

    alt_m: float
    source: str


@dataclass(frozen=True)
class StoreParams:
    """Write ``text`` (see :func:`format_param_file`) to the parameter file."""

    text: str


@dataclass(frozen=True)
class LoadParams:
    """Read the parameter file and hand its text to :meth:`GroundStation.load_param_text`."""


@dataclass(frozen=True)
class GcsConfig:
    """Ground-station link configuration."""

    sysid: int = hil.AUTOPILOT_SYSID
    compid: int = hil.AUTOPILOT_COMPID
    alt_min_m: float = 0.0            # altitude targets accepted from ground stations [m AMSL]
    alt_max_m: float = 5000.0
    link_timeout_s: float = 5.0       # a client silent this long is considered gone [s wall]
    hil_timeout_s: float = 1.0        # no HIL_STATE this long while flying: failsafe [s wall]
    home_alt_m: float = 0.0           # home altitude AMSL (relative altitudes are above it)
    lat0_deg: float = 47.397742
    lon0_deg: float = 8.545594
    accept_radius_m: float = 2.0      # default mission acceptance radius
    storage: bool = False             # a parameter file is configured (PREFLIGHT_STORAGE)
    version: tuple[int, int, int] = (0, 1, 0)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.alt_min_m) and math.isfinite(self.alt_max_m) and self.alt_min_m < self.alt_max_m):
            raise ParameterError(f"ground-station altitude limits [{self.alt_min_m}, {self.alt_max_m}] are not a range")


# ---------------------------------------------------------------------------- parameter files

def format_param_file(params: ControllerParams, defaults: ControllerParams | None = None) -> str:
    """MAVProxy/ArduPilot ``.parm`` text (``NAME VALUE`` lines); only changed ones if ``defaults``."""
    base = {r[0]: r[1] for r in defaults.parameter_table()} if defaults is not None else {}
    lines = ["# saucer-sitl autopilot parameters (NAME VALUE; REAL32 on the wire)"]
    for name, value, *_ in params.parameter_table():
        if defaults is None or base.get(name) != value:
            lines.append(f"{name} {value!r}")
    return "\n".join(lines) + "\n"


def parse_param_file(text: str) -> list[tuple[str, float]]:
    """(name, value) pairs of a ``.parm`` file (``NAME VALUE`` or ``NAME,VALUE``) or a QGC
    ``.params`` file (``sysid compid NAME VALUE type``); raises ParameterError on a bad line."""
    out = []
    for no, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.replace(",", " ").split()
        if len(parts) == 5 and parts[0].isdigit():   # QGC: sysid compid name value type
            parts = parts[2:4]
        if len(parts) != 2:
            raise ParameterError(f"parameter file line {no}: expected NAME VALUE, got {raw!r}")
        try:
            out.append((parts[0], float(parts[1])))
        except ValueError:
            raise ParameterError(f"parameter file line {no}: {parts[1]!r} is not a number") from None
    return out


def apply_param_file(params: ControllerParams, text: str) -> ControllerParams:
    """``params`` with every parameter of the file set (bounds checked)."""
    for name, value in parse_param_file(text):
        params = params.with_parameter(name, value)
    return params


# ---------------------------------------------------------------------------- the link core

@dataclass
class _Item:
    seq: int
    frame: int
    command: int
    params: tuple        # param1..param4
    x: int
    y: int
    z: float
    alt_m: float         # absolute target altitude [m AMSL]


@dataclass
class _Link:
    name: str
    peer: tuple | None            # where to send; None until a client speaks (udpin)
    fixed: bool                   # peer given (udpout) rather than learnt
    mav: mav.MAVLink              # parser (never verifies: :class:`Signing` does)
    tx: mav.MAVLink               # encoder (the parser itself unless signing)
    interval_s: dict = field(default_factory=dict)
    due: dict = field(default_factory=dict)
    last_rx: float = -math.inf
    heard: bool = False
    upload: dict | None = None    # mission upload in progress
    last_list: float = -math.inf  # when the whole parameter list was last sent [s wall]
    list_next: int = -1           # next parameter index of a list being sent (-1: none)
    list_addr: tuple | None = None
    stats: Counter = field(default_factory=Counter)


class GroundStation:
    """MAVLink 2 ground-station endpoint of the autopilot (no I/O, no clock)."""

    def __init__(self, params: ControllerParams, config: GcsConfig | None = None,
                 defaults: ControllerParams | None = None, signing: Signing | None = None) -> None:
        self.config = config or GcsConfig()
        self.signing = signing
        self._sign_burst = BurstLog("autopilot: GCS signing", DROP_LOG_S, what="rejected message")
        self.params = params
        self.defaults = defaults if defaults is not None else params
        self._rows = params.parameter_table()
        self._index = {r[0]: i for i, r in enumerate(self._rows)}
        self.links: list[_Link] = []
        self._out: deque = deque()    # (link, message, destination), framed when taken
        self._list_turn = 0           # link whose parameter list goes next (round robin)
        self._events: deque = deque()
        self._next_hb = -math.inf
        self._statustext_id = 0
        self.flying = False
        self.failsafe = False
        self._eso_inside_since: int | None = None
        self._eso_announced = False
        self._last_snap: VehicleSnapshot | None = None
        self.mission: list[_Item] = []
        self.mission_seq = 0
        self.mission_active = False
        self._reach_since: int | None = None
        self.target_alt_m: float | None = None
        self._last_now: float | None = None
        self.stats: Counter = Counter()
        self.dropped: Counter = Counter()     # datagrams dropped unparsed, per GcsDrop kind (all links)
        self._burst = BurstLog("autopilot: GCS link", DROP_LOG_S)   # one line per kind per burst
        self._log: list[str] = []             # lines for the shell's log (pop_log)
        self._text_tokens = float(TEXT_BURST)  # STATUSTEXT budget (see _text)
        self._text_t: float | None = None
        self._text_suppressed = 0

    # -- links --------------------------------------------------------------------------
    def add_link(self, name: str, peer: tuple | None = None) -> int:
        """A new link (one socket); ``peer`` for udpout, None to learn it from the first datagram."""
        m = mav.MAVLink(None, srcSystem=self.config.sysid, srcComponent=self.config.compid)
        m.robust_parsing = True
        tx = m
        if self.signing is not None:
            tx = mav.MAVLink(None, srcSystem=self.config.sysid, srcComponent=self.config.compid)
            self.signing.setup_encoder(tx, len(self.links))
        link = _Link(name, peer, peer is not None, m, tx)
        for msgid, hz in STREAM_DEFAULT_HZ.items():
            link.interval_s[msgid] = 1.0 / hz if hz > 0 else 0.0
            link.due[msgid] = -math.inf
        self.links.append(link)
        return len(self.links) - 1

    # -- shell API ----------------------------------------------------------------------
    def receive_datagram(self, link_id: int, data: bytes, addr: tuple, now: float,
                         snap: VehicleSnapshot) -> GcsDrop | None:
        """Parse one datagram of ``link_id`` from ``addr``; never raises (errors are counted).

        Returns why it was dropped (:mod:`autopilot.gcs_filter`; SIGNING_REJECTED when every
        frame in it failed the signature check), or None."""
        link = self.links[link_id]
        self._observe(snap, now)
        drop, v1 = classify(data, (self.config.sysid, self.config.compid))
        if drop is not None:
            self._dropped(link, drop, now)
            return drop
        if v1:
            link.stats["rx_mavlink1"] += v1
        parser = link.mav
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:   # pymavlink raises on some garbage even when robust
            link.stats["rx_errors"] += 1
            msgs = []
        if parser.buf_len() > 0 or msgs == [] and data:
            # A UDP datagram carries whole frames: a partial one left over is garbage, and must
            # not swallow the start of the next datagram.
            if parser.buf_len() > 0:
                link.stats["rx_errors"] += 1
            parser.buf = bytearray()
            parser.buf_index = 0
            parser.expected_length = mav.HEADER_LEN_V1 + 2
            parser.have_prefix_error = False
        rejected = 0
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                link.stats["rx_errors"] += 1
                continue
            if self.signing is not None:
                verdict = self.signing.check(bytes(m.get_msgbuf()), now)
                if verdict is not Verdict.OK:
                    self._reject(link, m, verdict, addr, now)
                    rejected += 1
                    continue
            try:
                self._on_message(link_id, link, m, addr, now, snap)
            except Exception as exc:   # a malformed field must not kill the link
                link.stats["handler_errors"] += 1
                self.stats[f"handler_error:{type(exc).__name__}"] += 1
        if rejected and rejected == len(msgs):      # the shell logs it as a drop (tlog budget)
            return GcsDrop.SIGNING_REJECTED
        return None

    def _dropped(self, link: _Link, kind: GcsDrop, now: float) -> None:
        link.stats["rx_errors"] += 1            # SYS_STATUS errors_comm
        link.stats["drop:" + kind.value] += 1
        self.dropped[kind.value] += 1
        if (line := self._burst.note(kind.value, now)) is not None:
            self._log.append(line)
            self._text(mav.MAV_SEVERITY_WARNING, line.removeprefix("autopilot: "))

    def handle_timer(self, now: float, snap: VehicleSnapshot) -> None:
        """Heartbeats, streams, timeouts and mission progress due at ``now``."""
        self._observe(snap, now)
        for line in self._burst.flush(now):
            self._log.append(line)
            self._text(mav.MAV_SEVERITY_WARNING, line.removeprefix("autopilot: "))
        self._refill_texts()
        if self._text_suppressed and self._text_tokens >= 1.0:
            n, self._text_suppressed = self._text_suppressed, 0
            self._text(mav.MAV_SEVERITY_WARNING, f"{n} STATUSTEXT suppressed (flood)")
        self._log.extend(self._sign_burst.flush(now))
        if now >= self._next_hb:
            self._next_hb = now + HEARTBEAT_S if self._next_hb == -math.inf or now - self._next_hb > HEARTBEAT_S \
                else self._next_hb + HEARTBEAT_S
            self._broadcast(self._heartbeat())
        for i, link in enumerate(self.links):
            if not link.fixed and link.peer is not None and now - link.last_rx > self.config.link_timeout_s:
                self._text(mav.MAV_SEVERITY_WARNING, f"GCS link {link.name}: {link.peer[0]}:{link.peer[1]} lost")
                link.peer = None
                link.heard = False
            if link.peer is None:
                continue
            for msgid, iv in link.interval_s.items():
                if iv <= 0 or now < link.due[msgid]:
                    continue
                due = link.due[msgid] + iv
                link.due[msgid] = due if due > now else now + iv
                if snap.state is None and msgid in NEEDS_STATE:
                    continue
                for m in self._telemetry(msgid, snap):
                    self._send(i, m)

    def get_timer(self) -> float:
        """Wall time [s] at which :meth:`handle_timer` must run next."""
        t = self._next_hb
        for link in self.links:
            if link.peer is None:
                continue
            for msgid, iv in link.interval_s.items():
                if iv > 0 and link.due[msgid] < t:
                    t = link.due[msgid]
        if self.flying:
            t = min(t, (self._last_now or 0.0) + (0.02 if self.mission_active else 0.1))
        return t

    def datagrams_to_send(self, limit: int | None = None) -> list[tuple[int, bytes, tuple]]:
        """Up to ``limit`` (None: all) framed datagrams (link, bytes, destination), oldest first;
        the messages queued come before the parameter lists in progress."""
        out = []
        n = math.inf if limit is None else limit
        while len(out) < n:
            if self._out:
                link_id, msg, dest = self._out.popleft()
            elif (item := self._next_list_item()) is not None:
                link_id, msg, dest = item
            else:
                break
            buf = self._frame(link_id, msg)
            if buf is not None:
                out.append((link_id, buf, dest))
        return out

    def has_output(self) -> bool:
        """Datagrams wait for :meth:`datagrams_to_send`."""
        return bool(self._out) or any(ln.list_next >= 0 for ln in self.links)

    def next_event(self):
        return self._events.popleft() if self._events else None

    def pop_log(self) -> list[str]:
        """Log lines for the shell's stderr since the last call (dropped datagrams and rejected
        frames, once per burst per kind)."""
        out, self._log = self._log, []
        return out

    def notify(self, severity: int, text: str) -> None:
        """A STATUSTEXT from the shell (e.g. a parameter file could not be written)."""
        self._text(severity, text)

    def load_param_text(self, text: str) -> None:
        """Apply a parameter file read back (MAV_CMD_PREFLIGHT_STORAGE param1 = 0)."""
        try:
            pairs = parse_param_file(text)
        except ParameterError as exc:
            self._text(mav.MAV_SEVERITY_ERROR, f"param load: {exc}")
            return
        n = 0
        for name, value in pairs:
            if self._set_param(name, value, quiet=True):
                n += 1
        self._text(mav.MAV_SEVERITY_INFO, f"params loaded: {n} changed of {len(pairs)}")

    def report(self) -> dict:
        sg = self.signing
        signing = {"enabled": False} if sg is None else {
            "enabled": True, "key_fingerprint": sg.fingerprint, "streams": len(sg.streams),
            "rejected": {v.value: n for v in Verdict if v is not Verdict.OK
                         if (n := sum(ln.stats[f"rejected_{v.value}"] for ln in self.links))}}
        return {"links": [{"name": ln.name, "peer": f"{ln.peer[0]}:{ln.peer[1]}" if ln.peer else None,
                           **dict(ln.stats)} for ln in self.links],
                "signing": signing, **dict(self.stats), "dropped": dict(self.dropped)}

    # -- signing ------------------------------------------------------------------------
    def _reject(self, link: _Link, m, verdict: Verdict, addr, now: float) -> None:
        """Drop a frame that failed :meth:`Signing.check`: count it, log and announce once per burst.

        Nothing else happens: no reply (a rejected COMMAND_LONG gets no ACK, as in ArduPilot),
        no liveness, no peer learnt (an unsigned sender cannot redirect a udpin link)."""
        kind = verdict.value
        link.stats[f"rejected_{kind}"] += 1
        line = self._sign_burst.note(kind, now)
        if line is not None:
            host = f"{addr[0]}:{addr[1]}" if addr else "?"
            self._log.append(f"{line}; e.g. {m.get_type()} from {host} (sysid {m.get_srcSystem()}) "
                             f"on link {link.name}")
            self._text(mav.MAV_SEVERITY_WARNING, f"signing: rejected {kind} {m.get_type()} from {host}")

    # -- vehicle state → events -----------------------------------------------------------
    def _observe(self, snap: VehicleSnapshot, now: float) -> None:
        self._last_now = now
        self._last_snap = snap
        if snap.state is not None and not self.flying and not self.failsafe:
            self.flying = True
            self._text(mav.MAV_SEVERITY_INFO,
                       f"controller {ControllerKind(snap.kind).name} engaged at t={snap.time_usec * 1e-6:.3f} s")
        if self.flying and not self.failsafe and snap.hil_silent_s > self.config.hil_timeout_s:
            self.failsafe = True
            self._text(mav.MAV_SEVERITY_CRITICAL,
                       f"failsafe: no HIL_STATE for {snap.hil_silent_s:.1f} s (t={snap.time_usec * 1e-6:.3f} s)")
        elif self.failsafe and snap.hil_silent_s <= self.config.hil_timeout_s:
            self.failsafe = False
            self._text(mav.MAV_SEVERITY_NOTICE, "HIL link regained")
        if snap.out is not None and not all(math.isfinite(v) for v in snap.out):
            if not self.failsafe:
                self.failsafe = True
                self._text(mav.MAV_SEVERITY_CRITICAL, "failsafe: controller output not finite")
        if snap.eso_err is not None and not self._eso_announced:
            inside = abs(snap.eso_err[0]) < ESO_ERR_CONVERGED[0] and abs(snap.eso_err[1]) < ESO_ERR_CONVERGED[1]
            if not inside:
                self._eso_inside_since = None
            elif self._eso_inside_since is None:
                self._eso_inside_since = snap.time_usec
            elif snap.time_usec - self._eso_inside_since >= ESO_DWELL_US:
                self._eso_announced = True
                self._text(mav.MAV_SEVERITY_INFO, f"ESO converged at t={snap.time_usec * 1e-6:.2f} s")
        if self.mission_active and snap.out is not None:
            self._mission_progress(snap)

    # -- message dispatch ---------------------------------------------------------------
    def _on_message(self, link_id: int, link: _Link, m, addr, now: float, snap: VehicleSnapshot) -> None:
        src = (m.get_srcSystem(), m.get_srcComponent())
        if src == (self.config.sysid, self.config.compid):
            return   # our own frames looped back
        link.stats["rx_messages"] += 1
        link.last_rx = now
        if not link.fixed and link.peer != addr:
            link.peer = addr
        if not link.heard:
            link.heard = True
            for msgid in link.due:
                link.due[msgid] = now
            if now < self._next_hb:
                self._send(link_id, self._heartbeat())
        t = m.get_type()
        handler = getattr(self, "_on_" + t.lower(), None)
        if handler is not None:
            if hasattr(m, "target_system") and m.target_system not in (0, self.config.sysid):
                link.stats["not_for_us"] += 1
                return
            if hasattr(m, "target_component") and m.target_component not in (0, self.config.compid):
                link.stats["not_for_us"] += 1
                return
            handler(link_id, link, m, addr, snap, src)

    # heartbeat of a GCS: liveness only (handled in _on_message)
    def _on_heartbeat(self, *_):
        pass

    def _on_setup_signing(self, link_id, link, m, addr, snap, src):
        """The key is the autopilot's configuration, never set over the link (MAVProxy ``signing setup``)."""
        self._text(mav.MAV_SEVERITY_WARNING, "SETUP_SIGNING ignored: the key comes from the autopilot's "
                                             "--signing-key-file or SAUCER_SITL_SIGNING_KEY")

    # -- parameters -----------------------------------------------------------------------
    def _param_value(self, i: int) -> mav.MAVLink_param_value_message:
        name, value = self._rows[i][0], self._rows[i][1]
        return mav.MAVLink_param_value_message(name.encode(), f32(value), REAL32, len(self._rows), i)

    def _on_param_request_list(self, link_id, link, m, addr, snap, src):
        now = self._last_now    # one datagram in, len(rows) out: unthrottled, a flood of these is a reply flood
        if now is not None and now - link.last_list < PARAM_LIST_MIN_S:
            link.stats["param_list_throttled"] += 1
            return
        link.last_list = now if now is not None else -math.inf
        link.list_next, link.list_addr = 0, addr    # (re)start the list: sent as it is taken

    def _next_list_item(self):
        """(link, PARAM_VALUE, destination) of the next list entry, links taken in turn; None when done."""
        n = len(self.links)
        for j in range(n):
            i = (self._list_turn + j) % n
            link = self.links[i]
            k = link.list_next
            if k < 0:
                continue
            link.list_next = k + 1 if k + 1 < len(self._rows) else -1
            dest = link.list_addr if link.list_addr is not None else link.peer
            if dest is None:
                link.list_next = -1
                continue
            self._list_turn = i + 1
            return i, self._param_value(k), dest
        return None

    def _on_param_request_read(self, link_id, link, m, addr, snap, src):
        name = _cstr(m.param_id)
        i = m.param_index if m.param_index >= 0 else self._index.get(name, -1)
        if 0 <= i < len(self._rows):
            self._send(link_id, self._param_value(i), addr)
        else:
            link.stats["param_unknown"] += 1

    def _on_param_set(self, link_id, link, m, addr, snap, src):
        name = _cstr(m.param_id)
        if name not in self._index:
            self.stats["param_rejected"] += 1
            self._text(mav.MAV_SEVERITY_WARNING, f"param set: no parameter {name}")
            return
        if m.param_type != REAL32:
            self.stats["param_rejected"] += 1
            self._text(mav.MAV_SEVERITY_WARNING, f"param set {name}: type {m.param_type} refused, all are REAL32")
            self._send(link_id, self._param_value(self._index[name]), addr)
            return
        if not self._set_param(name, float(m.param_value)):
            self._send(link_id, self._param_value(self._index[name]), addr)

    def _set_param(self, name: str, value: float, quiet: bool = False) -> bool:
        """Validate and apply; broadcast PARAM_VALUE; True if it changed. On refusal say why."""
        i = self._index[name]
        old = self._rows[i][1]
        if f32(value) == f32(old):
            self._broadcast(self._param_value(i))
            return True
        if name == "CTRL_KIND" and self.flying:
            self._text(mav.MAV_SEVERITY_WARNING, "CTRL_KIND: controller cannot change in flight")
            self.stats["param_rejected"] += 1
            return False
        lo, hi = self._rows[i][2], self._rows[i][3]
        try:
            if not math.isfinite(value):
                raise ParameterError(f"param {name}={value} rejected: not finite")
            if not lo <= value <= hi:
                raise ParameterError(f"param {name}={value:g} rejected: outside [{lo:g}, {hi:g}]")
            new = self.params.with_parameter(name, value)
        except ParameterError as exc:   # bounds, or a cross-check of the block (e.g. ς2 < ς1)
            why = str(exc)
            self._text(mav.MAV_SEVERITY_WARNING, why if why.startswith("param ") else f"param {name} rejected: {why}")
            self.stats["param_rejected"] += 1
            return False
        self._install(new)
        self._events.append(ParamsChanged(new, name, value))
        self.stats["param_set"] += 1
        self._broadcast(self._param_value(i))
        if not quiet:
            self._text(mav.MAV_SEVERITY_INFO, f"param {name} = {value:g}")
        return True

    def _install(self, params: ControllerParams) -> None:
        self.params = params
        self._rows = params.parameter_table()

    # -- commands -------------------------------------------------------------------------
    def _on_command_long(self, link_id, link, m, addr, snap, src):
        p = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
        self._command(link_id, m.command, p, None, addr, snap, src)

    def _on_command_int(self, link_id, link, m, addr, snap, src):
        p = (m.param1, m.param2, m.param3, m.param4, m.x, m.y, m.z)
        self._command(link_id, m.command, p, m.frame, addr, snap, src)

    def _command(self, link_id, cmd, p, frame, addr, snap, src):
        self.stats[f"command_{cmd}"] += 1
        after = []
        result = mav.MAV_RESULT_UNSUPPORTED
        p = [_whole(v) if k in _INT_PARAMS.get(cmd, ()) else v for k, v in enumerate(p)]
        if any(p[k] is None for k in _INT_PARAMS.get(cmd, ())):
            result = mav.MAV_RESULT_DENIED      # an id, frame or index that is NaN, ±inf or not whole
        elif cmd == mav.MAV_CMD_REQUEST_MESSAGE or cmd == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            msgid = int(p[0]) if cmd == mav.MAV_CMD_REQUEST_MESSAGE else mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION
            msgs = self._requested(msgid, snap)
            result = mav.MAV_RESULT_UNSUPPORTED if msgs is None else \
                (mav.MAV_RESULT_ACCEPTED if msgs else mav.MAV_RESULT_TEMPORARILY_REJECTED)
            after = msgs or []
        elif cmd == mav.MAV_CMD_GET_HOME_POSITION:
            result, after = mav.MAV_RESULT_ACCEPTED, [self._home()]
        elif cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(link_id, int(p[0]), p[1])
        elif cmd == mav.MAV_CMD_GET_MESSAGE_INTERVAL:
            msgid = int(p[0])
            iv = self.links[link_id].interval_s.get(msgid)
            if iv is None:
                result = mav.MAV_RESULT_UNSUPPORTED
            else:
                result = mav.MAV_RESULT_ACCEPTED
                after = [mav.MAVLink_message_interval_message(msgid, int(round(iv * 1e6)) if iv > 0 else -1)]
        elif cmd == mav.MAV_CMD_DO_CHANGE_ALTITUDE:
            result = self._target_in_frame(p[0], int(p[1]), "DO_CHANGE_ALTITUDE")
        elif cmd == mav.MAV_CMD_DO_REPOSITION:
            alt = p[6]
            if alt is None or not math.isfinite(alt):
                result = mav.MAV_RESULT_ACCEPTED       # no altitude part: nothing to change
            else:
                result = self._target_in_frame(alt, frame if frame is not None else mav.MAV_FRAME_GLOBAL,
                                               "DO_REPOSITION")
        elif cmd == mav.MAV_CMD_DO_SET_MODE:
            result = self._set_mode(p[1])
        elif cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] >= 0.5 or not self.flying:
                result = mav.MAV_RESULT_ACCEPTED
            else:
                self._text(mav.MAV_SEVERITY_WARNING, "disarm refused: HIL flight in progress")
                result = mav.MAV_RESULT_DENIED
        elif cmd == mav.MAV_CMD_PREFLIGHT_STORAGE:
            result = self._storage(int(p[0]))
        elif cmd == mav.MAV_CMD_MISSION_START:
            result = self._mission_start(int(p[0]) if math.isfinite(p[0]) and 0 < p[0] < 2**31 else 0)
        elif cmd == mav.MAV_CMD_DO_SET_MISSION_CURRENT:
            result = self._mission_set_current(int(p[0]))
        if result != mav.MAV_RESULT_ACCEPTED:
            self.stats["command_refused"] += 1
        self._send(link_id, mav.MAVLink_command_ack_message(cmd, result, 0, 0, src[0], src[1]), addr)
        for msg in after:
            self._send(link_id, msg, addr)

    def _requested(self, msgid: int, snap: VehicleSnapshot):
        """Messages answering a request for ``msgid``: None unsupported, [] not available yet."""
        if msgid == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return [self._autopilot_version()]
        if msgid == mav.MAVLINK_MSG_ID_HEARTBEAT:
            return [self._heartbeat()]
        if msgid in STREAM_DEFAULT_HZ:
            if snap.state is None and msgid in NEEDS_STATE:
                return []
            return self._telemetry(msgid, snap)
        return None

    def _set_interval(self, link_id: int, msgid: int, interval_us: float) -> int:
        link = self.links[link_id]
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
        link.due[msgid] = self._last_now if self._last_now is not None else -math.inf
        return mav.MAV_RESULT_ACCEPTED

    def _set_mode(self, custom_mode: float) -> int:
        kind = int(custom_mode)
        if kind == int(self.params.kind):
            return mav.MAV_RESULT_ACCEPTED
        if kind not in (0, 1, 2):
            return mav.MAV_RESULT_DENIED
        return mav.MAV_RESULT_ACCEPTED if self._set_param("CTRL_KIND", float(kind)) else mav.MAV_RESULT_DENIED

    def _storage(self, action: int) -> int:
        if action == 2:
            changed = [r for r, d in zip(self._rows, self.defaults.parameter_table(), strict=True) if r[1] != d[1]]
            if self.flying and any(r[0] == "CTRL_KIND" for r in changed):
                self._text(mav.MAV_SEVERITY_WARNING, "param reset refused: CTRL_KIND cannot change in flight")
                return mav.MAV_RESULT_DENIED
            if changed:
                self._install(self.defaults)
                self._events.append(ParamsChanged(self.defaults, "*", math.nan))
                for i in range(len(self._rows)):
                    self._broadcast(self._param_value(i))
            self._text(mav.MAV_SEVERITY_INFO, f"params reset to defaults ({len(changed)} changed)")
            return mav.MAV_RESULT_ACCEPTED
        if action not in (0, 1):
            return mav.MAV_RESULT_UNSUPPORTED
        if not self.config.storage:
            self._text(mav.MAV_SEVERITY_WARNING, "no parameter file configured (--param-file)")
            return mav.MAV_RESULT_DENIED
        self._events.append(StoreParams(format_param_file(self.params, self.defaults)) if action == 1 else LoadParams())
        return mav.MAV_RESULT_ACCEPTED

    # -- altitude targets -------------------------------------------------------------------
    def _target_in_frame(self, alt: float, frame: int, source: str) -> int:
        if frame in (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT):
            absolute = alt
        elif frame in (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            absolute = alt + self.config.home_alt_m
        else:
            self._text(mav.MAV_SEVERITY_WARNING, f"{source}: altitude frame {frame} not supported")
            return mav.MAV_RESULT_DENIED
        return mav.MAV_RESULT_ACCEPTED if self._target(absolute, source) else mav.MAV_RESULT_DENIED

    def _target(self, alt_m: float, source: str, from_mission: bool = False) -> bool:
        c = self.config
        if not (math.isfinite(alt_m) and c.alt_min_m <= alt_m <= c.alt_max_m):
            self._text(mav.MAV_SEVERITY_WARNING,
                       f"{source}: {alt_m:g} m outside [{c.alt_min_m:g}, {c.alt_max_m:g}]")
            self.stats["target_rejected"] += 1
            return False
        if self.mission_active and not from_mission:
            self.mission_active = False
            self._text(mav.MAV_SEVERITY_INFO, "mission paused by a guided altitude target")
        if alt_m != self.target_alt_m:
            self.target_alt_m = alt_m
            self._events.append(AltitudeTarget(alt_m, source))
            self.stats["targets"] += 1
            self._text(mav.MAV_SEVERITY_INFO, f"altitude target {alt_m:.1f} m ({source})")
        return True

    def _on_set_position_target_global_int(self, link_id, link, m, addr, snap, src):
        if m.type_mask & mav.POSITION_TARGET_TYPEMASK_Z_IGNORE:
            return
        self._target_in_frame(m.alt, m.coordinate_frame, "SET_POSITION_TARGET")

    # -- mission ----------------------------------------------------------------------------
    def _mission_ack(self, link_id, addr, src, result, mission_type=mav.MAV_MISSION_TYPE_MISSION):
        self._send(link_id, mav.MAVLink_mission_ack_message(src[0], src[1], result, mission_type), addr)

    def _on_mission_request_list(self, link_id, link, m, addr, snap, src):
        n = len(self.mission) if m.mission_type == mav.MAV_MISSION_TYPE_MISSION else 0
        self._send(link_id, mav.MAVLink_mission_count_message(src[0], src[1], n, m.mission_type), addr)

    def _item_message(self, it: _Item, src, as_int: bool):
        current = 1 if (self.mission_active and it.seq == self.mission_seq) else 0
        if as_int:
            return mav.MAVLink_mission_item_int_message(src[0], src[1], it.seq, it.frame, it.command, current, 1,
                                                        *it.params, it.x, it.y, it.z, mav.MAV_MISSION_TYPE_MISSION)
        return mav.MAVLink_mission_item_message(src[0], src[1], it.seq, it.frame, it.command, current, 1,
                                                *it.params, it.x * 1e-7, it.y * 1e-7, it.z,
                                                mav.MAV_MISSION_TYPE_MISSION)

    def _on_mission_request_int(self, link_id, link, m, addr, snap, src, as_int=True):
        if link.upload is not None:
            return
        if m.mission_type != mav.MAV_MISSION_TYPE_MISSION or not 0 <= m.seq < len(self.mission):
            self._mission_ack(link_id, addr, src, mav.MAV_MISSION_INVALID_SEQUENCE, m.mission_type)
            return
        self._send(link_id, self._item_message(self.mission[m.seq], src, as_int), addr)

    def _on_mission_request(self, link_id, link, m, addr, snap, src):
        self._on_mission_request_int(link_id, link, m, addr, snap, src, as_int=False)

    def _on_mission_count(self, link_id, link, m, addr, snap, src):
        if m.mission_type != mav.MAV_MISSION_TYPE_MISSION:
            self._mission_ack(link_id, addr, src, mav.MAV_MISSION_ACCEPTED if m.count == 0
                              else mav.MAV_MISSION_UNSUPPORTED, m.mission_type)
            return
        if m.count == 0:
            self._mission_clear()
            self._mission_ack(link_id, addr, src, mav.MAV_MISSION_ACCEPTED)
            return
        link.upload = {"count": m.count, "items": [], "src": src}
        self._send(link_id, mav.MAVLink_mission_request_int_message(src[0], src[1], 0), addr)

    def _on_mission_item_int(self, link_id, link, m, addr, snap, src, scale=1):
        current = m.current
        if current in (2, 3):   # guided target (ArduPilot) / change altitude (MAVProxy changealt)
            ok = m.command == mav.MAV_CMD_NAV_WAYPOINT and \
                self._target_in_frame(m.z, m.frame, "guided MISSION_ITEM") == mav.MAV_RESULT_ACCEPTED
            self._mission_ack(link_id, addr, src, mav.MAV_MISSION_ACCEPTED if ok else mav.MAV_MISSION_DENIED)
            return
        up = link.upload
        if up is None or m.mission_type != mav.MAV_MISSION_TYPE_MISSION:
            return
        if m.seq != len(up["items"]):
            self._send(link_id, mav.MAVLink_mission_request_int_message(src[0], src[1], len(up["items"])), addr)
            return
        if m.command != mav.MAV_CMD_NAV_WAYPOINT:
            link.upload = None
            self._text(mav.MAV_SEVERITY_WARNING, f"mission item {m.seq}: only NAV_WAYPOINT (altitude) supported")
            self._mission_ack(link_id, addr, src, mav.MAV_MISSION_UNSUPPORTED)
            return
        if m.frame in (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT):
            alt = m.z
        elif m.frame in (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            alt = m.z + self.config.home_alt_m
        else:
            link.upload = None
            self._mission_ack(link_id, addr, src, mav.MAV_MISSION_UNSUPPORTED_FRAME)
            return
        if not (math.isfinite(alt) and self.config.alt_min_m <= alt <= self.config.alt_max_m):
            link.upload = None
            self._text(mav.MAV_SEVERITY_WARNING, f"mission item {m.seq}: altitude {alt:g} m outside limits")
            self._mission_ack(link_id, addr, src, mav.MAV_MISSION_INVALID_PARAM7)
            return
        x, y = (m.x, m.y) if scale == 1 else (_clamp_i32(m.x * 1e7), _clamp_i32(m.y * 1e7))
        up["items"].append(_Item(m.seq, m.frame, m.command, (m.param1, m.param2, m.param3, m.param4), x, y, m.z, alt))
        if len(up["items"]) < up["count"]:
            self._send(link_id, mav.MAVLink_mission_request_int_message(src[0], src[1], len(up["items"])), addr)
            return
        self.mission = up["items"]
        link.upload = None
        self.mission_seq = 0
        self.mission_active = False
        self._mission_ack(link_id, addr, src, mav.MAV_MISSION_ACCEPTED)
        self._text(mav.MAV_SEVERITY_INFO, f"mission of {len(self.mission)} altitude waypoints stored")

    def _on_mission_item(self, link_id, link, m, addr, snap, src):
        self._on_mission_item_int(link_id, link, m, addr, snap, src, scale=1e7)

    def _on_mission_clear_all(self, link_id, link, m, addr, snap, src):
        if m.mission_type == mav.MAV_MISSION_TYPE_MISSION:
            self._mission_clear()
        self._mission_ack(link_id, addr, src, mav.MAV_MISSION_ACCEPTED, m.mission_type)

    def _on_mission_set_current(self, link_id, link, m, addr, snap, src):
        self._mission_set_current(m.seq)

    def _mission_clear(self) -> None:
        self.mission, self.mission_seq, self.mission_active = [], 0, False

    def _mission_set_current(self, seq: int) -> int:
        if not 0 <= seq < len(self.mission):
            return mav.MAV_RESULT_DENIED
        self.mission_seq = seq
        self._reach_since = None
        if self.mission_active:
            self._target(self.mission[seq].alt_m, f"mission item {seq}", from_mission=True)
        self._broadcast(self._mission_current())
        return mav.MAV_RESULT_ACCEPTED

    def _mission_start(self, first: int) -> int:
        if not 0 <= first < len(self.mission):
            self._text(mav.MAV_SEVERITY_WARNING, "mission start: no mission (or bad first item)")
            return mav.MAV_RESULT_DENIED
        self.mission_active = True
        self.mission_seq = first
        self._reach_since = None
        self._text(mav.MAV_SEVERITY_INFO, f"mission started at item {first}")
        self._target(self.mission[first].alt_m, f"mission item {first}", from_mission=True)
        self._broadcast(self._mission_current())
        return mav.MAV_RESULT_ACCEPTED

    def _mission_progress(self, snap: VehicleSnapshot) -> None:
        it = self.mission[self.mission_seq]
        radius = it.params[1] if it.params[1] > 0 else self.config.accept_radius_m
        if abs(snap.out[sig.H_EST] - it.alt_m) > radius:
            self._reach_since = None
            return
        if self._reach_since is None:
            self._reach_since = snap.time_usec
        if snap.time_usec - self._reach_since < max(it.params[0], 0.0) * 1e6:
            return
        self._broadcast(mav.MAVLink_mission_item_reached_message(it.seq))
        self._reach_since = None
        if self.mission_seq + 1 < len(self.mission):
            self.mission_seq += 1
            self._target(self.mission[self.mission_seq].alt_m, f"mission item {self.mission_seq}", from_mission=True)
        else:
            self.mission_active = False
            self._text(mav.MAV_SEVERITY_INFO, f"mission complete at t={snap.time_usec * 1e-6:.1f} s")
        self._broadcast(self._mission_current())

    # -- FTP, timesync --------------------------------------------------------------------
    def _on_file_transfer_protocol(self, link_id, link, m, addr, snap, src):
        req = bytes(m.payload)
        seq = (int.from_bytes(req[0:2], "little") + 1) & 0xFFFF
        session, opcode = req[2], req[3]
        payload = bytearray(251)
        payload[0:2] = seq.to_bytes(2, "little")
        payload[2], payload[3], payload[4], payload[5] = session, FTP_NAK, 1, opcode
        payload[12] = FTP_ERR_FILE_NOT_FOUND if opcode in (4, 6, 7, 15) else FTP_ERR_UNKNOWN_COMMAND
        self._send(link_id, mav.MAVLink_file_transfer_protocol_message(0, src[0], src[1], list(payload)), addr)

    def _on_timesync(self, link_id, link, m, addr, snap, src):
        if m.tc1 == 0 and self._last_now is not None:
            self._send(link_id, mav.MAVLink_timesync_message(int(self._last_now * 1e9), m.ts1), addr)

    # -- outgoing messages ------------------------------------------------------------------
    def _send(self, link_id: int, msg, addr: tuple | None = None) -> None:
        """Queue ``msg`` for ``addr`` (default: the link's peer); framed when the shell takes it."""
        dest = addr if addr is not None else self.links[link_id].peer
        if dest is not None:
            self._out.append((link_id, msg, dest))

    def _frame(self, link_id: int, msg) -> bytes | None:
        """The MAVLink 2 frame of ``msg`` on ``link_id`` (next sequence number, signed if signing);
        None if it cannot be packed (counted as a handler error: a field out of its range)."""
        link = self.links[link_id]
        tx = link.tx
        if self.signing is not None:
            self.signing.stamp(tx, self._last_now)
        try:
            buf = msg.pack(tx)
        except Exception as exc:   # e.g. struct.error: a value outside its field
            link.stats["handler_errors"] += 1
            self.stats[f"handler_error:{type(exc).__name__}"] += 1
            return None
        tx.seq = (tx.seq + 1) & 0xFF
        link.stats["tx"] += 1
        return bytes(buf)

    def _broadcast(self, msg) -> None:
        for i, link in enumerate(self.links):
            if link.peer is not None:
                self._send(i, msg)

    def _text(self, severity: int, text: str) -> None:
        """STATUSTEXT on every link (split in 50-character chunks with an id if longer).

        WARNING and milder are rate-limited (a token bucket of TEXT_BURST texts refilled at
        TEXT_RATE_HZ of wall time), so a flood of refused requests is not a flood of texts;
        what was held back is counted and announced once the bucket refills."""
        if severity >= mav.MAV_SEVERITY_WARNING:
            self._refill_texts()
            if self._text_tokens < 1.0:
                self._text_suppressed += 1
                self.stats["statustext_suppressed"] += 1
                return
            self._text_tokens -= 1.0
        data = text.encode("utf-8", "replace")
        self.stats["statustext"] += 1
        if len(data) <= 50:
            self._broadcast(mav.MAVLink_statustext_message(severity, data, 0, 0))
            return
        self._statustext_id = self._statustext_id % 65535 + 1
        chunks = [data[i:i + 50] for i in range(0, len(data), 50)]
        for k, c in enumerate(chunks):
            self._broadcast(mav.MAVLink_statustext_message(severity, c, self._statustext_id, k))

    def _refill_texts(self) -> None:
        now = self._last_now
        if now is not None:
            if self._text_t is not None and now > self._text_t:
                self._text_tokens = min(float(TEXT_BURST), self._text_tokens + (now - self._text_t) * TEXT_RATE_HZ)
            self._text_t = now

    def _heartbeat(self):
        snap = self._last_snap
        base = (mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_HIL_ENABLED
                | mav.MAV_MODE_FLAG_GUIDED_ENABLED)
        if self.flying:
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mission_active:
            base |= mav.MAV_MODE_FLAG_AUTO_ENABLED
        status = (mav.MAV_STATE_CRITICAL if self.failsafe else
                  mav.MAV_STATE_ACTIVE if self.flying else mav.MAV_STATE_STANDBY)
        kind = snap.kind if snap is not None else int(self.params.kind)
        return mav.MAVLink_heartbeat_message(mav.MAV_TYPE_FIXED_WING, mav.MAV_AUTOPILOT_GENERIC, base, kind, status, 3)

    def _autopilot_version(self):
        caps = (mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT)
        a, b, c = self.config.version
        sw = (a << 24) | (b << 16) | (c << 8) | mav.FIRMWARE_VERSION_TYPE_DEV
        return mav.MAVLink_autopilot_version_message(caps, sw, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
                                                     0x5A5C_E000_0000_0000 | self.config.sysid)

    def _home(self):
        c = self.config
        return mav.MAVLink_home_position_message(int(round(c.lat0_deg * 1e7)), int(round(c.lon0_deg * 1e7)),
                                                 int(round(c.home_alt_m * 1000)), 0.0, 0.0, 0.0,
                                                 [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)

    def _mission_current(self):
        n = len(self.mission)
        state = (MISSION_STATE_NO_MISSION if n == 0 else MISSION_STATE_ACTIVE if self.mission_active
                 else MISSION_STATE_NOT_STARTED)
        return mav.MAVLink_mission_current_message(self.mission_seq if n else 0, n, state, 0)

    def _sys_status(self, snap: VehicleSnapshot):
        healthy = SENSORS | mav.MAV_SYS_STATUS_GEOFENCE   # no fence: never breached
        if self.failsafe:
            healthy &= ~(mav.MAV_SYS_STATUS_SENSOR_GPS | mav.MAV_SYS_STATUS_AHRS
                         | mav.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL)
        errors = sum(ln.stats["rx_errors"] for ln in self.links)
        return mav.MAVLink_sys_status_message(SENSORS, SENSORS, healthy, 0, 65535, -1, -1, 0,
                                              min(errors, 65535), min(snap.hil_rejected, 65535), 0, 0, 0)

    def _telemetry(self, msgid: int, snap: VehicleSnapshot) -> list:
        """The message(s) of stream ``msgid`` for this snapshot."""
        if msgid == mav.MAVLINK_MSG_ID_SYS_STATUS:
            return [self._sys_status(snap)]
        if msgid == mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            landed = mav.MAV_LANDED_STATE_IN_AIR if self.flying else mav.MAV_LANDED_STATE_UNDEFINED
            return [mav.MAVLink_extended_sys_state_message(mav.MAV_VTOL_STATE_FW, landed)]
        if msgid == mav.MAVLINK_MSG_ID_MISSION_CURRENT:
            return [self._mission_current()]
        if msgid == mav.MAVLINK_MSG_ID_HOME_POSITION:
            return [self._home()]
        s, out = snap.state, snap.out
        t_ms = max(snap.time_usec, 0) // 1000 & 0xFFFFFFFF
        h = out[sig.H_EST]
        v_n, v_e, v_d = s[10] * 0.01, s[11] * 0.01, s[12] * 0.01
        airspeed = math.sqrt(v_n * v_n + v_e * v_e + v_d * v_d)
        climb = airspeed * math.sin(out[sig.MU_EST])
        yaw = s[3]
        hdg_deg = (yaw * DEG_PER_RAD) % 360.0
        if msgid == mav.MAVLINK_MSG_ID_ATTITUDE:
            return [mav.MAVLink_attitude_message(t_ms, s[1], s[2], s[3], s[4], s[5], s[6])]
        if msgid == mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            return [mav.MAVLink_attitude_quaternion_message(t_ms, *_quaternion(s[1], s[2], s[3]), s[4], s[5], s[6])]
        if msgid == mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            alt_mm = _clamp_i32(h * 1000.0)
            rel_mm = _clamp_i32((h - self.config.home_alt_m) * 1000.0)
            return [mav.MAVLink_global_position_int_message(t_ms, s[7], s[8], alt_mm, rel_mm, s[10], s[11], s[12],
                                                            int(round(hdg_deg * 100)) % 36000)]
        if msgid == mav.MAVLINK_MSG_ID_VFR_HUD:
            return [mav.MAVLink_vfr_hud_message(airspeed, math.hypot(v_n, v_e), int(round(hdg_deg)) % 360,
                                                int(round(min(max(snap.throttle, 0.0), 1.0) * 100)), h, climb)]
        if msgid == mav.MAVLINK_MSG_ID_ALTITUDE:
            rel = h - self.config.home_alt_m
            return [mav.MAVLink_altitude_message(snap.time_usec, h, h, rel, rel, math.nan, math.nan)]
        if msgid == mav.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT:
            return [mav.MAVLink_nav_controller_output_message(0.0, out[sig.THETA_R] * DEG_PER_RAD, int(round(hdg_deg)),
                                                              int(round(hdg_deg)), 0, out[sig.H_D] - h, 0.0, 0.0)]
        if msgid == mav.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW:
            return [mav.MAVLink_servo_output_raw_message(snap.time_usec & 0xFFFFFFFF, 0, *snap.servo_pwm)]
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


#: COMMAND_LONG/INT params (0-based) that are integers: ids, frames, indices, actions.
_INT_PARAMS: dict[int, tuple[int, ...]] = {
    mav.MAV_CMD_REQUEST_MESSAGE: (0,), mav.MAV_CMD_SET_MESSAGE_INTERVAL: (0,),
    mav.MAV_CMD_GET_MESSAGE_INTERVAL: (0,), mav.MAV_CMD_DO_CHANGE_ALTITUDE: (1,),
    mav.MAV_CMD_DO_SET_MODE: (1,), mav.MAV_CMD_PREFLIGHT_STORAGE: (0,), mav.MAV_CMD_DO_SET_MISSION_CURRENT: (0,)}


def _whole(v: float) -> float | None:
    """``v`` if it is a whole number a MAVLink id or index can be (|v| < 2**31), else None."""
    return v if math.isfinite(v) and v == int(v) and abs(v) < 2**31 else None


def _cstr(v) -> str:
    if isinstance(v, bytes):
        v = v.decode("utf-8", "replace")
    return v.split("\x00", 1)[0]


def _clamp_i32(v: float) -> int:
    if not math.isfinite(v):
        return 0
    return int(min(max(round(v), -2147483647), 2147483647))


def _quaternion(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """Hamilton quaternion (w, x, y, z) of ZYX Euler angles [rad]."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)

