"""Drive a real flight controller in HITL (sans-IO core): what jMAVSim and Gazebo do towards a PX4 board.

A PX4 board with ``SYS_HITL = 1`` on a USB serial line wants, from the simulator
(PX4-SITL_gazebo-classic ``src/mavlink_interface.cpp``, jMAVSim ``MAVLinkHILSystem.java``,
PX4-Autopilot ``src/modules/mavlink/mavlink_receiver.cpp``):

    HEARTBEAT   at 1 Hz from the start: "in order to start the mavlink instance on Pixhawk
                over USB, we need to send heartbeats" (Gazebo's ``SendHeartbeat``: sysid 1,
                compid 200, MAV_TYPE_GENERIC, MAV_AUTOPILOT_INVALID, base_mode 0). PX4's USB
                instance transmits only once it has received a message (``mavlink start -w``:
                ``set_has_received_messages``).
    HIL_SENSOR  at 250 Hz (jMAVSim's DEFAULT_SIM_RATE; ``jmavsim_run.sh -r 250`` in PX4's HITL
                guide), and HIL_GPS at 5-10 Hz, once the board's heartbeat has been heard
                (jMAVSim starts them on the board's heartbeat); the simulator core frames
                them, one step each (:meth:`BoardLink.send_sensors`). The receiver decodes them only
                in HIL mode (``_mavlink->get_hil_enabled()``); it has no handler for HIL_STATE
                (#90) at all.
    no lockstep: real time only; the board runs on its own clock and its ``time_usec`` is its
                boot time, not ours.

and answers with HIL_ACTUATOR_CONTROLS (PX4 ``streams/HIL_ACTUATOR_CONTROLS.hpp``):
``controls[i]`` = output i of ``actuator_outputs_sim`` (the function of output i is parameter
``HIL_ACT_FUNCi``: 201.. servos in [-1, 1], 101.. motors in [0, 1]); ``time_usec`` = the
outputs' timestamp (the board's boot clock); ``mode`` = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, plus
SAFETY_ARMED when armed, HIL_ENABLED when HIL is on (and AUTO / MANUAL_INPUT / STABILIZE /
GUIDED from its control mode); ``flags`` = 0 (v1.14 ``HilActuatorControls::send``: ``msg.flags
= 0``; MAVLink's bit 0 LOCKSTEP is never set over serial): reported, never obeyed.

:class:`BoardLink` applies the controls only when ``mode`` has both SAFETY_ARMED and
HIL_ENABLED; otherwise the effectors go to their safe values (every control 0: surfaces
neutral, throttle off, as jMAVSim and Gazebo do for a disarmed board) and the frame is counted
(``disarmed``). Everything else the board sends goes to the ground station whole and unchanged
(as jMAVSim, which skips only the HIL messages); everything the ground station sends goes to
the board whole and unchanged (Gazebo's ``pollFromQgcAndSdk``).

Default output layout (:data:`PX4_FW_CHANNEL_MAP`): PX4's fixed-wing mixer order, AERT, as
PX4's one-time fixed-wing HITL airframe ``1000_rc_fw_easystar.hil`` declared it (``@output
MAIN1 aileron, MAIN2 elevator, MAIN3 rudder, MAIN4 throttle``; HIL_ACT_FUNC1..4 = 201, 202,
203, 101). What is flown follows PX4's control allocation, as for PX4 SITL
(:mod:`sitl.px4.airframe`, :func:`board_channel_map`): [1] elevator -> δ1LR with PX4's sign
(a positive elevator output pitches the nose up, ``CA_SV_CSk_TRQ_P`` > 0 in every PX4
fixed-wing airframe; our δ1 > 0 pitches it down: δ1 = −controls[1] × 25°), [3] throttle; the
aileron [0] and rudder [2] are PX4's roll and yaw effectors, which the symmetric tailerons
δ2LR and split drag rudders δ3 of our longitudinal plant are not: those keep the scenario's
fixed values. ``--channel-map`` changes the indices.

The core takes whole frames (the stream parser's, :mod:`sitl.link.stream`) and ``now`` [s, the
shell's monotonic clock], and returns frames; it owns no socket and reads no clock.
"""

from __future__ import annotations

import enum
import math
from collections import Counter
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from sitl.link import hil
from sitl.link.framing import CRC_LEN, HEADER_V2, IFLAG_SIGNED, STX_V2, msgid_of
from sitl.parameters import ParamBlock, ParameterError, param


