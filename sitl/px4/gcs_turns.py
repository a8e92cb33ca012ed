"""The ground station PX4 needs, taking turns with the lockstep: reruns that are bit-identical.

:class:`sitl.px4.gcs.GroundStation` decides on PX4's own clock, but over UDP a decision reaches
PX4 at whatever PX4 time PX4 has reached when the datagram lands: in lockstep at 5-15x real
time a few milliseconds of wall clock are several steps, so the ARM command of two reruns
landed at 8.528 and 8.540 s of PX4 time and the histories parted from there (measured). The
remedy is to make the ground station a party to the lockstep. :class:`GcsTurns` (sans-IO)
gives it a turn every :data:`TURN_S` of PX4 time; the simulator's shell holds the next
HIL_SENSOR (so PX4's clock stands still) while a turn runs:

1. **What it knows is fixed.** PX4's stream is stamped in order: each message gets
   ``tau``, the running maximum of the PX4 times seen so far on the stream (``time_boot_ms``,
   or ``time_usec`` of the messages in :data:`BOOT_USEC`; messages without one, HEARTBEAT,
   COMMAND_ACK, STATUSTEXT, take their predecessor's). A turn at PX4
   time G hands the ground station exactly the messages with ``tau <= G - LAG_S``; the shell
   waits until the stream has passed that point (:meth:`GcsTurns.informed`, a message with
   ``tau > G - LAG_S`` has come: PX4 stamps ATTITUDE and the rest at its current time, so
   with the clock held at G it always comes). The set is a prefix of PX4's stream that
   depends on PX4's time only, never on how fast either side ran.
2. **When PX4 hears it is fixed.** The answers go out while PX4's clock stands at G, followed
   by MAV_CMD_GET_MESSAGE_INTERVAL: PX4's receiver thread handles commands in the order they
   come and answers this one itself, from that thread, with MESSAGE_INTERVAL
   (``src/modules/mavlink/mavlink_receiver.cpp``: ``handle_message_command_both`` →
   ``get_message_interval`` → ``mavlink_msg_message_interval_send``), where an ordinary
   COMMAND_ACK waits for the mavlink module's next turn on PX4's (held) clock. So once that
   MESSAGE_INTERVAL is back, everything sent before it has been taken in (published on uORB)
   at PX4 time G, and the shell lets the clock go on.

Whether PX4 itself is then deterministic is PX4's business (measured in docs/px4.md). In real
time (no lockstep) every message goes to the ground station as it comes and the answers go out
at once: no turns, nothing held.
"""

from __future__ import annotations

import math
from collections import deque

from pymavlink.dialects.v20 import common as mav

from sitl.px4.gcs import GCS_COMPID, GCS_SYSID, GroundStation

#: A turn every this much PX4 time [s] (25 steps at 250 Hz): heartbeats (0.5 s) and centred
#: MANUAL_CONTROL (0.05 s asked: sent at most once a turn) stay far inside PX4's link and RC loss
#: timeouts (COM_DL_LOSS_T 10 s, COM_RC_LOSS_T 0.5 s).
TURN_S = 0.1
#: A turn at G reads PX4's stream up to G - LAG_S [s]: PX4's mavlink thread sends what it
#: stamped at G a little later (on its own schedule), so G itself is not yet complete.
LAG_S = 0.1
#: Messages whose ``time_usec`` is PX4's boot time (ESTIMATOR_STATUS is the first stamped one
#: PX4 sends, at 10 Hz from its first EKF2 cycle; others' ``time_usec`` is GPS or Unix time).
BOOT_USEC = frozenset({"ESTIMATOR_STATUS", "ALTITUDE"})
#: The message id asked for in the barrier's MAV_CMD_GET_MESSAGE_INTERVAL (HEARTBEAT).
PING_MSG_ID = mav.MAVLINK_MSG_ID_HEARTBEAT


