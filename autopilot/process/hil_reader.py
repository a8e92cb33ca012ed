"""The HIL reader of the autopilot process: the socket (or serial device) to the simulator,
read from ``loop.add_reader``, fed to :meth:`autopilot.core.AutopilotCore.receive`, its replies
sent back (package docstring: lockstep answers each datagram, real time the newest sound
state of a wake-up).

A mixin of :class:`autopilot.process.shell.AutopilotShell`: its state is set by
:meth:`HilReader._init_hil_reader`; it calls the shell's ground-station glue only to tell
the ground stations about drops (:meth:`hil_drop_line`)."""

from __future__ import annotations

import asyncio
import functools
import math
import os
import signal
import sys
import time

import numpy as np

try:
    from resource import RUSAGE_THREAD, getrusage
except ImportError:   # not Linux: no per-thread context switches in slow_replies
    RUSAGE_THREAD = getrusage = None

from autopilot import ground_station as gs
from autopilot import signals as sig
from autopilot.process.durations import DurationLog
from sitl.link import endpoints
from sitl.link.endpoints import RECV_SIZE
from sitl.link.hil_link import HilLinkGuard
from sitl.link.ratelimit import BurstLog
from sitl.link.wait import Spinner, Wait

_clock = time.perf_counter
_thread_time = time.thread_time

#: Real time: a reply slower than this (wake-up -> sendto) [s] is kept in the report's
#: ``slow_replies`` with the CPU time the process spent on it, so that the rest (wall minus
#: CPU) reads as the time the OS kept it off the CPU.
SLOW_REPLY_S = 0.5e-3

#: Real time: datagrams read per HIL wake-up at most (a flood cannot hold the loop). More
#: than a full socket buffer of HIL frames (~200 at Linux's default 208 KiB): at 64, a
#: backlog after a stall was read 64 a wake-up and every state answered was 64 ms old for
#: over a second (measured, a real-time flight beside two CPU-bound processes), which the
#: law did not survive. Reading one costs ~1 µs.
HIL_DRAIN_MAX = 1024
#: A serial device that went away is looked for this often [s] (as the simulator's, sitl/reconnect.py).
REOPEN_EVERY_S = 0.1


