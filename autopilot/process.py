"""The autopilot process: an asyncio shell around :class:`autopilot.core.AutopilotCore` and
:class:`autopilot.ground_station.GroundStation`.

HIL link: each HIL_STATE is answered with one HIL_ACTUATOR_CONTROLS from the socket's
reader callback (no task switch on the hot path; the callback only also keeps a reference
to the state frame for the ground stations). Lockstep: one datagram per callback (one is in
flight at a time). Real time (``newest_only``): each wake-up drains the socket (at most
HIL_DRAIN_MAX datagrams) and answers only the newest sound HIL_STATE (largest time_usec);
the older ones are counted as ``superseded`` and never answered, so a backlog after a stall
is not answered late, state by state. Datagrams that are not sound states still go through
``core.receive``, in arrival order, so they are counted and logged as in lockstep. Each
answered state is timed from the wake-up to the reply's ``sendto`` (``reply_latency_ms``).

Ground-station links (default: send to 127.0.0.1:14550 for ground stations and
127.0.0.1:14540 for API clients, as PX4 does; one socket per link, read with
``loop.add_reader`` like the HIL socket): their datagrams are queued (at most GCS_BACKLOG:
then the sockets are not read until the queue drains, so a flood waits in the kernel) and
a wall-clock timer (``loop.call_at`` at
``gcs.get_timer()``) runs ``gcs.handle_timer``; the work itself (handling a datagram,
applying what it asks of the autopilot, framing and sending replies, the tlog) is done in
turns of at most GCS_TURN_BUDGET_S plus one unit of work, each a ``loop.call_soon``
callback, so the loop polls the HIL socket between two turns and no ground-station event
holds a HIL reply back for longer than one turn (the report's ``gcs.turn_ms``,
``gcs.turn_cpu_ms`` and the costliest unit of each kind, ``gcs.unit_cpu_max_ms``). What a
ground station asks of the core (parameters, altitude targets) is applied between two
control steps. Telemetry taps (rerun) send a due batch the same way, a few entities per
turn (``tap.defer``). In lockstep the event loop still polls every socket and runs due callbacks
between two HIL datagrams, so heartbeats and streams keep their wall-clock rates however
fast the loop runs.

Before it opens its HIL socket the process compiles or loads every compiled function it can
reach (:func:`warm_up`), and freezes what was allocated so far out of the garbage
collector's reach (``gc.freeze``: a full collection of the ~120 000 objects numba, scipy and
pymavlink leave behind took 40 ms); ``compiled_after_ready`` and ``gc`` in the report say
whether a compile or a collection happened in flight anyway.

With a signing key (:func:`load_signing_key`: ``--signing-key-file`` or
``$SAUCER_SITL_SIGNING_KEY``) the core signs and verifies every ground-station frame; the
shell gives it the offset from the loop's clock to Unix time once, and prints its log
lines (rejected frames, once per burst). The key is never printed, only its fingerprint.

It stops on SIGTERM/SIGINT or after ``idle_exit_s`` without a state once flying, and writes
its time history to ``out_dir/autopilot.parquet``, the ground-station changes with the sim time
after which each applied to ``out_dir/gcs_events.json``, and counters to
``out_dir/autopilot_report.json``.
"""

from __future__ import annotations

import array
import asyncio
import dataclasses
import gc
import json
import math
import os
import signal
import stat
import sys
import time
from collections import deque
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from autopilot import ground_station as gs
from autopilot import signals as sig
from autopilot.controller import ControllerParams
from autopilot.core import AutopilotCore
from sitl.link import endpoints, framing, hil
from sitl.link import signing as sgn
from sitl.link.endpoints import RECV_SIZE, prepare_hil_guard
from sitl.link.hil_link import HilLinkGuard
from sitl.link.ratelimit import BurstLog
from sitl.scenario import Scenario
from sitl.shell import warm_up_exchange
from sitl.simulator import SimulatorCore
from telemetry import rundir

#: PX4's defaults: QGroundControl listens on 14550, MAVSDK / API clients on 14540.
DEFAULT_GCS = ("udpout:127.0.0.1:14550", "udpout:127.0.0.1:14540")
_clock = time.perf_counter
_thread_time = time.thread_time   # CPU time of this thread: a turn's own cost, without preemption


#: Real time: datagrams read per HIL wake-up at most (a flood cannot hold the loop). More
#: than a full socket buffer of HIL frames (~200 at Linux's default 208 KiB): at 64, a
#: backlog after a stall was read 64 a wake-up and every state answered was 64 ms old for
#: over a second (measured, a real-time flight beside two CPU-bound processes), which the
#: law did not survive. Reading one costs ~1 µs.
HIL_DRAIN_MAX = 1024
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


class DurationLog:
    """Durations [s] kept in a preallocated array (one indexed store per sample on the hot
    path; doubled when full); :meth:`summary` gives percentiles in ms."""

    def __init__(self, capacity: int = 1 << 16) -> None:
        self.cap = max(capacity, 16)
        self.buf = array.array("d", bytes(8 * self.cap))
        self.n = 0

    def add(self, dt_s: float) -> None:
        n = self.n
        if n == self.cap:
            self.buf.extend(array.array("d", bytes(8 * n)))
            self.cap *= 2
        self.buf[n] = dt_s
        self.n = n + 1

    def summary(self) -> dict:
        """{"n", "p50", "p99", "p99.9", "max"} [ms] (only "n" when empty)."""
        if not self.n:
            return {"n": 0}
        ms = np.frombuffer(self.buf, np.float64, self.n) * 1e3
        p50, p99, p999 = np.percentile(ms, (50, 99, 99.9))
        return {"n": self.n, "p50": float(p50), "p99": float(p99), "p99.9": float(p999), "max": float(ms.max())}


