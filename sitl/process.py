"""The plant-simulator process: an asyncio shell around :class:`sitl.simulator.SimulatorCore`.

The shell only feeds (aioquic's asyncio layer): each datagram goes to
:meth:`~sitl.simulator.SimulatorCore.receive` with ``now``, the core's
:meth:`~sitl.simulator.SimulatorCore.handle_timer` is called at its
:meth:`~sitl.simulator.SimulatorCore.get_timer`, and after each what
:meth:`~sitl.simulator.SimulatorCore.datagrams_to_send` gives is sent. When to re-send, when
to tick, what a late tick means is the core's (:mod:`sitl.pacing`); the shell owns the
socket, the clock (``time.perf_counter``: uvloop's ``loop.time()`` has millisecond
resolution) and how precisely it wakes: real time sleeps to 1.5 ms before the deadline and
yields to the loop until it (a reply already there is read first).

Lockstep (default): the state for step k goes out, the actuator for step k (matched by
time_usec) flies the period and step k+1 goes out from the same callback; an unanswered
state is re-sent every ``resend_s``; the shell gives up after ``timeout_s`` with a message
that names who waits for what.

Real time: the clock starts with the first actuator (the wait is reported as
``startup_wait_seconds``), then the core ticks at the control rate × ``speed``: the newest
actuator is flown, one that has not arrived by the tick is held and counted; tick lateness
is reported as percentiles, and the final drift of simulated vs wall time. The simulated
clock is held to the wall clock: ticks missed while the process was not scheduled are
flown back to back until it has caught up; only a stall longer than ``max_catchup_s``
re-bases it (a "slip", counted, its length reported): the machine, not the link, is then
the problem.

Sensors mode (``protocol=Protocol.SENSORS``): each step's frames are the HIL_GPS when one is
due and the HIL_SENSOR (:meth:`~sitl.simulator.SimulatorCore.frames`), sent and re-sent
together; the autopilot's reply answers the HIL_SENSOR. Everything else is as above.

TIMESYNC requests from the autopilot are answered from the same callback (the core's
:meth:`~sitl.simulator.SimulatorCore.datagrams_to_send`), with the simulation clock: lockstep
t_k; real time the continuous clock on the line the ticks are scheduled on
(:meth:`sitl.pacing.Pacer.sim_ns`), so a late tick's state reads as old as it is.

Refused datagrams are counted per kind in the report and logged once per burst
(:class:`sitl.link.ratelimit.BurstLog`). ``out_dir/hil.tlog`` records every frame sent and every
datagram accepted (or ignored: a heartbeat), but refused ones only up to the writer's drop
budget (:meth:`telemetry.tlog.TlogWriter.write_dropped`), so a flood cannot fill the disk;
the report's ``tlog`` says how many were not written.
"""

from __future__ import annotations

import asyncio
import dataclasses
import functools
import logging
import math
import os
import signal
import sys
import time
from pathlib import Path

from sitl import history as hc
from sitl import numba_cache
from sitl.link import endpoints, hil
from sitl.link import wait as wait_mod
from sitl.link.deadline import MARGIN_S, open_deadline_timer
from sitl.link.endpoints import RECV_SIZE, prepare_hil_guard
from sitl.link.hil_link import HilLinkGuard
from sitl.link.ratelimit import BurstLog
from sitl.link.serial_link import check_serial_rate
from sitl.link.signing import Signing
from sitl.link.wait import Spinner, Wait, pin_to_cpu, set_fifo
from sitl.pacing import Pacing
from sitl.reconnect import PEER_TIMEOUT_S, REBIND_AFTER_S, Reconnect
from sitl.scenario import Scenario
from sitl.shell import settle, warm_up
from sitl.simulator import SimulatorCore
from telemetry import rundir

log = logging.getLogger("saucer-sitl.sim")
_clock = time.perf_counter
COLD_COMPILE_S = "15-30"   # a first run's compile of a flight's kernels, 2 cores [s] (docs/first-run.md)



class SimulationFailed(RuntimeError):
    """The flight could not be completed (peer silent, …); exit status 1."""