class HilReader:
    """Reads, answers and times the HIL link (a mixin of the shell)."""

    def _init_hil_reader(self, core, ep: endpoints.Endpoint, newest_only: bool, expected_states: int,
                         guard: HilLinkGuard | None, wait: Wait = Wait.BLOCK) -> None:
        self.core = core
        self.wait = Wait.BLOCK if newest_only else wait   # real time blocks (sitl/link/wait.py)
        self.spinner: Spinner | None = None               # lockstep ``spin``: _start_spinner
        self.guard = guard if guard is not None else HilLinkGuard()
        self.newest_only = newest_only
        self.superseded = 0      # real time: sound states skipped for a newer one of the same wake-up
        self.reply_latency = DurationLog(expected_states + 16)   # wake-up -> reply sendto [s]
        self.burst = BurstLog("autopilot")   # at most one log line per drop kind per second
        self.tx_burst = BurstLog("autopilot", what="frame not sent")
        self.hil_peer = None
        self.journal = None      # telemetry.journal.JournalWriter: every call into the core (replay)
        self.hist = None         # telemetry.history_stream.HistoryStream: the history, chunk by chunk
        self.hist_chunk_us = 0   # simulated time per chunk [µs]
        self.hist_next_us = math.inf   # a state at or after this time: the next chunk is due
        self.ep = ep
        self.errors = 0
        self.last_state_wall = 0.0
        self.progress_us = 10_000_000     # a progress line every 10 s of sim time, as the simulator
        self.next_progress_us = self.progress_us
        self.crash_at_us = math.inf       # fault injection: SIGKILL itself at this state time (crash_at)
        self.hil_sock = None     # the HIL socket (non-blocking; read from loop.add_reader)
        self.stream = ep.mode == "serial"   # a byte stream: frames come through a parser
        self.hil_hung_up = False         # the serial device went away (at least once)
        self.hil_link_downs = 0          # times it went away (and was looked for again)
        self.hil_down_report: dict = {}  # its counts when it last went away
        self._reopener: asyncio.Future | None = None
        self.hil_send_errors = 0
        self.core_s = 0.0        # wall time spent in core.receive for HIL datagrams [s]
        self.slow = [0, 0.0, 0.0, []]   # real time: slow replies: count, max CPU, max off-CPU [s], worst 8
        self._c_wake = 0.0       # thread CPU time at the wake-up (real time)
        self._ru_wake = None     # this thread's rusage at the wake-up (real time; context switches)

    def crash_at(self, t_s: float) -> None:
        """Fault injection (issue 24): on the first state at or after ``t_s`` [s of simulated
        time], after answering it, the process kills itself with SIGKILL, as a crash or the OOM
        killer would: nothing is flushed or written after it. Checked where the progress line is
        (one comparison a state, already there)."""
        self.crash_at_us = int(round(t_s * 1e6))
        self.next_progress_us = min(self.next_progress_us, self.crash_at_us)

    def progress_line(self) -> None:
        """``autopilot t=… s  h_d=… m  err=… m``: err is the autopilot's own view of the
        tracking error, ĥ − h_d (estimate minus reference); the launcher's bar shows it.
        A crash injected by :meth:`crash_at` happens here."""
        core = self.core
        if core.last_time_usec >= self.crash_at_us:
            print(f"autopilot: fault injection: killing itself with SIGKILL at t = {core.last_time_usec * 1e-6:.3f} s",
                  file=sys.stderr, flush=True)
            os.kill(os.getpid(), signal.SIGKILL)
        self.next_progress_us = (core.last_time_usec // self.progress_us + 1) * self.progress_us
        if core.last_time_usec < self.crash_at_us:
            self.next_progress_us = min(self.next_progress_us, self.crash_at_us)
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
        spin = self.spinner
        read, spun = self.hil_sock.recvfrom, False
        t_wake = _clock()
        if spin is not None:
            spin.begin()
        while True:
            try:
                data, addr = read(RECV_SIZE)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionError as exc:   # a serial device gone (cable pulled, pty closed)
                self._hang_up(exc)
                return
            except OSError:           # e.g. ICMP port unreachable from an earlier send
                self.hil_send_errors += 1
                return
            if spun:
                t_wake = _clock()   # a spun datagram's reply is timed from when it was read
            now = time.monotonic()
            data = self.guard.accept(data, addr, now)   # peer and signature, before the core
            if data is None:
                self._guard_drop(now)
            else:
                self._answer(data, addr, now, t_wake)
            # UDP: one datagram per call (the loop calls again while more wait); a serial
            # read may have brought several frames, and the loop only calls on new bytes
            if not (self.stream and self.hil_sock.pending):
                # spin: poll for the next state, unless ground-station work waits for a turn
                if spin is None or self._gcs_in or (self.stop is not None and self.stop.is_set()):
                    return
                if not spun:
                    read, spun = functools.partial(spin.recvfrom, self.hil_sock), True

    def _start_spinner(self) -> None:
        """Lockstep ``spin`` (or ``auto`` on its own: spin while it pays): the reader polls for
        the next state after each reply (:class:`sitl.link.wait.Spinner`)."""
        if self.wait is not Wait.BLOCK:
            self.spinner = Spinner(adaptive=self.wait is Wait.AUTO)

    def wait_report(self) -> dict:
        return {"policy": self.wait.value} | (self.spinner.report() if self.spinner else {})

    def _guard_drop(self, now: float) -> None:
        if line := self.burst.note(self.guard.last_drop.value, now):
            self.hil_drop_line(line)

    def _hang_up(self, exc: Exception) -> None:
        """The serial device went away (a USB replug, the pty's other end closed): stop reading
        it, close it and look for it again at its path every :data:`REOPEN_EVERY_S`, as a flight
        controller's USB link comes back after a replug (the simulator's side does the same,
        :mod:`sitl.reconnect`). The core meanwhile sees a stale stream and holds trim; once
        states come again it engages as after any stale stream. A device that does not come
        back is left to ``--idle-exit`` (the launcher's autopilots: 30 s) or the launcher."""
        self._loop.remove_reader(self.hil_sock.fileno())
        self.hil_down_report = self.hil_sock.report()
        self.hil_sock.close()
        self.hil_sock = None
        self.hil_hung_up = True
        self.hil_link_downs += 1
        self.last_state_wall = self.last_state_wall or time.monotonic()   # --idle-exit counts from here
        print(f"autopilot: {exc}; waiting for the device to come back (the stale-stream failsafe holds)",
              file=sys.stderr, flush=True)
        self._reopener = asyncio.ensure_future(self._reopen_hil(time.monotonic()))

    async def _reopen_hil(self, since: float) -> None:
        """Open the serial device again once it is back (same path, a fresh stream parser); the
        guard and the core keep their state, so the first state back is taken as after a gap."""
        while self.stop is None or not self.stop.is_set():
            await asyncio.sleep(REOPEN_EVERY_S)
            try:
                sock = endpoints.open_link(self.ep)
            except endpoints.EndpointError:
                continue
            self.hil_sock = sock
            self._loop.add_reader(sock.fileno(), self.on_hil_readable)
            print(f"autopilot: serial device {self.ep.device} back after {time.monotonic() - since:.2f} s: reopened",
                  file=sys.stderr, flush=True)
            return

    def serial_report(self) -> dict:
        """The serial link's counts (of the device open now, or as it was when it went away)
        and how many times it went away."""
        r = self.hil_sock.report() if self.hil_sock is not None else dict(self.hil_down_report, down=True)
        return r | {"hung_up_times": self.hil_link_downs}

    def _drain_hil(self) -> None:
        """Read what waits (at most HIL_DRAIN_MAX datagrams) and answer the newest sound state.

        The time is peeked with :meth:`autopilot.core.AutopilotCore.supersedable_time` (the
        core's own compiled decode; in sensors mode the state is a HIL_SENSOR sample without
        the reset bit; a query that changes nothing, so the replay need not make it). Only the
        newest sound state reaches ``core.receive`` (so a superseded state never steps the law
        and is never answered late: the core steps over the gap to the newest), while every
        datagram that is not a sound state does, in arrival order, to be counted as a drop (or
        ignored, a heartbeat; a HIL_GPS fix is fused), as in lockstep."""
        t_wake = _clock()
        self._c_wake = _thread_time()
        self._ru_wake = getrusage(RUSAGE_THREAD) if getrusage is not None else None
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
            t_us = core.supersedable_time(data)   # the core's own decode; it changes nothing
            if t_us is None:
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
                journal.receive(now, data, self.guard.as_framed(reply))
            return
        if reply:  # a reply to a new or repeated state
            self.last_state_wall = now
            self.hil_peer = addr
            if self.guard.handshake(addr):   # standalone: the first state answered binds its sender
                print(f"autopilot: HIL peer {addr[0]}:{addr[1]} bound (first state answered); datagrams "
                      f"from any other address are dropped as wrong_peer", file=sys.stderr, flush=True)
            self._send_hil(reply, addr)
            dt = _clock() - t_wake
            self.reply_latency.add(dt)
            if dt > SLOW_REPLY_S and self.newest_only:
                self._note_slow(dt, _thread_time() - self._c_wake)
            if journal is not None:
                journal.receive(now, data, self.guard.as_framed(reply))
            if not self.core.lockstep:             # TIMESYNC requests (after the reply)
                for frame in self.core.datagrams_to_send():
                    self._send_hil(frame, addr)
                    if journal is not None:
                        journal.sent(frame)
            for tap in self.taps:
                tap.on_step(self.core)
            if self.core.last_time_usec >= self.hist_next_us:
                self.stream_history()
            if self.core.last_time_usec >= self.next_progress_us:
                self.progress_line()

    def _note_slow(self, wall_s: float, cpu_s: float) -> None:
        slow = self.slow
        slow[0] += 1
        slow[1] = max(slow[1], cpu_s)
        slow[2] = max(slow[2], wall_s - cpu_s)
        worst = slow[3]
        ru, ru0 = (getrusage(RUSAGE_THREAD), self._ru_wake) if self._ru_wake is not None else (None, None)
        sw = (ru.ru_nvcsw - ru0.ru_nvcsw, ru.ru_nivcsw - ru0.ru_nivcsw, ru.ru_majflt - ru0.ru_majflt,
              ru.ru_minflt - ru0.ru_minflt) if ru is not None else ()
        worst.append((wall_s, cpu_s, self.core.last_time_usec, *sw))
        if len(worst) > 8:
            worst.remove(min(worst))

    def slow_report(self) -> dict:
        """Real time: replies slower than :data:`SLOW_REPLY_S`: how many, the most CPU one took and
        the longest the process was off the CPU in one (wall − CPU time), the 8 slowest
        [wall ms, CPU ms, state time s, voluntary and involuntary context switches, major and
        minor page faults in it (Linux)]."""
        n, cpu, off, worst = self.slow
        return {"over_ms": SLOW_REPLY_S * 1e3, "n": n, "cpu_max_ms": round(cpu * 1e3, 3),
                "off_cpu_max_ms": round(off * 1e3, 3),
                "worst": [[round(w * 1e3, 3), round(c * 1e3, 3), round(t * 1e-6, 3), *sw]
                          for w, c, t, *sw in sorted(worst, reverse=True)]}

    def stream_history(self, final: bool = False) -> None:
        """Move the rows of the last chunk (:data:`telemetry.history_stream.CHUNK_S` of simulated
        time: the rows per chunk do not depend on how many states a real-time flight skipped)
        from the core to the history stream, all but the newest row, which the core keeps;
        ``final``: every row, at the end. Rows a rerun tap has not sent
        yet wait for it (unless ``final``: the taps are closed)."""
        core = self.core
        if final:
            n = min(len(core.rows), len(core.times_us))   # a stop between the two appends
            self.hist.write(np.array(core.rows[:n]) if n else np.zeros((0, sig.N_OUT)), core.times_us[:n])
            return
        n = len(core.rows)            # take_rows keeps the newest
        if self.taps:
            n = min([n] + [getattr(t, "n_sent", core.states_answered) - core.rows_taken for t in self.taps])
        if n > 0:
            self.hist.write(*core.take_rows(n))
        self.hist_next_us = (core.last_time_usec // self.hist_chunk_us + 1) * self.hist_chunk_us

    def _send_hil(self, frame: bytes, addr) -> None:
        guard = self.guard
        fresh = guard.is_fresh(frame)   # the reply its kernel just signed: as it is, booked after
        try:
            self.hil_sock.sendto(frame if fresh else guard.seal(frame, time.monotonic()), addr)
        except AttributeError:    # None: the serial device went away while a state was answered
            self.hil_send_errors += 1
        except OSError:           # full send buffer: the simulator re-sends its state
            self.hil_send_errors += 1
            if self.stream and (line := self.tx_burst.note("serial line saturated", time.monotonic())):
                self.hil_drop_line(line)
        if fresh:
            guard.sent_fresh()


__all__ = ["HIL_DRAIN_MAX", "REOPEN_EVERY_S", "HilReader"]