class GcWatch:
    """Garbage-collector pauses per generation (``gc.callbacks``), for the report."""

    def __init__(self) -> None:
        self.count = [0, 0, 0]
        self.max_s = [0.0, 0.0, 0.0]
        self.total_s = 0.0
        self._t0 = 0.0

    def __call__(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._t0 = _clock()
            return
        dt = _clock() - self._t0
        g = info["generation"]
        self.count[g] += 1
        self.total_s += dt
        if dt > self.max_s[g]:
            self.max_s[g] = dt

    def report(self) -> dict:
        return {"collections": self.count, "max_pause_ms": [round(x * 1e3, 4) for x in self.max_s],
                "total_ms": round(self.total_s * 1e3, 3), "frozen": gc.get_freeze_count()}


class AutopilotShell:
    def __init__(self, core: AutopilotCore, ep: endpoints.Endpoint, idle_exit_s: float = 0.0,
                 taps=(), gcs: gs.GroundStation | None = None,
                 gcs_endpoints: Sequence[endpoints.Endpoint] = (), param_file: Path | None = None,
                 newest_only: bool = False, expected_states: int = 1 << 16,
                 guard: HilLinkGuard | None = None) -> None:
        """``newest_only``: real time, drain the HIL socket and answer the newest state only
        (module docstring); ``expected_states``: room preallocated for reply latencies;
        ``guard``: peer binding and signing of the HIL link (default: unbound until the first
        state answered, unsigned)."""
        self.core = core
        self.guard = guard if guard is not None else HilLinkGuard()
        self.newest_only = newest_only
        self.superseded = 0      # real time: sound states skipped for a newer one of the same wake-up
        self.reply_latency = DurationLog(expected_states + 16)   # wake-up -> reply sendto [s]
        self.gcs_turns = DurationLog()   # each ground-station callback (turn or timer), wall time [s]
        self.gcs_turns_cpu = DurationLog()   # ... and its CPU time [s] (wall minus preemption)
        self._gcs_in: deque = deque()    # (link, datagram, address) waiting for a turn
        self._gcs_soon = False           # a turn is scheduled
        self._gcs_paused = False         # the sockets' readers are off (backlog full)
        self._taps_soon = False
        self.gcs_turn_budget_s = GCS_TURN_BUDGET_S   # 0: one unit of work per turn
        self.gcs_unit_max: dict[str, float] = {}      # costliest unit per kind (message, event, send) [s CPU]
        self.taps = list(taps)   # telemetry observers: tap.on_step(core) after each reply; tap.close()
        self.burst = BurstLog("autopilot")   # at most one log line per drop kind per second
        self.tx_burst = BurstLog("autopilot", what="frame not sent")
        self.hil_peer = None
        self.gcs_tlog = None     # telemetry.tlog.TlogWriter: the ground-station stream, both directions
        self.journal = None      # telemetry.journal.JournalWriter: every call into the core (replay)
        self.ep = ep
        self.idle_exit_s = idle_exit_s
        self.errors = 0
        self.last_state_wall = 0.0
        self.stop: asyncio.Event | None = None
        self.gcs = gcs
        self.gcs_endpoints = list(gcs_endpoints)
        self.param_file = param_file
        self.gcs_socks: list = []        # one non-blocking UDP socket per link (read from loop.add_reader)
        self.gcs_send_errors = 0
        self.gcs_errors = 0
        self.events: list[dict] = []     # applied ground-station changes (gcs_events.json)
        self._timer: asyncio.TimerHandle | None = None
        self._timer_when = math.inf
        self._loop: asyncio.AbstractEventLoop | None = None
        self.gcs_ready = False   # every ground-station link has its socket
        self.progress_us = 10_000_000     # a progress line every 10 s of sim time, as the simulator
        self.next_progress_us = self.progress_us
        self.hil_sock = None     # the HIL socket (non-blocking; read from loop.add_reader)
        self.stream = ep.mode == "serial"   # a byte stream: frames come through a parser
        self.hil_hung_up = False         # the serial device went away
        self.hil_send_errors = 0
        self.core_s = 0.0        # wall time spent in core.receive for HIL datagrams [s]

    def progress_line(self) -> None:
        """``autopilot t=… s  h_d=… m  err=… m``: err is the autopilot's own view of the
        tracking error, ĥ − h_d (estimate minus reference); the launcher's bar shows it."""
        core = self.core
        self.next_progress_us = (core.last_time_usec // self.progress_us + 1) * self.progress_us
        row = core.rows[-1]
        print(f"autopilot t={core.last_time_usec * 1e-6:7.1f} s  h_d={row[sig.H_D]:8.3f} m  "
              f"err={row[sig.H_EST] - row[sig.H_D]:+.4f} m", file=sys.stderr, flush=True)

    def hil_drop_line(self, line: str) -> None:
        """Log a HIL-link drop line (once per burst) and tell the ground stations."""
        print(line, file=sys.stderr, flush=True)
        if self.gcs is not None and self.gcs_ready:
            self.gcs.notify(gs.mav.MAV_SEVERITY_WARNING, "HIL link: " + line.removeprefix("autopilot: "))
            self._schedule_gcs()

    # -- HIL link ------------------------------------------------------------------------------
    def on_hil_readable(self) -> None:
        """Lockstep: answer one HIL datagram (the loop calls again while more wait). Real
        time: :meth:`_drain_hil`.

        A plain ``recvfrom`` from ``loop.add_reader`` rather than a DatagramProtocol: the
        transport machinery around each datagram was a measurable share of a lockstep step
        (sitl/flight/bench.py). No task switch on the hot path.
        """
        if self.newest_only:
            self._drain_hil()
            return
        t_wake = _clock()
        while True:
            try:
                data, addr = self.hil_sock.recvfrom(RECV_SIZE)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionError as exc:   # a serial device gone (cable pulled, pty closed)
                self._hang_up(exc)
                return
            except OSError:           # e.g. ICMP port unreachable from an earlier send
                self.hil_send_errors += 1
                return
            now = time.monotonic()
            data = self.guard.accept(data, addr, now)   # peer and signature, before the core
            if data is None:
                self._guard_drop(now)
            else:
                self._answer(data, addr, now, t_wake)
            # UDP: one datagram per call (the loop calls again while more wait); a serial
            # read may have brought several frames, and the loop only calls on new bytes
            if not (self.stream and self.hil_sock.pending):
                return

    def _guard_drop(self, now: float) -> None:
        if line := self.burst.note(self.guard.last_drop.value, now):
            self.hil_drop_line(line)

    def _hang_up(self, exc: Exception) -> None:
        """The serial device went away (nothing can reach the plant any more): stop reading
        it and end the process, with its report."""
        self._loop.remove_reader(self.hil_sock.fileno())
        self.hil_hung_up = True
        print(f"autopilot: {exc}; stopping", file=sys.stderr, flush=True)
        if self.stop is not None:
            self.stop.set()

    def _drain_hil(self) -> None:
        """Read what waits (at most HIL_DRAIN_MAX datagrams) and answer the newest sound state.

        The time is peeked with the core's own compiled decode (:func:`sitl.hil.decode_state`;
        in sensors mode :func:`sitl.hil.decode_sensor_frame`, where the state is a HIL_SENSOR
        sample without the reset bit); only the newest sound state reaches ``core.receive``
        (so a superseded state never steps the law and is never answered late: the core steps
        over the gap to the newest), while every datagram that is not a sound state does, in
        arrival order, to be counted as a drop (or ignored, a heartbeat; a HIL_GPS fix is
        fused), as in lockstep."""
        t_wake = _clock()
        now = time.monotonic()
        sock = self.hil_sock
        core = self.core
        guard = self.guard
        best = best_addr = None
        best_t = 0
        for _ in range(HIL_DRAIN_MAX):
            try:
                data, addr = sock.recvfrom(RECV_SIZE)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionError as exc:   # a serial device gone
                self._hang_up(exc)
                break
            except OSError:       # e.g. ICMP port unreachable from an earlier send
                self.hil_send_errors += 1
                continue
            data = guard.accept(data, addr, now)
            if data is None:
                self._guard_drop(now)
                continue
            if core.sensors:     # a HIL_SENSOR is the sample; a fix or a reset goes in order
                code, msgid, t_us, v = hil.decode_sensor_frame(data, core.sim_sysid, core.sim_compid)
                if code == hil.OK and (msgid != hil.HIL_SENSOR.msgid
                                       or int(v[hil.IMU_FIELDS]) & hil.UPDATED_RESET):
                    code = -1
            else:
                code, t_us, _ = hil.decode_state(data, core.sim_sysid, core.sim_compid)
            if code != hil.OK:
                self._answer(data, addr, now, t_wake, state=False)
                continue
            if best is not None:
                self.superseded += 1
                if t_us <= best_t:
                    continue
            best, best_addr, best_t = data, addr, t_us
        if best is not None:
            self._answer(best, best_addr, now, t_wake)

    def _answer(self, data: bytes, addr, now: float, t_wake: float, state: bool = True) -> None:
        """``core.receive`` one datagram; send the reply, or log the drop (once per burst).
        ``state`` False: ``data`` is known not to be a sound HIL_STATE (a reply to it, if the
        core has one, is sent but is not a control step)."""
        t0 = _clock()
        try:
            reply = self.core.receive(data, now)   # `now` arms the stale-stream timer
        except Exception as exc:  # never let a bad datagram kill the loop
            self.errors += 1
            print(f"autopilot: receive path error (dropped): {exc!r}", file=sys.stderr)
            if self.journal is not None:   # the replay raises at the same call
                self.journal.receive(now, data, None)
            return
        self.core_s += _clock() - t0
        journal = self.journal   # written after the reply's sendto: not in reply_latency
        if reply is None:
            if journal is not None:
                journal.receive(now, data, None)
            kind = self.core.last_drop
            if kind is not None and (line := self.burst.note(kind.value, now)):
                self.hil_drop_line(line)
            return
        if not state:
            if reply:
                self._send_hil(reply, addr)
            if journal is not None:
                journal.receive(now, data, reply)
            return
        if reply:  # a reply to a new or repeated state
            self.last_state_wall = now
            self.hil_peer = addr
            if self.guard.handshake(addr):   # standalone: the first state answered binds its sender
                print(f"autopilot: HIL peer {addr[0]}:{addr[1]} bound (first state answered); datagrams "
                      f"from any other address are dropped as wrong_peer", file=sys.stderr, flush=True)
            self._send_hil(reply, addr)
            self.reply_latency.add(_clock() - t_wake)
            if journal is not None:
                journal.receive(now, data, reply)
            if not self.core.lockstep:             # TIMESYNC requests (after the reply)
                for frame in self.core.datagrams_to_send():
                    self._send_hil(frame, addr)
                    if journal is not None:
                        journal.sent(frame)
            for tap in self.taps:
                tap.on_step(self.core)
            if self.core.last_time_usec >= self.next_progress_us:
                self.progress_line()

    def _send_hil(self, frame: bytes, addr) -> None:
        try:
            self.hil_sock.sendto(self.guard.seal(frame, time.monotonic()), addr)
        except OSError:           # full send buffer: the simulator re-sends its state
            self.hil_send_errors += 1
            if self.stream and (line := self.tx_burst.note("serial line saturated", time.monotonic())):
                self.hil_drop_line(line)

    # -- ground-station glue ---------------------------------------------------------------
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

    def _apply(self, ev) -> None:
        """Hand a ground-station request to the core (we are between two control steps)."""
        core = self.core
        entry = {"after_time_us": core.last_time_usec, "wall_s": round(time.monotonic(), 6)}
        if isinstance(ev, gs.ParamsChanged):
            core.set_params(ev.params)
            self.events.append(entry | {"event": "param", "name": ev.name, "value": ev.value})
            if self.journal is not None:
                self.journal.params(entry["wall_s"], rundir.jsonable(ev.params))
        elif isinstance(ev, gs.AltitudeTarget):
            core.h_cmd_override = ev.alt_m
            if self.journal is not None:
                self.journal.altitude(entry["wall_s"], ev.alt_m)
            self.events.append(entry | {"event": "altitude", "alt_m": ev.alt_m, "source": ev.source})
        elif isinstance(ev, gs.StoreParams):
            try:
                self.param_file.write_text(ev.text)
                self.gcs.notify(gs.mav.MAV_SEVERITY_INFO, f"params saved to {self.param_file.name}")
            except OSError as exc:
                self.gcs.notify(gs.mav.MAV_SEVERITY_ERROR, f"param save failed: {exc.strerror}")
        elif isinstance(ev, gs.LoadParams):
            try:
                text = self.param_file.read_text()
            except OSError as exc:
                self.gcs.notify(gs.mav.MAV_SEVERITY_ERROR, f"param load failed: {exc.strerror}")
            else:
                self.gcs.load_param_text(text)

    # -- run -----------------------------------------------------------------------------------
    async def run(self) -> None:
        self.stop = asyncio.Event()
        loop = self._loop = asyncio.get_running_loop()
        for sig_ in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig_, self.stop.set)
        for tap in self.taps:       # rerun batches: a piece per event-loop turn, not all in a HIL callback
            if hasattr(tap, "defer"):
                tap.defer = self._schedule_taps
        prepare_hil_guard(self.guard, self.ep)   # signing's Unix clock; a serial device's one peer
        if self.hil_sock is None:     # a serial device is opened before the warm-up (fails fast)
            self.hil_sock = endpoints.open_link(self.ep)
        loop.add_reader(self.hil_sock.fileno(), self.on_hil_readable)
        local = self.hil_sock.getsockname()
        where, exposure = endpoints.describe(self.ep, self.hil_sock)
        g = self.guard
        print(f"autopilot: HIL link {self.ep} on {where} ({exposure}), "
              f"controller {self.core.params.kind.name.lower()}, period {self.core.period_us} µs; peer "
              f"{f'{g.peer[0]}:{g.peer[1]}' if g.peer else 'bound by the first state answered'}, "
              f"{f'signed (key {g.signing.fingerprint})' if g.signing else 'unsigned'}",
              file=sys.stderr, flush=True)
        warnings = [None if self.stream else endpoints.warning("autopilot", f"HIL link {self.ep}", local[0])]
        if self.gcs is not None:
            names = []
            if self.gcs.signing is not None:   # the core's clock is the loop's; signing needs Unix time
                self.gcs.signing.unix_offset_s = time.time() - loop.time()
            for ep in self.gcs_endpoints:
                self.gcs.add_link(str(ep), (ep.host, ep.port) if ep.mode == "out" else None)
                sock = endpoints.udp_socket(ep)
                self.gcs_socks.append(sock)
                host, lport = sock.getsockname()[:2]
                names.append(f"{ep} on {host}:{lport} ({endpoints.exposure(host)})")
                warnings.append(endpoints.warning("autopilot", f"ground-station link {ep}", host))
            self._resume_gcs()
            print("autopilot: ground-station links " + ", ".join(names), file=sys.stderr, flush=True)
            self.gcs_ready = True
            self._rearm()
        for line in filter(None, warnings):
            print(line, file=sys.stderr, flush=True)
        try:
            while not self.stop.is_set():
                try:
                    await asyncio.wait_for(self.stop.wait(), timeout=0.25)
                except asyncio.TimeoutError:
                    pass
                now = time.monotonic()
                trim = self.core.handle_timer(now)       # stale-stream failsafe (wall clock)
                if self.journal is not None:
                    self.journal.timer(now, trim)
                if trim is not None and self.hil_peer is not None:
                    self._send_hil(trim, self.hil_peer)
                for line in self.core.pop_events():
                    print(f"autopilot: {line}", file=sys.stderr, flush=True)
                for line in self.burst.flush(now) + self.tx_burst.flush(now):
                    self.hil_drop_line(line)
                if (self.idle_exit_s > 0 and self.last_state_wall > 0
                        and time.monotonic() - self.last_state_wall > self.idle_exit_s):
                    print(f"autopilot: no HIL_STATE for {self.idle_exit_s} s; stopping", file=sys.stderr)
                    break
        finally:
            if self._timer is not None:
                self._timer.cancel()
            loop.remove_reader(self.hil_sock.fileno())
            self.hil_sock.close()
            for sock in self.gcs_socks:
                if not self._gcs_paused:
                    loop.remove_reader(sock.fileno())
                sock.close()


def _client_messages(mav) -> list:
    """What ground stations send a vehicle (MAVSDK, MAVProxy, QGC): every handler once, and a
    refusal of each kind, for :func:`warm_up`."""
    cl, rm, si = mav.MAVLink_command_long_message, mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_SET_MESSAGE_INTERVAL
    msgs = [mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3),
            mav.MAVLink_param_request_list_message(1, 1),
            mav.MAVLink_param_request_read_message(1, 1, b"BS_K1", -1),
            mav.MAVLink_param_request_read_message(1, 1, b"", 3),
            mav.MAVLink_param_set_message(1, 1, b"BS_K3", 8.5, mav.MAV_PARAM_TYPE_REAL32),
            mav.MAVLink_param_set_message(1, 1, b"BS_K3", 500.0, mav.MAV_PARAM_TYPE_REAL32),
            mav.MAVLink_param_set_message(1, 1, b"NO_SUCH", 1.0, mav.MAV_PARAM_TYPE_REAL32),
            cl(1, 1, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 0, 1, 0, 0, 0, 0, 0, 0),
            cl(1, 1, mav.MAV_CMD_GET_HOME_POSITION, 0, 0, 0, 0, 0, 0, 0, 0),
            cl(1, 1, mav.MAV_CMD_GET_MESSAGE_INTERVAL, 0, mav.MAVLINK_MSG_ID_ATTITUDE, 0, 0, 0, 0, 0, 0),
            cl(1, 1, mav.MAV_CMD_DO_CHANGE_ALTITUDE, 0, 355.0, mav.MAV_FRAME_GLOBAL, 0, 0, 0, 0, 0),
            cl(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 0, 0, 0, 0, 0, 0),
            cl(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0),
            cl(1, 1, mav.MAV_CMD_PREFLIGHT_STORAGE, 0, 1, 0, 0, 0, 0, 0, 0),
            cl(1, 1, mav.MAV_CMD_NAV_LOITER_UNLIM, 0, 0, 0, 0, 0, 0, 0, 0),
            cl(1, 1, rm, 0, math.nan, 0, 0, 0, 0, 0, 0),
            mav.MAVLink_command_int_message(1, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mav.MAV_CMD_DO_REPOSITION,
                                            0, 0, -1, 0, 0, 0, 473977420, 85455940, 360.0),
            mav.MAVLink_set_position_target_global_int_message(0, 1, 1, mav.MAV_FRAME_GLOBAL_INT, 0xFF8, 0, 0,
                                                               365.0, 0, 0, 0, 0, 0, 0, 0, 0),
            mav.MAVLink_mission_count_message(1, 1, 1, mav.MAV_MISSION_TYPE_MISSION),
            mav.MAVLink_mission_item_int_message(1, 1, 0, mav.MAV_FRAME_GLOBAL_INT, mav.MAV_CMD_NAV_WAYPOINT, 0, 1,
                                                 0, 2, 0, 0, 473977420, 85455940, 360.0, 0),
            mav.MAVLink_mission_request_list_message(1, 1, mav.MAV_MISSION_TYPE_MISSION),
            mav.MAVLink_mission_request_list_message(1, 1, mav.MAV_MISSION_TYPE_FENCE),
            mav.MAVLink_mission_request_int_message(1, 1, 0, mav.MAV_MISSION_TYPE_MISSION),
            mav.MAVLink_mission_request_message(1, 1, 0, mav.MAV_MISSION_TYPE_MISSION),
            cl(1, 1, mav.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0),
            mav.MAVLink_mission_set_current_message(1, 1, 0),
            mav.MAVLink_mission_item_message(1, 1, 0, mav.MAV_FRAME_GLOBAL, mav.MAV_CMD_NAV_WAYPOINT, 2, 1,
                                             0, 0, 0, 0, 47.4, 8.5, 358.0, 0),
            mav.MAVLink_mission_clear_all_message(1, 1, mav.MAV_MISSION_TYPE_MISSION),
            mav.MAVLink_timesync_message(0, 123),
            mav.MAVLink_file_transfer_protocol_message(0, 1, 1, [0] * 251),
            mav.MAVLink_setup_signing_message(1, 1, [0] * 32, 0),
            cl(1, 1, mav.MAV_CMD_PREFLIGHT_STORAGE, 0, 2, 0, 0, 0, 0, 0, 0)]
    for msgid in gs.STREAM_DEFAULT_HZ:   # every stream on request, and at 50 Hz
        msgs += [cl(1, 1, rm, 0, msgid, 0, 0, 0, 0, 0, 0), cl(1, 1, si, 0, msgid, 20_000, 0, 0, 0, 0, 0)]
    msgs.append(cl(1, 1, rm, 0, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0))
    return msgs


