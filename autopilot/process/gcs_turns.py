"""The ground-station turn scheduler of the autopilot process (package docstring): datagrams
from the ground-station sockets are queued, and the work (handling one, applying an event,
sending a few replies) is done in turns of at most GCS_TURN_BUDGET_S plus one unit, each a
``loop.call_soon`` callback, so the loop polls the HIL socket between two turns; the
station's wall-clock timer and the telemetry taps' batches go the same way.

A mixin of :class:`autopilot.process.shell.AutopilotShell`: its state is set by
:meth:`GcsTurns._init_gcs_turns`; an event is handed to the shell's ``_apply``
(:mod:`autopilot.process.apply_events`)."""

from __future__ import annotations

import math
import sys
import time
from collections import deque
from collections.abc import Sequence

from autopilot import ground_station as gs
from autopilot.process.durations import DurationLog
from sitl.link import endpoints, framing

_clock = time.perf_counter
_thread_time = time.thread_time   # CPU time of this thread: a turn's own cost, without preemption

#: Ground-station work per event-loop turn [s]: units of work (a datagram handled, an event
#: applied, a few datagrams sent) are started until this is spent (measured: one unit takes
#: 10-250 µs here, a parameter list of 56 replies 0.7 ms when sent in one go).
GCS_TURN_BUDGET_S = 100e-6
#: Datagrams sent per unit of ground-station work.
GCS_SEND_CHUNK = 4
#: Ground-station datagrams queued at most: the sockets are not read until the queue is down
#: to a quarter of this, so a flood waits in (and overflows) the kernel's socket buffer.
GCS_BACKLOG = 64
#: Ground-station receive size [bytes]: a whole UDP datagram (a long one is refused whole).
GCS_RECV_SIZE = 65535


def _msg_name(data: bytes) -> str:
    """The message name of a datagram's first MAVLink frame (for the report), or "?"."""
    cls = gs.mav.mavlink_map.get(framing.msgid_of(data))
    return cls.msgname if cls is not None else "?"