class SimulatorShell(Reconnect):
    failure = SimulationFailed   # what ends a flight with status 1 (sitl.reconnect raises it too)

    def __init__(self, core: SimulatorCore, ep: endpoints.Endpoint, *, timeout_s: float = 10.0,
                 progress_s: float = 10.0, startup_timeout_s: float = 120.0, taps=(),
                 guard: HilLinkGuard | None = None, local_port: int = 0,
                 peer_timeout_s: float = PEER_TIMEOUT_S, wait: Wait = Wait.BLOCK) -> None:
        """``core``: lockstep or real time, its pacing (:class:`sitl.pacing.Pacing`: speed,
        catch-up, re-send period) its own; ``guard``: peer binding and signing of the HIL link
        (default: unsigned; bound to the udpout target, or to the first peer a udpin simulator
        hears); ``local_port``: udpout binds it (the launcher chose it and told the autopilot)
        instead of an ephemeral one; ``peer_timeout_s``: real time, how long the plant flies on
        held controls without an actuator before the flight ends (lockstep: ``timeout_s``);
        ``wait``: lockstep's waiting policy (:mod:`sitl.link.wait`; real time always blocks)."""
        self.guard = guard if guard is not None else HilLinkGuard()
        self.peer_timeout_s = peer_timeout_s
        self.gaps_seen = 0        # gaps the core had recorded when the last one was logged
        self.rebinds_seen = 0     # peers the guard had re-bound to when the last one was logged
        self.silence_logged = False   # real time: the current silence of the peer was logged
        self.error: str | None = None   # why the flight ended early (status 1), for the report
        self.link_downs = 0       # serial: times the device went away (and was waited for)
        self.down_report: dict = {}   # serial: the device's counts when it went away
        self._reopener: asyncio.Future | None = None   # serial: the task waiting for the device
        self.local_port = local_port
        self.taps = list(taps)   # telemetry observers: tap.on_step(core) after each step; tap.close()
        self.tlog = None         # telemetry.tlog.TlogWriter: every HIL frame, both directions
        self._unlogged: list[bytes] | None = None   # frames sent whose log waits (_took_actuator)
        self.hist = None         # telemetry.history_stream.HistoryStream: the history, chunk by chunk
        self.sensors_hist = None  # sensors mode: the sensors history (sensors.parquet), alongside
        self.hist_chunk = 0      # rows per chunk written to it
        self.hist_next = math.inf   # core.k at which the next chunk is due (the hot path's one comparison)
        self.startup_timeout_s = max(startup_timeout_s, timeout_s)
        self.core = core
        self.ep = ep
        self.realtime = not core.lockstep
        self.wait = Wait.BLOCK if self.realtime else wait
        self.spinner: Spinner | None = None   # lockstep ``spin``: polls for the reply (run())
        self.timeout_s = timeout_s
        self.resend_s = core.pacer.pacing.resend_s   # the watchdog's period (give-up, log lines)
        self.progress_every = max(1, int(round(progress_s * 1e6 / core.period_us)))
        # where states go: udpout's target, a serial device's one other end, or (udpin) learnt
        self.peer = (ep.host, ep.port) if ep.mode == "out" else ((ep.device, ep.baud) if ep.mode == "serial" else None)
        self.stream = ep.mode == "serial"   # a byte stream (serial): frames come through a parser
        self.sock = None          # the HIL socket (non-blocking; read from loop.add_reader)
        self.core_s = 0.0         # wall time spent in the core (receive + framing) [s]
        self.first_sent = float("nan")   # when the first state was last (re-)sent [perf_counter s]
        self.link_open = float("nan")    # when the first state was sent [perf_counter s]
        self.finished: asyncio.Future | None = None
        self.send_errors = 0
        self.last_progress_wall = 0.0
        self.waiting_logged = False
        self.drift_s = float("nan")
        self.wall_s = float("nan")
        self.burst = BurstLog("sim")
        self.tx_burst = BurstLog("sim", what="frame not sent")
        self.receive_errors = 0
        self.local = None
        # from the link opening to the state the first reply answered (lockstep) or to the
        # clock start (real time) [s]
        self.startup_wait_s = float("nan")
        self._sleeper: asyncio.Future | None = None   # the timer task's sleep, cut short by _rearm
        self._armed: float | None = None              # the deadline it sleeps to [perf_counter s]
        self.sched, self.deadline = {}, None   # set_fifo's answer; SCHED_FIFO: a sitl.link.deadline timer

    # -- feeding the core -------------------------------------------------------------------
    def _send_due(self) -> None:
        """Send what the core hands out now (TIMESYNC answers, the current step's frames)."""
        t0 = _clock()
        out = self.core.datagrams_to_send()
        self.core_s += _clock() - t0
        if out and self.core.k == 0:
            self.first_sent = t0   # lockstep: the flight's clock starts with the answered state
        for frame in out:
            self._send(frame)

    def _stepped(self, k_before: int) -> None:
        """After a core call: observers and the progress line when it flew a period."""
        core = self.core
        if core.k == k_before:
            return
        for tap in self.taps:
            tap.on_step(core)
        if core.k >= self.hist_next:
            self.stream_history()
        if core.k % self.progress_every == 0 and core.k:
            row = core.history[core.k - 1]
            print(f"sim t={row[hc.C_T] + core.period_us * 1e-6:7.1f} s  h={row[hc.C_H]:8.3f} m",
                  file=sys.stderr, flush=True)

    def _send(self, frame: bytes) -> None:
        """Send one frame to the peer now (if known) and log it (or, while :attr:`_unlogged`
        is a list, leave the log of it to :meth:`_took_actuator`, after the frame that caused it)."""
        if self.peer is None or self.sock is None:
            return
        guard = self.guard
        fresh = guard.is_fresh(frame)   # the state its kernel just signed: as it is, booked after
        if not fresh:
            frame = guard.seal(frame, time.monotonic())   # signed as it leaves (a re-send anew)
        try:
            self.sock.sendto(frame, self.peer)
        except OSError:       # a full send buffer, a pending ICMP error: lockstep re-sends
            self.send_errors += 1
            if self.stream and (line := self.tx_burst.note("serial line saturated", time.monotonic())):
                print(line, file=sys.stderr, flush=True)
        if fresh:
            guard.sent_fresh()
        if self.tlog is not None:
            if self._unlogged is not None:
                self._unlogged.append(frame)
            else:
                self.tlog.write(frame)

    def _on_readable(self) -> None:
        """The HIL socket is readable: take one datagram (the loop calls again while more wait).

        A plain ``recvfrom`` from ``loop.add_reader`` instead of a DatagramProtocol: in
        lockstep this process only sends a state and waits for its reply, and the transport
        machinery around each datagram was a measurable share of the step (sitl/flight/bench.py).
        ``spin``: after each reply the next state is out; the reply to it is polled for here
        (bounded, :class:`sitl.link.wait.Spinner`) rather than waited for in the loop.
        """
        spin = self.spinner
        read = self.sock.recvfrom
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
                self.send_errors += 1
                return
            self.on_datagram(data, addr)
            # UDP: one datagram per call (the loop calls again while more wait); a serial
            # read may have brought several frames, and the loop only calls on new bytes
            if not (self.stream and self.sock.pending):
                if spin is None or self.finished.done():
                    return
                read = functools.partial(spin.recvfrom, self.sock)   # the next reads spin

    def on_datagram(self, data: bytes, addr) -> None:
        core = self.core
        frame = self.guard.accept(data, addr, time.monotonic())   # peer and signature, before the core
        if len(self.guard.rebinds) != self.rebinds_seen:
            self._rebound()
        if frame is None:
            if self.tlog is not None:
                self.tlog.write_dropped(data)
            line = self.burst.note(self.guard.last_drop.value, time.monotonic())
            if line:
                print(line, file=sys.stderr, flush=True)
            return
        replies, k = core.replies, core.k
        try:
            t0 = _clock()
            core.receive(frame, t0)
            self.core_s += _clock() - t0
        except Exception as exc:  # never let a bad datagram kill the loop
            self.receive_errors += 1
            log.error("receive path error (dropped): %r", exc)
            return
        if core.replies != replies:     # an actuator taken: the next state goes out first, the
            self._took_actuator(data, addr, k)   # logs and observers after (off the hand-over)
            return
        if self.tlog is not None:   # refused ones up to a budget
            if core.last_drop is None:
                self.tlog.write_datagram(data)
            else:
                self.tlog.write_dropped(data)
        self._send_due()                # not an actuator: a TIMESYNC answer may be due now
        if core.last_drop is not None:
            line = self.burst.note(core.last_drop.value, time.monotonic())
            if line:
                print(line, file=sys.stderr, flush=True)
        elif self.ep.mode == "in" and self.peer is None:   # udpin: learn the peer from a heartbeat
            self.peer = addr
            self._bound(addr, "its heartbeat")

    def _took_actuator(self, data: bytes, addr, k_before: int) -> None:
        """The core took ``data`` as the actuator: send what is due (lockstep: the next state)
        at once, then log ``data`` and what was sent, in that order (the log's order is the
        flight's), and run the observers. Nothing here changes what is computed or sent; the
        other side's step runs meanwhile (issue 20: a lockstep step's median 4 µs shorter,
        measured within one flight by switching the order every 500 steps)."""
        core = self.core
        self._unlogged = []
        try:
            self._send_due()
        finally:
            sent, self._unlogged = self._unlogged, None
        if self.tlog is not None:
            self.tlog.write_datagram(data)
            for frame in sent:
                self.tlog.write(frame)
        self._bound(addr, "first actuator taken")
        self.last_progress_wall = time.monotonic()
        if core.gaps.count != self.gaps_seen:
            self._peer_back()
        self._stepped(k_before)
        if core.done:
            self._finish()
        elif self.realtime:
            self._rearm()                # the first actuator starts the clock: the first tick

    def stream_history(self, final: bool = False) -> None:
        """Write the rows flown since the last chunk to the history stream and give their
        memory back (:meth:`SimulatorCore.release`; the last row stays for the progress line).
        Rows a rerun tap has not sent yet wait for it (unless ``final``: the taps are closed)."""
        core = self.core
        upto = core.k
        if self.taps and not final:
            upto = min([upto] + [getattr(t, "n_sent", upto) for t in self.taps])
        done = self.hist.rows_written
        if upto > done:
            self.hist.write(core.history[done:upto])
        if self.sensors_hist is not None:     # sensors mode: row k is the step's HIL_SENSOR
            upto_s = core.k + 1 if final else upto
            done_s = self.sensors_hist.rows_written
            if upto_s > done_s:
                self.sensors_hist.write(core.sensor_rows[done_s:upto_s])
        if upto > done:
            core.release(upto - 1)
        self.hist_next = core.k + self.hist_chunk

    def _bound(self, addr, how: str) -> None:
        if self.guard.handshake(addr):
            print(f"sim: HIL peer {addr[0]}:{addr[1]} bound ({how}); datagrams from any other address "
                  "are dropped as wrong_peer", file=sys.stderr, flush=True)

    def rejected(self) -> dict[str, int]:
        """Refused datagrams per kind: the core's and the link guard's (wrong_peer, signatures)."""
        return {k.value: v for k, v in self.core.rejected.items()} | self.guard.counts()

    def _finish(self, exc: Exception | None = None) -> None:
        settle(self.finished, exc)

    async def _watchdog(self) -> None:
        start = time.monotonic()
        self.last_progress_wall = start
        while not self.finished.done():
            await asyncio.sleep(self.resend_s)
            idle = time.monotonic() - self.last_progress_wall
            if self.finished.done():
                break
            limit = self.startup_timeout_s if self.core.k == 0 else self.timeout_s
            if self.realtime and self.core.pacer.started:   # the peer timeout (sitl.reconnect)
                if self._peer_timed_out(idle):
                    break
                limit = math.inf
            if idle >= limit:
                who = f"autopilot at {self._peer_name()}" if self.peer else f"an autopilot on {self.ep}"
                self._finish(SimulationFailed(
                    f"simulator gave up: waited {idle:.1f} s for HIL_ACTUATOR_CONTROLS "
                    f"time_usec={self.core.t_us} (step {self.core.k}) from {who}; "
                    f"rejected datagrams: {self.rejected()}"))
                break
            for line in self.burst.flush(time.monotonic()) + self.tx_burst.flush(time.monotonic()):
                print(line, file=sys.stderr, flush=True)
            if idle >= self.resend_s and not self.realtime and not self.waiting_logged:
                # one line, not one a re-send (the core re-sends the state on its own timer): a
                # first run's autopilot compiles its kernels for a while and says so itself
                first = (f" (an autopilot on its first run compiles its kernels first; giving up after "
                         f"{self.startup_timeout_s:.0f} s)") if self.core.k == 0 else ""
                print(f"sim: waiting for HIL_ACTUATOR_CONTROLS time_usec={self.core.t_us} from "
                      f"{self.peer or self.ep}{first}", file=sys.stderr, flush=True)
                self.waiting_logged = True

    # -- the core's timer -----------------------------------------------------------------
    def _rearm(self) -> None:
        """The core's deadline moved earlier than the one the timer task sleeps to: wake it
        (a later one needs nothing: the task wakes, finds nothing due, and sleeps again)."""
        when = self.core.get_timer()
        if (self._sleeper is not None and not self._sleeper.done() and when is not None
                and (self._armed is None or when < self._armed)):
            self._sleeper.set_result(None)

    async def _sleep_until(self, when: float) -> bool:
        """Sleep until ``when`` [perf_counter s]; False when :meth:`_rearm` cut it short.

        Real time sleeps to 1.5 ms before and yields to the loop until the deadline (asyncio's
        timers are late by up to a millisecond), and yields once on an overrun, so a reply
        already there is read before the tick; lockstep's re-send needs no such precision."""
        loop, timer = asyncio.get_running_loop(), self.deadline   # timer: SCHED_FIFO (sitl/link/deadline.py)
        margin = (MARGIN_S if timer else 0.0015) if self.realtime else 0.0
        wait = when - _clock() - margin
        if wait > (0.0005 if self.realtime and not timer else 0.0):
            fut = self._sleeper = loop.create_future()
            self._armed = when
            handle = (timer.arm(when - margin, fut) if timer else
                      loop.call_later(wait, lambda: fut.done() or fut.set_result(True)))
            try:
                if not await fut:
                    return False
            finally:
                handle.cancel()
                self._sleeper = self._armed = None
        if self.realtime:
            yielded = False
            while _clock() < when:             # last ~1.5 ms: yield until the deadline
                await asyncio.sleep(0)
                yielded = True
            if not yielded:                    # overrun: read a reply already there first
                await asyncio.sleep(0)
        return True

    async def _timer_loop(self) -> None:
        """Call the core's :meth:`~sitl.simulator.SimulatorCore.handle_timer` at its
        :meth:`~sitl.simulator.SimulatorCore.get_timer`, and send what it hands out."""
        core = self.core
        t_tick = None                          # when the last tick was handled
        while not core.done and not self.finished.done():
            when = core.get_timer()
            if when is None or not await self._sleep_until(when):
                if when is None:
                    await asyncio.sleep(self.resend_s)
                continue
            k = core.k
            t_tick = _clock()
            core.handle_timer(t_tick)
            self._stepped(k)
            self._send_due()
        if self.realtime and core.pacer.started:
            # at the last tick, the flight's end: not after the history chunk and the send that
            # follow it, which a busy machine can preempt for milliseconds (4.8 ms in a CI run)
            self.wall_s = (_clock() if t_tick is None else t_tick) - core.pacer.started_s
            self.drift_s = self.wall_s * core.pacer.pacing.speed - core.k * core.period_us * 1e-6
        self._finish()

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        self.finished = loop.create_future()
        prepare_hil_guard(self.guard, self.ep)   # signing's Unix clock; a serial device's one peer
        if self.ep.mode == "out" and self.guard.peer is None:   # replies come from where we send
            self.guard.peer, self.guard.bound_by = endpoints.resolve(self.ep.host, self.ep.port), "udpout target"
        if self.sock is None:     # a serial device is opened before the warm-up (fails fast)
            self.sock = endpoints.open_link(self.ep, local_port=self.local_port)
        self.stream = self.ep.mode == "serial"
        if self.wait is not Wait.BLOCK:
            self.spinner = Spinner(adaptive=self.wait is Wait.AUTO)
        loop.add_reader(self.sock.fileno(), self._on_readable)
        if self.realtime and self.sched.get("policy") == "fifo":   # no yielding loop at SCHED_FIFO
            self.deadline = open_deadline_timer(loop)
        self.local = self.sock.getsockname()
        where, exposure = endpoints.describe(self.ep, self.sock)
        g = self.guard
        print(f"sim: HIL link {self.ep} from {where} ({exposure}), peer "
              f"{f'{g.peer[0]}:{g.peer[1]}' if g.peer else 'bound by the first heartbeat'}, "
              f"{f'signed (key {g.signing.fingerprint})' if g.signing else 'unsigned'}, "
              f"{'real time x' + str(self.core.pacer.pacing.speed) if self.realtime else 'lockstep'}, "
              f"{f'loop delay {self.core.queue.delay_us * 1e-3:g} ms, ' if self.core.queue is not None else ''}"
              f"{'' if self.realtime else f'waiting: {self.wait.value}, '}"
              f"{self._protocol_line()}"
              f"{self.core.steps} steps of {self.core.period_us} µs", file=sys.stderr, flush=True)
        if not self.stream and (line := endpoints.warning("sim", f"HIL link {self.ep}", self.local[0])):
            print(line, file=sys.stderr, flush=True)
        t0 = self.link_open = _clock()
        self.core.start(t0)
        self._send_due()
        tasks = [asyncio.ensure_future(self._watchdog()), asyncio.ensure_future(self._timer_loop())]
        try:
            await self.finished
        finally:
            for t in tasks + ([self._reopener] if self._reopener is not None else []):
                t.cancel()
            now = time.monotonic()
            for line in self.burst.flush(now, force=True) + self.tx_burst.flush(now, force=True):
                print(line, file=sys.stderr, flush=True)
            if self.sock is not None:
                loop.remove_reader(self.sock.fileno())
                self.sock.close()
            if self.deadline is not None:
                self.deadline.close()
            if not self.realtime:
                # the flight's wall time: from sending the state that the first reply answered
                # (an autopilot still starting is not the loop's speed; that wait is reported
                # apart as startup_wait_seconds)
                start = self.first_sent if self.core.k > 0 else t0
                self.wall_s = _clock() - start
                self.startup_wait_s = start - t0
            elif self.core.pacer.started:
                self.startup_wait_s = self.core.pacer.started_s - t0

    def _protocol_line(self) -> str:
        su = self.core.suite
        if su is None:
            return "HIL_STATE each step, "
        sp = su.params
        return (f"HIL_SENSOR each step (baro {sp.baro.rate_hz:g}, mag {sp.mag.rate_hz:g}, airspeed "
                f"{sp.airspeed.rate_hz:g} Hz) and HIL_GPS at {sp.gps.rate_hz:g} Hz (sensor seed {sp.seed}), ")

    def report(self) -> dict:
        r = {"steps": self.core.k, "replies": self.core.replies, "held_periods": self.core.held,
             "rejected": self.rejected(), "hil_link": self.guard.report(),
             "receive_errors": self.receive_errors, "resends": self.core.pacer.resends,
             "late_replies": self.core.late, "duplicate_replies": self.core.duplicates,
             "local_port": self.local[1] if self.local and not self.stream else None,
             "send_errors": self.send_errors, "wall_seconds": self.wall_s,
             "core_seconds": self.core_s, "startup_wait_seconds": self.startup_wait_s,
             "timesync_answered": self.core.timesync_answered,
             "mode": "realtime" if self.realtime else "lockstep", "protocol": self.core.protocol.value,
             "error": self.error,
             "wait": {"policy": self.wait.value} | (self.spinner.report() if self.spinner else {})}
        if self.core.suite is not None:
            su = self.core.suite
            r["sensors"] = {"sensor_rate_hz": 1e6 / self.core.period_us, "gps_rate_hz": su.params.gps.rate_hz,
                            "baro_rate_hz": su.params.baro.rate_hz, "mag_rate_hz": su.params.mag.rate_hz,
                            "airspeed_rate_hz": su.params.airspeed.rate_hz,
                            "gps_latency_steps": su.latency_steps, "seed": su.params.seed,
                            "frames_framed": self.core.frames_framed}
        r.update(self.core.control_age_report())
        if self.core.queue is not None:
            r["loop_delay"] = self.core.queue.report()
        if self.stream:
            r["serial"] = (self.sock.report() if self.sock is not None else dict(self.down_report, down=True)) | {
                "hung_up_times": self.link_downs}
        if self.realtime:
            r.update(self.core.gaps.report(self.core.k, self.core.held), peer_timeout_s=self.peer_timeout_s,
                     scheduling=self.sched | {"timerfd": self.deadline is not None, "demoted": wait_mod.fifo_demoted})
        if self.tlog is not None:
            r["tlog"] = self.tlog.stats()
        if self.realtime and self.core.pacer.lateness_s:
            r.update({"drift_ms": self.drift_s * 1e3} | self.core.pacer.report())
        return r