def _warm_up_sensors(sc: Scenario, params: ControllerParams) -> None:
    """The sensors-mode paths of the core (INS step, GPS fusion, the reset bit, a gap) on
    made-up level-flight readings."""
    imu = np.zeros(hil.N_IMU)
    imu[hil.IMU_AZ] = -sc.nominal.g_m_s2
    imu[hil.IMU_ALT_M] = sc.h0_m
    imu[hil.IMU_P_ABS_PA] = 1e5
    gps = np.zeros(hil.N_GPS)
    gps[hil.GPS_ALT_M] = sc.h0_m
    gps[hil.GPS_VN] = sc.nominal.V_m_s
    gps[hil.GPS_FIX] = hil.GPS_FIX_3D
    ids = (hil.SIM_SYSID, hil.SIM_COMPID)
    for lockstep in (True, False):
        core = AutopilotCore(params, sc, lockstep=lockstep, protocol=hil.Protocol.SENSORS)
        for k in (0, 1, 2, 2 + int(core.reinit_gap_us / core.period_us) + 2):
            imu[hil.IMU_FIELDS] = hil.UPDATED_ALL | (hil.UPDATED_RESET if k == 2 else 0)
            t_us = k * core.period_us
            core.receive(hil.encode_hil_gps(t_us, gps, 0, *ids), 0.0)
            core.receive(hil.encode_hil_sensor(t_us, imu, 0, *ids), 0.0)
        core.snapshot(0.0)