class GcsTurns:
    """Ground-station sockets, queue, turns and timer (a mixin of the shell)."""

    def _init_gcs_turns(self, gcs: gs.GroundStation | None, gcs_endpoints: Sequence[endpoints.Endpoint]) -> None:
        self.gcs_turns = DurationLog()   # each ground-station callback (turn or timer), wall time [s]
        self.gcs_turns_cpu = DurationLog()   # ... and its CPU time [s] (wall minus preemption)
        self._gcs_in: deque = deque()    # (link, datagram, address) waiting for a turn
        self._gcs_soon = False           # a turn is scheduled
        self._gcs_paused = False         # the sockets' readers are off (backlog full)
        self._taps_soon = False
        self.gcs_turn_budget_s = GCS_TURN_BUDGET_S   # 0: one unit of work per turn
        self.gcs_unit_max: dict[str, float] = {}      # costliest unit per kind (message, event, send) [s CPU]
        self.gcs_tlog = None     # telemetry.tlog.TlogWriter: the ground-station stream, both directions
        self.gcs = gcs
        self.gcs_endpoints = list(gcs_endpoints)
        self.gcs_socks: list = []        # one non-blocking UDP socket per link (read from loop.add_reader)
        self.gcs_send_errors = 0
        self.gcs_errors = 0
        self._timer = None               # asyncio.TimerHandle of the station's timer
        self._timer_when = math.inf
        self.gcs_ready = False   # every ground-station link has its socket

    def snapshot(self) -> gs.VehicleSnapshot:
        """What the ground stations see now: the core's snapshot on the core's clock (``time.monotonic``)."""
        return self.core.snapshot(time.monotonic())

    def _on_gcs_readable(self, link_id: int) -> None:
        try:
            data, addr = self.gcs_socks[link_id].recvfrom(GCS_RECV_SIZE)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:           # e.g. ICMP port unreachable from an earlier send: nobody listens yet
            self.gcs_send_errors += 1
            return
        self.on_gcs_datagram(link_id, data, addr)

    def on_gcs_datagram(self, link_id: int, data: bytes, addr) -> None:
        """Queue a ground-station datagram for a turn (:meth:`_gcs_turn`); a full queue stops
        reading the sockets until it has drained."""
        self._gcs_in.append((link_id, data, addr))
        if len(self._gcs_in) >= GCS_BACKLOG and not self._gcs_paused:
            self._gcs_paused = True
            for sock in self.gcs_socks:
                self._loop.remove_reader(sock.fileno())
        self._schedule_gcs()

    def _resume_gcs(self) -> None:
        self._gcs_paused = False
        for link_id, sock in enumerate(self.gcs_socks):
            self._loop.add_reader(sock.fileno(), self._on_gcs_readable, link_id)

    def _gcs_datagram(self, link_id: int, data: bytes, addr) -> None:
        drop = None
        try:
            drop = self.gcs.receive_datagram(link_id, data, addr, self._loop.time(), self.snapshot())
        except Exception as exc:  # the core catches per message; this is a last resort
            self.gcs_errors += 1
            print(f"autopilot: GCS receive error (dropped): {exc!r}", file=sys.stderr)
        if self.gcs_tlog is not None:   # before the replies; drops only up to a budget
            if drop is None:
                self.gcs_tlog.write_datagram(data, link=link_id)
            else:
                self.gcs_tlog.write_dropped(data, link=link_id)

    def _on_timer(self) -> None:
        t0 = _clock()
        c0 = _thread_time()
        self._timer = None
        self._timer_when = math.inf
        try:
            self.gcs.handle_timer(self._loop.time(), self.snapshot())
        except Exception as exc:
            self.gcs_errors += 1
            print(f"autopilot: GCS timer error: {exc!r}", file=sys.stderr)
        self._rearm()
        self._schedule_gcs()
        self.gcs_turns.add(_clock() - t0)
        self.gcs_turns_cpu.add(_thread_time() - c0)
        self._note_unit("timer", _thread_time() - c0)

    def _schedule_gcs(self) -> None:
        if not self._gcs_soon:
            self._gcs_soon = True
            self._loop.call_soon(self._gcs_turn)

    def _gcs_turn(self) -> None:
        """One turn of ground-station work: units (an event applied, a few datagrams sent, one
        received datagram handled, in that order of priority) until GCS_TURN_BUDGET_S is
        spent; another turn is scheduled if work is left (the loop polls the HIL socket first)."""
        t0 = _clock()
        c0 = _thread_time()
        self._gcs_soon = False
        gcs = self.gcs
        end = t0 + self.gcs_turn_budget_s
        while True:
            c = _thread_time()
            for line in gcs.pop_log():
                print(line, file=sys.stderr, flush=True)
            if (ev := gcs.next_event()) is not None:
                self._apply(ev)
                what = type(ev).__name__
            elif gcs.has_output():
                for link_id, buf, addr in gcs.datagrams_to_send(GCS_SEND_CHUNK):
                    try:
                        self.gcs_socks[link_id].sendto(buf, addr)
                    except OSError:   # a full send buffer, or an ICMP error of an earlier send
                        self.gcs_send_errors += 1
                    if self.gcs_tlog is not None:
                        self.gcs_tlog.write_datagram(buf, link=link_id)
                what = "send"
            elif self._gcs_in:
                link_id, data, addr = self._gcs_in.popleft()
                self._gcs_datagram(link_id, data, addr)
                what = _msg_name(data)
                if self._gcs_paused and len(self._gcs_in) <= GCS_BACKLOG // 4:
                    self._resume_gcs()
            else:
                break
            self._note_unit(what, _thread_time() - c)
            if _clock() >= end:
                self._schedule_gcs()
                break
        self._rearm()
        self.gcs_turns.add(_clock() - t0)
        self.gcs_turns_cpu.add(_thread_time() - c0)

    def _note_unit(self, what: str, cpu_s: float) -> None:
        """Keep the costliest unit of ground-station work of each kind (CPU time) for the report."""
        if cpu_s > self.gcs_unit_max.get(what, 0.0):
            self.gcs_unit_max[what] = cpu_s

    def _schedule_taps(self) -> None:
        """A telemetry tap has a batch due (``tap.defer``): send it a piece per turn."""
        if not self._taps_soon:
            self._taps_soon = True
            self._loop.call_soon(self._taps_turn)

    def _taps_turn(self) -> None:
        self._taps_soon = False
        more = False
        for tap in self.taps:
            more = tap.send_piece() or more
        if more:
            self._schedule_taps()

    def _rearm(self) -> None:
        """Arm the ground-station timer at ``gcs.get_timer()`` if that is sooner than armed."""
        when = max(self.gcs.get_timer(), self._loop.time())
        if when < self._timer_when:
            if self._timer is not None:
                self._timer.cancel()
            self._timer = self._loop.call_at(when, self._on_timer)
            self._timer_when = when


__all__ = ["GCS_BACKLOG", "GCS_RECV_SIZE", "GCS_SEND_CHUNK", "GCS_TURN_BUDGET_S", "GcsTurns"]