class GcsTurns:
    """PX4's ground-station bytes in (:meth:`datagram`), the :class:`GroundStation`'s frames out,
    in turns on the lockstep clock (module docstring), or at once when ``lockstep`` is false."""

    def __init__(self, gs: GroundStation, *, lockstep: bool = True, turn_s: float = TURN_S,
                 lag_s: float = LAG_S) -> None:
        self.gs, self.lockstep = gs, lockstep
        self.turn_s, self.lag_s = turn_s, lag_s
        self._parser = mav.MAVLink(None)
        self._parser.robust_parsing = True
        self._packer = mav.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
        self._queue: deque = deque()       # (tau [s], message) not yet handed to the ground station
        self._tau = -math.inf
        self.next_turn_s = turn_s
        self.awaiting_ping = False
        self.heard = False                 # PX4's ground-station link is up (a HEARTBEAT came)
        self.turns = 0
        self.pings = 0
        self.bad_bytes = 0
        self.foreign = 0                   # messages from another system (not PX4's)

    def datagram(self, data: bytes) -> None:
        """Take one datagram from PX4's ground-station port (any number of frames)."""
        try:
            msgs = self._parser.parse_buffer(data) or []
        except mav.MAVError:
            self.bad_bytes += len(data)
            return
        for m in msgs:
            t = m.get_type()
            if t == "BAD_DATA":
                self.bad_bytes += len(m.get_msgbuf())
                continue
            if m.get_srcSystem() != self.gs.target_system:
                self.foreign += 1
                continue
            if t == "HEARTBEAT" and m.get_srcComponent() == 1:
                self.heard = True
            if t == "MESSAGE_INTERVAL" and m.message_id == PING_MSG_ID:
                self.awaiting_ping = False
                continue
            if t == "COMMAND_ACK" and m.command == mav.MAV_CMD_GET_MESSAGE_INTERVAL:
                continue                   # the barrier's own acknowledgement, later
            tb = getattr(m, "time_boot_ms", None)
            if tb is not None and t != "HEARTBEAT":
                self._tau = max(self._tau, tb * 1e-3)
            elif t in BOOT_USEC:
                self._tau = max(self._tau, m.time_usec * 1e-6)
            self._queue.append((self._tau, m))

    def turn_due(self, px4_time_s: float) -> bool:
        """Lockstep: PX4's clock has reached the next turn (hold it there). Turns missed (the
        clock came to the first one late) are not made up: the next is the first grid point
        after ``px4_time_s``. Before PX4 has stamped anything (its modules still starting,
        which PX4 does on the wall clock: not reproducible anyway) a turn is skipped."""
        if not self.lockstep or px4_time_s < self.next_turn_s - 1e-9:
            return False
        grid = math.floor(px4_time_s / self.turn_s + 1e-9) * self.turn_s
        if self._tau == -math.inf:
            self.next_turn_s = grid + self.turn_s
            return False
        self.next_turn_s = grid               # the turn is this grid point's
        return True

    def informed(self) -> bool:
        """PX4's stream has passed ``turn - LAG_S``: everything the turn reads has come."""
        return self._tau > self.next_turn_s - self.lag_s

    def turn(self) -> list[bytes]:
        """Run the due turn (or, in real time, hand over everything): the ground station's
        answers as frames, ending with the barrier's ping when there are any (lockstep)."""
        cut = self.next_turn_s - self.lag_s if self.lockstep else math.inf
        out = []
        while self._queue and self._queue[0][0] <= cut:
            out += self.gs.receive(self._queue.popleft()[1])
        if self.lockstep:
            self.next_turn_s += self.turn_s
            self.turns += 1
        frames = [m.pack(self._packer) for m in out]
        if frames and self.lockstep:
            frames.append(mav.MAVLink_command_long_message(
                self.gs.target_system, 1, mav.MAV_CMD_GET_MESSAGE_INTERVAL, 0, PING_MSG_ID,
                0, 0, 0, 0, 0, 0).pack(self._packer))
            self.awaiting_ping = True
            self.pings += 1
        return frames

    def report(self) -> dict:
        return {"lockstep_turns": self.lockstep, "turn_s": self.turn_s, "lag_s": self.lag_s, "turns": self.turns,
                "pings": self.pings, "queued": len(self._queue), "bad_bytes": self.bad_bytes,
                "foreign_messages": self.foreign, "phase": self.gs.phase, "armed": self.gs.armed,
                "mode": self.gs.mode}


__all__ = ["GcsTurns", "TURN_S", "LAG_S"]