def warm_up(sc: Scenario, params: ControllerParams, config: gs.GcsConfig | None = None,
            signing: bool = False) -> None:
    """Compile or load from the cache every compiled function the process can reach, on
    throwaway objects, before the HIL socket opens: both cores' step paths
    (:func:`sitl.shell.warm_up_exchange` with this side's core as the peer), the failsafe
    (stale-stream trim frame, re-initialisation after a gap and the fade back:
    ``encode_hil_actuator_controls``), and the ground-station
    link (snapshots, framing, every handler and stream, refused datagrams, signing if
    ``signing``). A first call of these in flight took up to 0.6 s (a compile) or 12 ms (a
    cache load), measured. Then collects and freezes the garbage collector's generations."""
    warm_up_exchange(sc, AutopilotCore(ControllerParams(), sc).receive,
                     AutopilotCore(ControllerParams(), sc, lockstep=False).receive)
    # real time over a delayed link: TIMESYNC both ways, the predictor and the reference lead
    # (three periods, whatever the rate: a delay under one period predicts nothing, and at
    # 80 Hz a 3 ms one left the lead to compile in flight, a 0.4 s stall measured at start)
    delayed = dataclasses.replace(params, link=params.link.replace(delay_ms=min(3.0 * sc.period_us * 1e-3, 400.0)))
    core, sim = AutopilotCore(delayed, sc, lockstep=False), SimulatorCore(sc, lockstep=False)
    for i in range(3):
        sim.receive(core.receive(sim.state_frame(), 0.2 * i))
        for request in core.datagrams_to_send():
            sim.receive(request, 1000 * i)
        for answer in sim.datagrams_to_send():
            core.receive(answer, 0.2 * i + 1e-3)
        sim.advance_holding()
    mav = gs.mav
    core = AutopilotCore(params, sc, lockstep=False)
    sim = SimulatorCore(sc, lockstep=False)
    frame = b""
    for _ in range(3):
        frame = sim.state_frame()
        sim.receive(core.receive(frame, 0.0))
        sim.advance_holding()
    core.handle_timer(10.0)                                # stale: trim frame
    for _ in range(int(core.reinit_gap_us / core.period_us) + 2):
        sim.advance_holding()                              # a gap: re-initialise, fade back
    for _ in range(2):
        frame = sim.state_frame()
        sim.receive(core.receive(frame, 10.0))
        sim.advance_holding()
    core.set_params(params.with_parameter("BS_K3", 8.5))
    _warm_up_sensors(sc, params)
    if config is None:
        return _freeze()
    sg = sgn.Signing(os.urandom(sgn.KEY_LEN), unix_offset_s=time.time()) if signing else None
    station = gs.GroundStation(params, config, signing=sg)
    client = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    if sg is not None:
        sg.setup_encoder(client, 0)        # a client with the same (throwaway) key
        sg.stamp(client, 0.0)
    peer = ("127.0.0.1", 9)
    station.add_link("warm-up", peer)
    snap = core.snapshot(10.0)
    now = 0.0
    datagrams = [bytes(m.pack(client)) for m in _client_messages(mav)]
    if sg is not None:
        datagrams.append(bytes(_client_messages(mav)[0].pack(mav.MAVLink(None, 255, 191))))   # unsigned: rejected
    datagrams += [datagrams[0][:5], datagrams[0][:-1] + b"\0", b"\xfe\x09" + bytes(15)]   # refused: drops
    for data in datagrams:
        now += 0.01
        station.receive_datagram(0, data, peer, now, snap)
        while (ev := station.next_event()) is not None:
            if isinstance(ev, gs.ParamsChanged):
                core.set_params(ev.params)
        station.pop_log()
        station.datagrams_to_send()
    for _ in range(3):
        now += 1.0
        station.handle_timer(now, core.snapshot(10.0))
        station.datagrams_to_send()
    station.load_param_text(gs.format_param_file(params.with_parameter("BS_K3", 8.5), params))
    station.report()
    _freeze()