class Board(enum.Enum):
    """Flight-controller behaviours the simulator can drive (``sim --board``)."""

    PX4 = "px4"


@dataclass(frozen=True)
class BoardRates(ParamBlock):
    """Rates of the frames the simulator sends a board [Hz of wall time]."""

    heartbeat_hz: float = param(1.0, 0.2, 10.0, "Hz", "HEARTBEAT to the board", "HIL_HB_RATE")
    sensor_hz: float = param(250.0, 10.0, 1000.0, "Hz", "HIL_SENSOR to the board", "HIL_SENS_RATE")
    gps_hz: float = param(10.0, 1.0, 50.0, "Hz", "HIL_GPS to the board", "HIL_GPS_RATE")


#: PX4's fixed-wing output order (AERT: aileron, elevator, rudder, throttle) on our effectors.
PX4_FW_CHANNEL_MAP = hil.ChannelMap(ch_taileron=0, ch_elevator=1, ch_rudder=2, ch_throttle=3)

#: The mode bits a board must set for its controls to be flown.
MODE_REQUIRED = hil.MODE_ARMED_HIL
#: What the effectors get from a board that is not armed in HIL: every control 0.
SAFE_CONTROLS = np.zeros(16)

_HEARTBEAT_ID = mavlink2.MAVLINK_MSG_ID_HEARTBEAT
_CONTROLS_ID = mavlink2.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS
#: CRC_EXTRA of each message of the dialect (the board link renumbers the frames it sends).
_CRC_EXTRA = {i: c.crc_extra for i, c in mavlink2.mavlink_map.items()}


def board_channel_map(cm: hil.ChannelMap = PX4_FW_CHANNEL_MAP):
    """What a PX4 board's controls fly, in ``cm``'s layout (the core's): the elevator channel
    with PX4's sign (−1: + nose up there, + nose down here) and the throttle channel
    (:class:`sitl.px4.airframe.Px4ChannelMap`, the same conversion PX4 SITL's controls get)."""
    from sitl.px4.airframe import Px4ChannelMap

    return Px4ChannelMap(elevator=int(cm.ch_elevator), elevator_sign=-1.0, throttle=int(cm.ch_throttle), limits=cm)


def parse_channel_map(spec: str, base: hil.ChannelMap = PX4_FW_CHANNEL_MAP) -> hil.ChannelMap:
    """``ch_elevator=1,ch_taileron=0`` (field names or their MAVLink names, e.g. HIL_CH_ELEV=1)
    applied to ``base``; ParameterError naming the fields when one is unknown or out of bounds."""
    names = {info.mav_name: name for name, info, _ in hil.ChannelMap.table()}
    changes: dict[str, float] = {}
    for item in filter(None, (s.strip() for s in spec.split(","))):
        key, sep, value = item.partition("=")
        if not sep:
            raise ParameterError(f"channel map {item!r}: expected NAME=VALUE")
        try:
            changes[names.get(key.strip(), key.strip())] = float(value)
        except ValueError:
            raise ParameterError(f"channel map {item!r}: {value!r} is not a number") from None
    return base.replace(**changes)


def msg_name(msgid: int) -> str:
    """pymavlink's name of a message id (``MSG_<id>`` for one the dialect does not define)."""
    cls = mavlink2.mavlink_map.get(msgid)
    return cls.msgname if cls is not None else f"MSG_{msgid}"


class Schedule:
    """Fixed-rate deadlines ``start + n T`` (computed, not summed: no drift); a deadline missed
    by more than a period is dropped (counted in ``skipped``), so a stall never sends a burst."""

    def __init__(self, rate_hz: float, start: float) -> None:
        self.period = 1.0 / rate_hz
        self.start = start
        self.n = 0              # deadlines passed
        self.skipped = 0

    @property
    def next(self) -> float:
        """The next deadline [s]."""
        return self.start + self.n * self.period

    def due(self, now: float) -> bool:
        """True (and the next deadline set) when ``now`` has reached the deadline."""
        if now < self.next:
            return False
        self.n += 1
        if self.next <= now:              # more than a period late: resume from now
            missed = math.floor((now - self.next) / self.period) + 1
            self.skipped += missed
            self.n += missed
        return True


