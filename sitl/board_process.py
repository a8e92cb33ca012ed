"""The simulator process towards a HITL board (``sim --board px4``): a thin asyncio shell.

It owns the serial line to the board, the ground-station socket and the clock, and feeds
:class:`sitl.board.BoardLink` (heartbeats, forwarding, the board's controls) and the
simulator core (the plant, real time only). The plant steps at the sensor rate: each step's
readings (a HIL_SENSOR, and a HIL_GPS when due) go to the board, as the sensors mode of the
simulator core frames them. It is held at its initial state until the board first sends armed
controls (a board needs sensors to pass its preflight checks and arm; the flight starts then,
as the real-time loop of :mod:`sitl.process` starts with the first actuator): meanwhile the
held step's HIL_SENSOR is re-sent at the sensor rate and its HIL_GPS at the GPS rate. From
then on the plant steps on the wall clock, flying the newest controls; steps flown back to
back after a stall send only the newest step's frames (``steps_not_sent``), as the serial
real-time loop of :mod:`sitl.process` does.

    sensors  board's heartbeat heard ─┐
    heartbeat 1 Hz ──────────────────►├─ HIL_SENSOR 250 Hz, HIL_GPS 10 Hz ──► serial ──► board
    plant ◄── controls (armed in HIL) ◄── HIL_ACTUATOR_CONTROLS ◄────────────────────────┘
    ground station ◄──► every other frame, whole and unchanged ◄──► board
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import signal
import sys
import time

import numpy as np

from sitl.board import Board, BoardLink, BoardRates, Schedule, board_channel_map
from sitl.link import endpoints, hil
from sitl.link.stream import StreamParser
from sitl.scenario import Scenario
from sitl.shell import held_controls_reply, settle, warm_up_exchange
from sitl.simulator import SimulatorCore
from telemetry import rundir

_clock = time.perf_counter

class BoardFailed(RuntimeError):
    """The board did not answer (no heartbeat, no controls); exit status 1."""


class BoardShell:
    """Serial line, ground-station socket and clock around a :class:`BoardLink` and the plant."""

    def __init__(self, core: SimulatorCore, link: BoardLink, serial, gcs_ep=None, *,
                 timeout_s: float = 10.0, startup_timeout_s: float = 120.0, board_map=None) -> None:
        """``board_map``: :func:`sitl.board.board_channel_map` of the core's channel map.
        ``core``: real time, sensors mode (``core.frames()``: the current step's HIL_GPS when
        due, then its HIL_SENSOR, from the sensor models of :mod:`sitl.sensors`)."""
        self.core, self.link, self.serial = core, link, serial
        self.board_map = board_map or board_channel_map()   # the board's controls → the core's layout
        self.held_sensor: Schedule | None = None   # before the flight: the held step's readings
        self.held_gps: Schedule | None = None
        self.steps_not_sent = 0       # steps flown back to back whose frames were not sent
        self.gcs_ep = gcs_ep
        self.gcs_sock = None
        self.gcs_addr = None if gcs_ep is None or gcs_ep.mode == "in" else endpoints.resolve(gcs_ep.host, gcs_ep.port)
        self.gcs_parser = StreamParser()
        self.timeout_s, self.startup_timeout_s = timeout_s, startup_timeout_s
        self.t0 = math.nan            # link open [perf_counter s]
        self.started_s = math.nan     # first armed controls: the plant's clock starts [s of the link]
        self.last_controls_s = math.nan
        self.send_errors = {"board": 0, "gcs": 0}
        self.wall_s = math.nan
        self.finished: asyncio.Future | None = None
        self._sleeper: asyncio.Future | None = None   # the loop's sleep, cut short by _wake

    def now(self) -> float:
        return _clock() - self.t0

    def _flush(self) -> None:
        for frame in self.link.to_board():
            try:
                self.serial.sendto(frame)
            except OSError:
                self.send_errors["board"] += 1
        frames = self.link.to_gcs()
        if self.gcs_sock is not None and self.gcs_addr is not None:
            for frame in frames:
                try:
                    self.gcs_sock.sendto(frame, self.gcs_addr)
                except OSError:
                    self.send_errors["gcs"] += 1

    def _on_serial(self) -> None:
        streaming = self.link.streaming
        while True:
            try:
                frame, _ = self.serial.recvfrom()
            except BlockingIOError:
                break
            except ConnectionError as exc:
                asyncio.get_running_loop().remove_reader(self.serial.fileno())
                self._finish(BoardFailed(f"serial line lost: {exc}"))
                return
            now = self.now()
            self.link.receive_board(frame, now)
            if self.link.fresh:
                self.link.taken()
                self.last_controls_s = now
                if math.isnan(self.started_s) and self.link.armed:
                    self.started_s = now
                    self._wake()             # the plant's clock starts now
                if not math.isnan(self.started_s):   # through PX4's allocation (sitl/board.py)
                    self.core.apply_controls(self.board_map.to_ours(self.link.controls, self.core.scenario))
            if not self.serial.pending:
                break
        if self.link.streaming != streaming:
            self._wake()                     # the board's heartbeat starts the sensor streams now
        self._flush()

    def _wake(self) -> None:
        if self._sleeper is not None and not self._sleeper.done():
            self._sleeper.set_result(None)

    async def _sleep_to(self, t: float) -> None:
        """Sleep until ``t`` [s of the link clock], or until a frame moves the next deadline."""
        loop = asyncio.get_running_loop()
        fut = self._sleeper = loop.create_future()
        handle = loop.call_later(max(0.0, t - self.now()), lambda: fut.done() or fut.set_result(None))
        try:
            await fut
        finally:
            handle.cancel()
            self._sleeper = None

    def _on_gcs(self) -> None:
        try:
            data, addr = self.gcs_sock.recvfrom(65536)
        except (BlockingIOError, InterruptedError, ConnectionError):
            return
        if self.gcs_ep.mode == "in":
            self.gcs_addr = addr        # udpin: answer whoever spoke last, as pymavlink does
        for frame in self.gcs_parser.feed(data):
            self.link.receive_gcs(frame, self.now())
        self._flush()

    def _finish(self, exc: Exception | None = None) -> None:
        settle(self.finished, exc)

    async def _loop(self) -> None:
        core, link = self.core, self.link
        period = core.period_us * 1e-6
        while not core.done:
            now = self.now()
            link.handle_timer(now)
            nxt = link.get_timer()
            if not math.isnan(self.started_s):
                due = int((now - self.started_s) / period)   # steps the wall clock has reached
                k = core.k
                while core.k < due and not core.done:
                    core.advance_holding()
                if core.k > k:
                    self.steps_not_sent += core.k - k - 1
                    link.send_sensors(self.core.frames())
                if now - self.last_controls_s > self.timeout_s:
                    raise BoardFailed(f"no HIL_ACTUATOR_CONTROLS from the board for {self.timeout_s:g} s "
                                      f"(step {core.k}); controls {link.report()['from_board']}")
                nxt = min(nxt, self.started_s + (core.k + 1) * period)
            elif link.streaming:
                if self.held_sensor is None:
                    self.held_sensor = Schedule(link.rates.sensor_hz, link.board.at_s)
                    self.held_gps = Schedule(link.rates.gps_hz, link.board.at_s)
                frames = self.core.frames()
                if self.held_gps.due(now) and len(frames) == 2:
                    link.send_sensors(frames[:1])
                if self.held_sensor.due(now):
                    link.send_sensors(frames[-1:])
                nxt = min(nxt, self.held_sensor.next, self.held_gps.next)
            if math.isnan(self.started_s) and now > self.startup_timeout_s:
                raise BoardFailed(self._silent_board(now))
            self._flush()
            await self._sleep_to(nxt)
        self.wall_s = self.now() - self.started_s
        self._finish()

    def _silent_board(self, now: float) -> str:
        link = self.link
        if link.board is None:
            return (f"no heartbeat from a flight controller on {self.serial.ep} in {now:.0f} s "
                    f"({link.sent['HEARTBEAT']} heartbeats sent): is it powered, is its MAVLink instance "
                    f"on this port, and is this the right baud rate?")
        return (f"the board (system {link.board.sysid}) sent no armed HIL controls in {now:.0f} s "
                f"({link.applied + link.disarmed} controls, {link.disarmed} disarmed): is SYS_HITL = 1, "
                f"a HIL airframe set, and the vehicle armed?")

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        self.finished = loop.create_future()
        if self.gcs_ep is not None:
            self.gcs_sock = endpoints.udp_socket(self.gcs_ep)
            loop.add_reader(self.gcs_sock.fileno(), self._on_gcs)
        loop.add_reader(self.serial.fileno(), self._on_serial)
        for sig_ in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig_, lambda: self._finish(BoardFailed("stopped by signal")))
        self.t0 = _clock()
        gcs = "none" if self.gcs_ep is None else str(self.gcs_ep)
        print(f"sim: board {Board.PX4.value} on {self.serial.ep} (real time, {self.core.steps} steps of "
              f"{self.core.period_us} µs once armed), ground station {gcs}", file=sys.stderr, flush=True)
        task = asyncio.ensure_future(self._loop())
        task.add_done_callback(lambda t: t.cancelled() or self._finish(t.exception()))
        try:
            await self.finished
        finally:
            task.cancel()
            loop.remove_reader(self.serial.fileno())
            if self.gcs_sock is not None:
                loop.remove_reader(self.gcs_sock.fileno())
                self.gcs_sock.close()
            self.serial.close()

    def report(self) -> dict:
        r = {"mode": "board", "board": Board.PX4.value, "steps": self.core.k, "replies": self.core.replies,
             "held_periods": self.core.held, "wall_seconds": self.wall_s,
             "started_after_s": self.started_s, "send_errors": self.send_errors,
             "steps_not_sent": self.steps_not_sent, "rate_hz": 1e6 / self.core.period_us,
             "applied_u": self.core.u.tolist(), "gcs_parser": self.gcs_parser.counters(),
             "board_link": self.link.report(), "serial": self.serial.report()}
        r.update(self.core.control_age_report())
        return r


def warm_up(sc: Scenario, sensors) -> None:
    """Compile (or load) the real-time sensors-mode step paths before the link opens: a
    throwaway core flies two periods and takes controls (:func:`sitl.shell.warm_up_exchange`
    for the parser and the shared kernels)."""
    warm_up_exchange(sc, held_controls_reply, held_controls_reply)
    sim = SimulatorCore(sc, lockstep=False, protocol=hil.Protocol.SENSORS, sensors=sensors)
    sim.frames()
    sim.apply_controls(np.zeros(16))
    sim.advance_holding()
    sim.advance_holding()
    sim.frames()


def check_line(baud: float, rates: BoardRates) -> None:
    """Refuse (EndpointError, exit 2) sensor rates the line to the board cannot carry: HIL_SENSOR
    and HIL_GPS at their longest, and the heartbeat, within :data:`~sitl.link.serial_link.MAX_UTILISATION`."""
    from sitl.link.serial_link import BITS_PER_BYTE, MAX_UTILISATION, frame_bytes

    need = (rates.sensor_hz * frame_bytes(hil.HIL_SENSOR.length)
            + rates.gps_hz * frame_bytes(hil.HIL_GPS.length)
            + rates.heartbeat_hz * frame_bytes(hil.HEARTBEAT.length))
    have = MAX_UTILISATION * baud / BITS_PER_BYTE
    if need > have:
        raise endpoints.EndpointError(
            f"HIL_SENSOR at {rates.sensor_hz:g} Hz and HIL_GPS at {rates.gps_hz:g} Hz need {need:.0f} bytes/s; "
            f"a {baud:g} baud line carries {have:.0f} ({MAX_UTILISATION:.0%}): use 921600 baud (a board's USB "
            f"port) or lower --sensor-rate")


def run_board(sc: Scenario, hil_spec: str, board: str, *, gcs_forward: str | None = None,
              channel_map: hil.ChannelMap | None = None, sensor_rate_hz: float = 250.0,
              gps_rate_hz: float | None = None,
              timeout_s: float = 10.0, startup_timeout_s: float = 120.0, out_dir: str | None = None,
              sysid: int = hil.SIM_SYSID, allow_remote: bool = False) -> int:
    """Drive a HITL board on serial ``hil_spec`` to the end of the scenario; the exit status.

    The plant steps at ``sensor_rate_hz`` (one HIL_SENSOR a step); ``gps_rate_hz``: the
    HIL_GPS rate (default: the scenario's ``[sensors.gps] rate_hz``)."""
    from sitl.board import PX4_FW_CHANNEL_MAP

    Board(board)
    ep = endpoints.parse(hil_spec)
    if ep.mode != "serial":
        raise endpoints.EndpointError(f"--board needs a serial device (DEVICE,BAUD), not {ep}")
    gcs_ep = None
    if gcs_forward is not None:
        gcs_ep = endpoints.parse(gcs_forward)
        if gcs_ep.mode == "serial":
            raise endpoints.EndpointError(f"--gcs-forward needs a UDP endpoint, not {gcs_ep}")
        endpoints.check_endpoint("sim: ground-station forward", gcs_ep, allow_remote)
    sensors = sc.sensors
    if gps_rate_hz is not None:
        sensors = dataclasses.replace(sensors, gps=sensors.gps.replace(rate_hz=gps_rate_hz))
    rates = BoardRates(sensor_hz=sensor_rate_hz, gps_hz=sensors.gps.rate_hz)
    check_line(ep.baud, rates)
    sc = sc.with_rate(sensor_rate_hz)      # one HIL_SENSOR per plant step (the sensors mode)
    sensors = sensors.every_step(sc.rate_hz)   # PX4: every sensor every step, as before (sitl.sensors)
    serial = endpoints.open_link(ep)       # a wrong device: exit 2 now
    endpoints.install_event_loop_policy()
    channel_map = channel_map or PX4_FW_CHANNEL_MAP
    core = SimulatorCore(sc, sysid=sysid, channel_map=channel_map, lockstep=False,
                         protocol=hil.Protocol.SENSORS, sensors=sensors)
    core.report_actuators = False       # PX4 firmware on the board does not read ACTUATOR_OUTPUT_STATUS
    warm_up(sc, sensors)
    link = BoardLink(rates, sysid=sysid)
    shell = BoardShell(core, link, serial, gcs_ep, timeout_s=timeout_s, startup_timeout_s=startup_timeout_s,
                       board_map=board_channel_map(channel_map))
    status = 0
    try:
        asyncio.run(shell.run())
    except BoardFailed as exc:
        print(f"sim: ERROR: {exc}", file=sys.stderr, flush=True)
        status = 1
    report = shell.report()
    if out_dir:
        rundir.write_simulator_run(out_dir, core.flown(), report)
    hb = report["board_link"]["board_heartbeat"]
    who = f"system {hb['sysid']} type {hb['type']} autopilot {hb['autopilot']}" if hb else "silent"
    print(f"sim: board {who}, {report['steps']} steps, controls applied {link.applied} / disarmed {link.disarmed}, "
          f"sent {dict(link.sent)}", file=sys.stderr, flush=True)
    if core.diverged:
        status = status or 1
    return status


__all__ = ["BoardShell", "run_board", "check_line"]