def _freeze() -> None:
    """Collect once, then move every object alive into the permanent generation (gc.freeze):
    later collections only look at what the flight allocates."""
    gc.collect()
    gc.freeze()


def numba_overloads() -> dict[str, int]:
    """Compiled signatures loaded per numba function of this project's modules (a count that
    grows when a function is compiled or loaded from the cache)."""
    from numba.core.dispatcher import Dispatcher

    out = {}
    for name, mod in list(sys.modules.items()):
        if mod is None or name.split(".")[0] not in ("sitl", "autopilot", "telemetry", "scripts"):
            continue
        for v in vars(mod).values():
            if isinstance(v, Dispatcher):
                out[f"{v.py_func.__module__}.{v.py_func.__qualname__}"] = len(v.overloads)
    return out


def load_signing_key(path: str | None, environ: Mapping[str, str] = os.environ) -> tuple[bytes, str] | None:
    """(key, source) from a key file or ``$SAUCER_SITL_SIGNING_KEY`` (one line: 64 hex digits or a
    passphrase, see :mod:`sitl.signing`), None when neither is given. Raises SigningKeyError
    saying what to fix; never puts the key in a message."""
    env = environ.get(sgn.KEY_ENV)
    if path is not None and env is not None:
        raise sgn.SigningKeyError(f"both --signing-key-file and ${sgn.KEY_ENV} are set: use one of them")
    if env is not None:
        return sgn.parse_key(env, f"${sgn.KEY_ENV}"), f"${sgn.KEY_ENV}"
    if path is None:
        return None
    return read_key_file(path, "--signing-key-file"), f"file {path}"