def run_simulator(sc: Scenario, hil_spec: str, *, realtime: bool = False, speed: float = 1.0,
                  timeout_s: float = 10.0, startup_timeout_s: float = 120.0,
                  max_catchup_s: float = 0.02, out_dir: str | None = None,
                  sysid: int = hil.SIM_SYSID, autopilot_sysid: int = hil.AUTOPILOT_SYSID,
                  taps_factory=None, allow_remote: bool = False, hil_peer: tuple[str, int] | None = None,
                  hil_key: bytes | None = None, local_port: int = 0,
                  protocol: hil.Protocol = hil.Protocol.STATE, gps_rate_hz: float | None = None,
                  tlog: bool = True, peer_timeout_s: float = PEER_TIMEOUT_S,
                  wait: Wait | str = Wait.BLOCK, cpu: int | None = None, loop_delay_us: int = 0,
                  fifo: int | None = None) -> int:
    """Run the simulator process to the end of the scenario; returns the exit status.

    ``taps_factory(core)`` returns telemetry taps (see :mod:`telemetry.rerun_stream`);
    ``allow_remote`` permits a HIL socket that is not on loopback (:mod:`sitl.link.endpoints`).
    ``hil_peer``: the only (host, port) actuators are taken from (default: the udpout
    target; udpin: the first heartbeat's sender); ``hil_key``: sign and require signatures
    (:mod:`sitl.link.hil_link`); ``local_port``: the port a udpout simulator sends from;
    ``protocol``: HIL_STATE or sensor-level HIL (:class:`sitl.link.hil.Protocol`), ``gps_rate_hz``
    the HIL_GPS rate of the latter (default: the scenario's ``[sensors.gps] rate_hz``);
    ``tlog`` False: no hil.tlog in ``out_dir`` (the history is written all the same);
    ``peer_timeout_s``: real time, the flight ends (status 1) after this long without an
    actuator, flying on held controls meanwhile; ``wait``: lockstep's waiting policy
    (:mod:`sitl.link.wait`; ``auto`` on its own: spin while it finds the replies,
    :class:`sitl.link.wait.Spinner`); ``cpu``: pinned there once warmed up; ``loop_delay_us``: real time,
    each actuator flies at its time_usec + D (:mod:`sitl.loop_delay`; 0: the newest at the next tick);
    ``fifo``: real time, SCHED_FIFO once warmed up, its ticks on a timerfd (:mod:`sitl.link.deadline`)."""
    ep = endpoints.parse(hil_spec)
    endpoints.check_endpoint("sim: HIL link", ep, allow_remote)
    if ep.mode == "serial" and realtime:     # a rate the line cannot carry: exit 2 with the highest that fits
        check_serial_rate(ep.baud, sc.rate_hz, speed, signed=hil_key is not None)
    link = endpoints.open_link(ep) if ep.mode == "serial" else None   # a wrong device: exit 2 now
    endpoints.install_event_loop_policy()
    protocol = hil.Protocol(protocol)
    sensors = sc.sensors
    if gps_rate_hz is not None:
        sensors = dataclasses.replace(sensors, gps=sensors.gps.replace(rate_hz=gps_rate_hz))
    pacing = Pacing(speed=speed, max_catchup_s=max_catchup_s, skip_superseded=ep.mode == "serial")
    signed = hil_key is not None   # the core frames and takes signed frames; the guard signs and checks them
    core = SimulatorCore(sc, sysid=sysid, autopilot_sysid=autopilot_sysid, lockstep=not realtime,
                         protocol=protocol, sensors=sensors, pacing=pacing, loop_delay_us=loop_delay_us,
                         signed=signed)
    cold, t_warm = _compile_note(protocol, realtime), _clock()
    warm_up(sc, protocol, lockstep=not realtime, serial=ep.mode == "serial")
    if cold:
        print(f"sim: compiled in {_clock() - t_warm:.1f} s", file=sys.stderr, flush=True)
    pin_to_cpu(cpu)
    sched = set_fifo(fifo if realtime else None, "sim")
    taps = taps_factory(core) if taps_factory else []
    guard = HilLinkGuard(None if hil_peer is None else endpoints.resolve(*hil_peer),
                         Signing(hil_key) if signed else None, link_id=hil.SIM_COMPID,
                         rebind_after_s=REBIND_AFTER_S, signed_core=signed)
    guard.attach_core(core.signing_words(), core.kernel_frame)   # signed: the state's kernel signs it
    shell = SimulatorShell(core, ep, timeout_s=timeout_s, startup_timeout_s=startup_timeout_s, taps=taps,
                           guard=guard, local_port=local_port, peer_timeout_s=peer_timeout_s, wait=Wait(wait))
    shell.sock, shell.sched = link, sched
    if out_dir:
        from telemetry.tlog import TlogWriter

        Path(out_dir).mkdir(parents=True, exist_ok=True)
        if tlog:
            shell.tlog = TlogWriter(Path(out_dir) / "hil.tlog")
        # the history goes to disk a chunk at a time (telemetry.history_stream): flat memory,
        # and a process killed outright leaves every chunk written
        shell.hist = rundir.open_stream(out_dir, "sim")
        if core.suite is not None:
            shell.sensors_hist = rundir.open_stream(out_dir, "sensors")
        shell.hist_chunk = rundir.chunk_rows(core.period_us)
        shell.hist_next = shell.hist_chunk
    status = 0
    try:
        asyncio.run(_run_with_signals(shell))
    except SimulationFailed as exc:
        print(f"sim: ERROR: {exc}", file=sys.stderr, flush=True)
        shell.error = str(exc)
        status = 1
    except KeyboardInterrupt:
        print("sim: interrupted", file=sys.stderr)
        status = 130
    for tap in taps:
        tap.close()
    if shell.tlog is not None:
        shell.tlog.close()
    report = shell.report()
    if core.failures is not None:
        report["failures"] = core.failures.report()    # the run directory's failures.json: injected
    if out_dir:
        shell.stream_history(final=True)
        shell.hist.close()      # complete: the report next, then the Parquet file (a long one
        rundir.write_simulator_report(out_dir, report)   # may outlast a stop's grace)
        rundir.finish_stream(shell.hist)
        if shell.sensors_hist is not None:
            rundir.finish_stream(shell.sensors_hist)
    print(f"sim: {report['steps']} steps, {report['replies']} replies, wall {report['wall_seconds']:.2f} s"
          + (f", drift {report['drift_ms']:.2f} ms, lateness p99 {report['lateness_ms']['p99']:.3f} ms"
             if 'drift_ms' in report else "")
          + (f", control age p50 {age['p50']:.1f} / p99 {age['p99']:.1f} ms, started after "
             f"{report['startup_wait_seconds']:.3f} s" if realtime and (age := report["control_age_ms"]) else ""),
          file=sys.stderr, flush=True)
    if core.diverged:
        status = status or 1
    return status


def _compile_note(protocol: hil.Protocol, realtime: bool) -> bool:
    """On a first run (True), one line: what compiles, once, where the cache is. The
    simulator's own kernels tell (the autopilot compiles ``sitl/``'s link kernels too)."""
    cold = numba_cache.is_cold(source_dir=numba_cache.ROOT / "sitl", pattern="simulator.*.nbi")
    if cold:
        print(f"sim: first run of this code: compiling the simulator's kernels ({protocol.value} mode, "
              f"{'real time' if realtime else 'lockstep'}), about {COLD_COMPILE_S} s on 2 cores, once: cached in "
              f"{os.environ.get('NUMBA_CACHE_DIR')}", file=sys.stderr, flush=True)
    return cold


async def _run_with_signals(shell: SimulatorShell) -> None:
    loop = asyncio.get_running_loop()
    task = asyncio.ensure_future(shell.run())
    for sig_ in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig_, lambda: shell._finish(SimulationFailed("stopped by signal")))
    await task