@dataclass(frozen=True)
class BoardHeartbeat:
    """What the board's first heartbeat said, and when it came [s of the link clock]."""

    sysid: int
    compid: int
    type: int
    autopilot: int
    base_mode: int
    custom_mode: int
    system_status: int
    mavlink_version: int
    at_s: float

    def report(self) -> dict:
        return {"sysid": self.sysid, "compid": self.compid, "type": self.type, "autopilot": self.autopilot,
                "base_mode": self.base_mode, "custom_mode": self.custom_mode,
                "system_status": self.system_status, "mavlink": self.mavlink_version, "at_s": self.at_s}


class BoardLink:
    """The simulator's side of a HITL link to a PX4 board, no I/O.

    Calls, as the other cores (``now``: the shell's link clock [s]):

        link.receive_board(frame, now)   a whole frame from the serial line
        link.receive_gcs(frame, now)     a whole frame from the ground station
        link.handle_timer(now)           heartbeats now due
        link.get_timer()                 when to call handle_timer next [s]
        link.send_sensors(frames)        the plant's HIL_GPS / HIL_SENSOR frames for the board
        link.to_board(), link.to_gcs()   the frames to send now, oldest first

    The sensor frames come from the simulator core, one step each (the shell sends them only
    once :attr:`streaming`: the board's heartbeat has been heard). After ``receive_board``
    took a HIL_ACTUATOR_CONTROLS, ``fresh`` is True and ``controls`` holds the 16 controls to
    fly (the board's, or :data:`SAFE_CONTROLS` when it is not armed in HIL); the shell hands
    them to the simulator core and calls :meth:`taken`.
    """

    def __init__(self, rates: BoardRates | None = None, sysid: int = hil.SIM_SYSID,
                 compid: int = hil.SIM_COMPID, start: float = 0.0) -> None:
        self.rates = rates or BoardRates()
        self.sysid, self.compid = sysid, compid
        self.seq = 0
        self.heartbeats = Schedule(self.rates.heartbeat_hz, start)
        self.board: BoardHeartbeat | None = None
        self.first_heartbeat_sent_s = math.nan
        self.controls = SAFE_CONTROLS.copy()
        self.fresh = False
        self.armed = False
        self.motor_flags: int | None = None      # the board's last ``flags`` (PX4 v1.14 sends 0)
        self.last_mode: int | None = None
        self.sent = Counter()                    # frames for the board (own and the plant's), by name
        self.from_board = Counter()              # whole frames from the board, by message name
        self.to_gcs_count = Counter()            # of those, forwarded to the ground station
        self.from_gcs = Counter()                # whole frames from the ground station (all forwarded)
        self.applied = 0                         # controls flown as the board sent them
        self.disarmed = 0                        # controls replaced by the safe values (mode bits)
        self.refused = Counter()                 # HIL_ACTUATOR_CONTROLS not taken, by Drop kind
        self._board_out: list[bytes] = []
        self._gcs_out: list[bytes] = []
        self._mav = mavlink2.MAVLink(None)      # pymavlink's decoder for the heartbeat (v1 or v2)

    @property
    def streaming(self) -> bool:
        """The board has been heard: the sensor streams go to it."""
        return self.board is not None

    # -- timers ------------------------------------------------------------------------------
    def get_timer(self) -> float:
        """The next heartbeat [s]."""
        return self.heartbeats.next

    def handle_timer(self, now: float) -> None:
        """Queue the HEARTBEAT for the board when it is due at ``now`` (MAV_TYPE_GENERIC,
        MAV_AUTOPILOT_INVALID, base_mode 0: Gazebo's)."""
        if self.heartbeats.due(now):
            if math.isnan(self.first_heartbeat_sent_s):
                self.first_heartbeat_sent_s = now
            self._board_out.append(hil.frame(hil.HEARTBEAT, hil.HEARTBEAT.packer.pack(
                0, mavlink2.MAV_TYPE_GENERIC, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 3), self.seq,
                self.sysid, self.compid))
            self.sent["HEARTBEAT"] += 1
            self.seq = (self.seq + 1) & 0xFF

    def send_sensors(self, frames: list[bytes]) -> None:
        """The plant's frames for the board (HIL_GPS, HIL_SENSOR), whole, counted by name, each
        with the next number of this link's one sequence counter (:meth:`_numbered`)."""
        for f in frames:
            self._board_out.append(self._numbered(f))
            self.sent[msg_name(msgid_of(f))] += 1

    def _numbered(self, f: bytes) -> bytes:
        """``f`` (an unsigned MAVLink 2 frame of this component) renumbered with the link's
        next sequence number and its CRC made again. The heartbeat and the plant's frames
        leave one component (sysid/compid), so they share one counter, as Gazebo's
        mavlink_interface does: with two, the board's MAVLink receiver counts every switch
        between them as lost frames. A signed frame is left as it is (its signature covers
        the number; the board link is not signed)."""
        if f[0] != STX_V2 or f[2] & IFLAG_SIGNED:
            return f
        b = bytearray(f)
        b[4] = self.seq
        self.seq = (self.seq + 1) & 0xFF
        end = HEADER_V2 + b[1]
        crc = hil.x25_crc(bytes(b[1:end]) + bytes([_CRC_EXTRA[msgid_of(f)]]))
        b[end:end + CRC_LEN] = crc.to_bytes(CRC_LEN, "little")
        return bytes(b)

    # -- receive -----------------------------------------------------------------------------
    def receive_board(self, frame: bytes, now: float) -> None:
        """A whole frame from the board: controls taken, the rest forwarded to the ground station."""
        msgid = msgid_of(frame)
        name = msg_name(msgid)
        self.from_board[name] += 1
        if msgid == _CONTROLS_ID:
            self._controls(frame)
            return
        if msgid == _HEARTBEAT_ID and self.board is None:
            self._heartbeat(frame, now)
        self._gcs_out.append(frame)
        self.to_gcs_count[name] += 1

    def _heartbeat(self, frame: bytes, now: float) -> None:
        """The board's first heartbeat: remember it (the sensor streams start now)."""
        try:
            m = self._mav.decode(bytearray(frame))
        except Exception:        # pymavlink raises its own MAVError on a frame it cannot take
            return
        if m.autopilot == mavlink2.MAV_AUTOPILOT_INVALID:   # another simulator or a companion
            return
        self.board = BoardHeartbeat(m.get_srcSystem(), m.get_srcComponent(), m.type, m.autopilot, m.base_mode,
                                    m.custom_mode, m.system_status, m.mavlink_version, now)

    def _controls(self, frame: bytes) -> None:
        """HIL_ACTUATOR_CONTROLS (the codec of :mod:`sitl.link.hil`): applied when armed in HIL."""
        got = hil.decode(frame)
        if isinstance(got, hil.Drop):
            self.refused[got.value] += 1
            return
        if self.board is not None and got.sysid != self.board.sysid:
            self.refused[hil.Drop.WRONG_SOURCE.value] += 1
            return
        if (drop := hil.check_controls(got.fields)) is not None:
            self.refused[drop.value] += 1
            return
        flags, controls, mode = got.fields[1], got.fields[2:18], got.fields[18]
        self.motor_flags, self.last_mode = flags, mode
        self.armed = mode & MODE_REQUIRED == MODE_REQUIRED
        if self.armed:
            self.controls = np.array(controls, dtype=np.float64)
            self.applied += 1
        else:
            self.controls = SAFE_CONTROLS.copy()
            self.disarmed += 1
        self.fresh = True

    def taken(self) -> None:
        """The shell has handed :attr:`controls` to the simulator core."""
        self.fresh = False

    def receive_gcs(self, frame: bytes, now: float) -> None:
        """A whole frame from the ground station: to the board, unchanged."""
        self.from_gcs[msg_name(msgid_of(frame))] += 1
        self._board_out.append(frame)

    # -- send --------------------------------------------------------------------------------
    def to_board(self) -> list[bytes]:
        """Frames for the serial line, oldest first (own frames and the ground station's)."""
        out, self._board_out = self._board_out, []
        return out

    def to_gcs(self) -> list[bytes]:
        """Frames for the ground station, oldest first (the board's, unchanged)."""
        out, self._gcs_out = self._gcs_out, []
        return out

    def report(self) -> dict:
        """What went each way, the board's heartbeat, and what became of its controls."""
        flags = self.motor_flags
        return {"board_heartbeat": self.board.report() if self.board else None,
                "first_heartbeat_sent_s": self.first_heartbeat_sent_s,
                "sent": dict(self.sent), "from_board": dict(self.from_board),
                "forwarded_to_gcs": dict(self.to_gcs_count), "forwarded_to_board": dict(self.from_gcs),
                "controls_applied": self.applied, "controls_disarmed": self.disarmed,
                "controls_refused": dict(self.refused), "last_mode": self.last_mode,
                "motor_outputs": None if flags is None else [i for i in range(16) if flags >> i & 1],
                "heartbeats_skipped": self.heartbeats.skipped}