def read_key_file(path: str, option: str) -> bytes:
    """The 32-byte key in the file ``path`` given as ``option`` (the formats of
    :func:`sitl.signing.parse_key`); warns when others may read it. Raises
    SigningKeyError saying what to fix; never puts the key in a message."""
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode):
            raise sgn.SigningKeyError(f"signing key file {path} is not a regular file")
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        if sgn.looks_like_key(path):   # the key itself given as the path: do not echo it
            raise sgn.SigningKeyError(f"{option} takes the path of a file holding the key, not the key "
                                      "(never put the key on the command line)") from None
        raise sgn.SigningKeyError(f"signing key file {path}: {exc.strerror}; give a readable file holding "
                                  "64 hex digits or a passphrase") from None
    except UnicodeDecodeError:
        raise sgn.SigningKeyError(f"signing key file {path} is not UTF-8 text: write the key as 64 hex "
                                  "digits or a passphrase") from None
    key = sgn.parse_key(text, f"signing key file {path}")
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        print(f"warning: signing key file {path} is readable by others (chmod 600 it)", file=sys.stderr)
    return key


def read_key_fd(fd: int) -> bytes:
    """The HIL link's key from an inherited pipe (the launcher's hand-off: the key is on no
    command line, in no environment and in no file); reads to end of file and closes ``fd``."""
    chunks = []
    try:
        while chunk := os.read(fd, 4096):
            chunks.append(chunk)
    except OSError as exc:
        raise sgn.SigningKeyError(f"--hil-key-fd {fd}: {exc.strerror} (a pipe the launcher passes)") from None
    finally:
        try:
            os.close(fd)
        except OSError:
            pass
    try:
        return sgn.parse_key(b"".join(chunks).decode("ascii"), f"--hil-key-fd {fd}")
    except UnicodeDecodeError:
        raise sgn.SigningKeyError(f"--hil-key-fd {fd} did not carry a key in hex") from None


def run_autopilot(params: ControllerParams, sc: Scenario, hil_spec: str, *, out_dir: str | None = None,
                  idle_exit_s: float = 0.0, sysid: int = hil.AUTOPILOT_SYSID,
                  sim_sysid: int = hil.SIM_SYSID, lockstep: bool = True, taps_factory=None,
                  gcs: Sequence[str] | None = DEFAULT_GCS, gcs_alt_min_m: float = gs.ALT_MIN_M,
                  gcs_alt_max_m: float = gs.ALT_MAX_M, gcs_link_timeout_s: float = 5.0,
                  param_file: str | None = None, allow_remote: bool = False,
                  signing_key: tuple[bytes, str] | None = None, hil_peer: tuple[str, int] | None = None,
                  hil_key: bytes | None = None, protocol: hil.Protocol | str = hil.Protocol.STATE) -> int:
    """Run the autopilot process until stopped; returns the exit status.

    ``protocol``: what the HIL link carries (sensors: HIL_SENSOR answered through the INS,
    HIL_GPS taken unanswered; :class:`autopilot.core.AutopilotCore`).
    ``taps_factory(core)`` returns telemetry taps (see :mod:`telemetry.rerun_stream`).
    ``gcs``: ground-station connection strings (udpout: send to a client, udpin: wait for
    one); empty or None for none. ``param_file``: loaded at start if it exists, written on
    MAV_CMD_PREFLIGHT_STORAGE (without it: written to ``out_dir/params.parm``, never loaded).
    ``allow_remote``: permit sockets that are not on loopback (:mod:`sitl.endpoints`).
    ``signing_key``: (key, where it came from) of :func:`load_signing_key` to sign and require
    signatures on every ground-station link. ``hil_peer``: the only (host, port) states are
    taken from (None: the first whose state is answered); ``hil_key``: sign and require
    signatures on the HIL link (:mod:`sitl.hil_link`).
    """
    ep = endpoints.parse(hil_spec)
    gcs_eps = [endpoints.parse(s) for s in (gcs or ())]
    endpoints.check_endpoint("autopilot: HIL link", ep, allow_remote)
    link = endpoints.open_link(ep) if ep.mode == "serial" else None   # a wrong device: exit 2 now
    for g in gcs_eps:
        endpoints.check_endpoint("autopilot: ground-station link", g, allow_remote)
    endpoints.install_event_loop_policy()
    defaults = params
    pfile = Path(param_file) if param_file else (Path(out_dir) / "params.parm" if out_dir else None)
    if pfile is not None and param_file and pfile.exists():
        params = gs.apply_param_file(params, pfile.read_text())
        print(f"autopilot: parameters from {pfile}", file=sys.stderr)
    station = None
    if gcs_eps:
        geo = sc.geodesy
        config = gs.GcsConfig(sysid=sysid, alt_min_m=gcs_alt_min_m, alt_max_m=gcs_alt_max_m,
                              link_timeout_s=gcs_link_timeout_s, lat0_deg=geo.lat0_deg, lon0_deg=geo.lon0_deg,
                              storage=pfile is not None)
        signing = sgn.Signing(signing_key[0]) if signing_key else None
        station = gs.GroundStation(params, config, defaults=defaults, signing=signing)
        if signing is not None:
            print(f"autopilot: MAVLink 2 signing required on every ground-station link "
                  f"(key {signing.fingerprint} from {signing_key[1]})", file=sys.stderr, flush=True)
    core = AutopilotCore(params, sc, sysid=sysid, sim_sysid=sim_sysid, lockstep=lockstep, protocol=protocol)
    taps = taps_factory(core) if taps_factory else []
    guard = HilLinkGuard(None if hil_peer is None else endpoints.resolve(*hil_peer),
                         sgn.Signing(hil_key) if hil_key is not None else None, link_id=hil.AUTOPILOT_COMPID)
    shell = AutopilotShell(core, ep, idle_exit_s, taps, gcs=station, gcs_endpoints=gcs_eps, param_file=pfile,
                           newest_only=not lockstep, expected_states=sc.steps, guard=guard)
    shell.hil_sock = link
    if out_dir and station is not None:
        from telemetry.tlog import TlogWriter

        Path(out_dir).mkdir(parents=True, exist_ok=True)
        # 64 KiB buffer: each flush (in a ground-station turn) is a short write
        shell.gcs_tlog = TlogWriter(Path(out_dir) / "gcs.tlog", buffering=1 << 16)
    if out_dir:   # every call into the core, for saucer-sitl replay (telemetry.journal)
        from telemetry import journal

        shell.journal = journal.JournalWriter(
            Path(out_dir) / journal.FILENAME, {"scenario": rundir.jsonable(sc), "params": rundir.jsonable(params),
                                               "core": rundir.jsonable(core.options), "clock": "time.monotonic"},
            buffering=1 << 16)   # 64 KiB: each flush (after a reply) is a short write
    t_warm = _clock()
    warm_up(sc, params, station.config if station is not None else None, signing=station is not None
            and station.signing is not None)
    ready = numba_overloads()
    gc_watch = GcWatch()
    gc.callbacks.append(gc_watch)
    print(f"autopilot: warmed up in {_clock() - t_warm:.2f} s ({sum(ready.values())} compiled signatures "
          f"loaded, {gc.get_freeze_count()} objects frozen)", file=sys.stderr, flush=True)
    try:
        asyncio.run(shell.run())
    finally:
        gc.callbacks.remove(gc_watch)
    late = sorted(k for k, n in numba_overloads().items() if n > ready.get(k, 0))
    if shell.gcs_tlog is not None:
        shell.gcs_tlog.close()
    if shell.journal is not None:
        shell.journal.close()
    for tap in taps:
        tap.close()
    if out_dir:
        d = Path(out_dir)
        d.mkdir(parents=True, exist_ok=True)
        rundir.write_autopilot(d, core.history(), core.times_us)
        report = {"steps": len(core.rows),
                  "rejected": {k.value: v for k, v in core.rejected.items()} | shell.guard.counts(),
                  "hil_link": shell.guard.report(),
                  "errors": shell.errors,
                  "hil_send_errors": shell.hil_send_errors, "core_seconds": shell.core_s,
                  "superseded": shell.superseded, "reply_latency_ms": shell.reply_latency.summary(),
                  "compiled_after_ready": late, "gc": gc_watch.report(),
                  "failsafe": core.failsafe_report(), "link": core.link_report()}
        if shell.stream and shell.hil_sock is not None:
            report["serial"] = shell.hil_sock.report()
        if shell.journal is not None:
            report["journal"] = {"file": shell.journal.path.name, "records": shell.journal.records}
        if taps:   # rerun taps: longest uninterrupted send (a piece of a batch) in max_batch_seconds
            report["taps"] = [tap.stats() for tap in taps if hasattr(tap, "stats")]
        if station is not None:
            report["gcs"] = station.report() | {"send_errors": shell.gcs_send_errors, "errors": shell.gcs_errors,
                                                "turn_ms": shell.gcs_turns.summary(),
                                                "turn_cpu_ms": shell.gcs_turns_cpu.summary(),
                                                "unit_cpu_max_ms": {k: round(v * 1e3, 4) for k, v in
                                                                    sorted(shell.gcs_unit_max.items())}}
            if shell.gcs_tlog is not None:
                report["gcs"]["tlog"] = shell.gcs_tlog.stats()
            (d / "gcs_events.json").write_text(json.dumps(shell.events, indent=2) + "\n")
        (d / "autopilot_report.json").write_text(json.dumps(report, indent=2) + "\n")
    lat = shell.reply_latency.summary()
    print(f"autopilot: answered {len(core.rows)} states" + (
        f" ({shell.superseded} superseded), reply latency p50 {lat['p50']:.3f} / p99 {lat['p99']:.3f} / "
        f"p99.9 {lat['p99.9']:.3f} / max {lat['max']:.3f} ms" if lat["n"] else ""), file=sys.stderr, flush=True)
    if late:
        print(f"autopilot: warning: compiled after start-up: {', '.join(late)}", file=sys.stderr, flush=True)
    return 0
