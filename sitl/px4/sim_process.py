"""``saucer-sitl sim --px4-sitl``: the simulator process PX4 SITL flies (a thin shell).

It listens on ``tcpin:HOST:PORT`` (PX4 instance N connects to 127.0.0.1:4560 + N), accepts
PX4, and feeds :class:`sitl.px4.sim_link.Px4SimLink`: each step's frames go out, PX4's frames
come in through the stream parser (:mod:`sitl.link.tcp_link`), and the link says when to step.

    lockstep (default)  before PX4's first HIL_ACTUATOR_CONTROLS the steps go at the sensor
                        rate on the wall clock (PX4 is still starting its modules; Gazebo's
                        world runs in real time then); from the first reply on, each step
                        waits for the reply to its HIL_SENSOR, and goes on without it after
                        ``stall_s`` (Gazebo's 1 s poll timeout; counted). No reply for
                        ``timeout_s``: exit 1.
    real time           every step on the wall clock at the sensor rate × ``speed``; the newest
                        reply is flown, a missing one holds the last controls.

The plant is held (steady level flight, :mod:`sitl.px4.sim_link`) until PX4 first answers
armed; ``startup_timeout_s`` of wall time without that: exit 1. When the scenario has been
flown, the run directory is written and the connection is kept open until PX4 closes it
(PX4 spins on a socket its simulator closed first: the harness stops PX4 first, with
``px4-shutdown``), or ``linger_s`` passes, or SIGTERM / SIGINT.
"""

from __future__ import annotations

import dataclasses
import json
import math
import select
import signal
import socket
import sys
import time
from pathlib import Path

import numpy as np

from sitl import history as hc
from sitl.link import endpoints, hil
from sitl.link.tcp_link import TcpEndpoint, TcpLink, listen
from sitl.px4.airframe import Px4ChannelMap
from sitl.px4.gcs import GroundStation
from sitl.px4.gcs_turns import GcsTurns
from sitl.px4.sim_link import Px4SimLink
from sitl.scenario import Scenario
from telemetry import rundir
from telemetry.tlog import TlogWriter

_clock = time.perf_counter


class Px4Failed(RuntimeError):
    """PX4 did not connect, answer or arm in time, or went away mid-flight (exit status 1)."""


class _Stop(Exception):
    pass


def warm_up(sc: Scenario, sensors, channel_map: Px4ChannelMap) -> None:
    """Compile (or load) every kernel the link calls before PX4 connects: a throwaway link
    flies held steps (the sensor models and codec called from Python), starts a flight (the
    core's sensors-mode step kernels) and sends the ground truth; a first compile inside the
    loop would stall PX4's start for a minute (measured: 21 s of wall time for 0.12 s of
    simulated time before this warm-up)."""
    link = Px4SimLink(sc, channel_map, sensors=sensors)
    link.hsq_interval_us = link.period_us
    for armed in (False, False, True, True, True):
        link.frames()
        link.armed, link._fresh = armed, True
        link.step()
    link.frames()


#: Longest a ground-station turn holds PX4's clock waiting for PX4's stream or its barrier
#: answer [s of wall time]; past it the turn goes on (counted: that rerun may differ).
GCS_WAIT_S = 2.0


class GcsPort:
    """The socket of PX4's ground station (:class:`sitl.px4.gcs_turns.GcsTurns` is its core):
    UDP on 127.0.0.1:``port``, answering PX4's address, every frame both ways in ``tlog``."""

    def __init__(self, turns: GcsTurns, port: int, tlog: Path | None) -> None:
        self.turns = turns
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setblocking(False)
        self.peer: tuple | None = None
        self.tlog = TlogWriter(tlog) if tlog is not None else None
        self.timeouts = 0
        self.held_s: list[float] = []     # wall time each turn held PX4's clock

    def drain(self) -> None:
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            self.peer = addr
            if self.tlog is not None:
                self.tlog.write_datagram(data)
            self.turns.datagram(data)

    def send(self, frames: list[bytes]) -> None:
        for f in frames:
            if self.peer is not None:
                self.sock.sendto(f, self.peer)
                if self.tlog is not None:
                    self.tlog.write(f)

    def wait(self, done, timeout_s: float) -> bool:
        """Read until ``done()`` or ``timeout_s`` [wall s]; whether it came."""
        deadline = _clock() + timeout_s
        while not done():
            left = deadline - _clock()
            if left <= 0:
                return False
            select.select([self.sock], [], [], left)
            self.drain()
        return True

    def turn(self, px4_time_s: float, log) -> None:
        """One step's share: read PX4's stream; in lockstep, a due turn holds PX4's clock at
        ``px4_time_s`` until the ground station is informed and PX4 has taken its answers."""
        t = self.turns
        self.drain()
        if not t.lockstep:
            self.send(t.turn())
            return
        if not t.turn_due(px4_time_s):
            return
        t0 = _clock()
        ok = self.wait(t.informed, GCS_WAIT_S)
        frames = t.turn()
        if frames and self.peer is not None:
            self.send(frames)
            ok = self.wait(lambda: not t.awaiting_ping, GCS_WAIT_S) and ok
        t.awaiting_ping = False
        if not ok:
            self.timeouts += 1
            if self.timeouts <= 3:
                print(f"sim: ground-station turn at t = {px4_time_s:.3f} s waited {GCS_WAIT_S:g} s for PX4 "
                      f"(counted; this run may not rerun bit for bit)", file=log, flush=True)
        self.held_s.append(_clock() - t0)

    def close(self) -> None:
        self.sock.close()
        if self.tlog is not None:
            self.tlog.close()

    def report(self) -> dict:
        held = np.array(self.held_s) * 1e3
        r = {**self.turns.report(), "wait_timeouts": self.timeouts,
             "tlog_frames": None if self.tlog is None else self.tlog.frames}
        if held.size:
            r["turn_hold_ms"] = {"p50": float(np.percentile(held, 50)), "p99": float(np.percentile(held, 99)),
                                 "max": float(held.max()), "total_s": float(held.sum() * 1e-3)}
        return r


class Px4SimShell:
    """Socket and clock around a :class:`Px4SimLink` (blocking ``select`` loop, one peer)."""

    def __init__(self, link: Px4SimLink, ep: TcpEndpoint, *, realtime: bool = False, speed: float = 1.0,
                 timeout_s: float = 10.0, startup_timeout_s: float = 120.0, stall_s: float = 1.0,
                 linger_s: float = 30.0, gcs: GcsPort | None = None, log=sys.stderr) -> None:
        self.link, self.ep = link, ep
        self.gcs = gcs
        self.realtime, self.speed = realtime, speed
        self.timeout_s, self.startup_timeout_s = timeout_s, startup_timeout_s
        self.stall_s, self.linger_s = stall_s, linger_s
        self.log = log
        self.tcp: TcpLink | None = None
        self.t_connect = math.nan
        self.t_first_reply = math.nan
        self.t_start = math.nan
        self.t_done = math.nan
        self.latency_us: list[float] = []    # lockstep: last frame sent → its reply [µs]
        self.stop_reason: str | None = None
        self._sent_at = math.nan
        self._stop = False

    def say(self, msg: str) -> None:
        print(f"sim: {msg}", file=self.log, flush=True)

    # -- I/O -------------------------------------------------------------------------------
    def _accept(self, srv) -> None:
        deadline = _clock() + self.startup_timeout_s
        while not self._stop:
            left = deadline - _clock()
            if left <= 0:
                raise Px4Failed(f"no PX4 connected to {self.ep} in {self.startup_timeout_s:g} s")
            r, _, _ = select.select([srv], [], [], min(left, 0.2))
            if r:
                try:
                    conn, peer = srv.accept()
                except BlockingIOError:
                    continue
                self.tcp = TcpLink(conn, peer)
                self.t_connect = _clock()
                self.say(f"PX4 connected from {peer[0]}:{peer[1]}")
                return
        raise _Stop

    def _send(self, frames: list[bytes]) -> None:
        for f in frames:
            self.tcp.sendto(f)
        self._sent_at = _clock()

    def _pump(self, until: float) -> None:
        """Read PX4's frames until ``until`` [perf_counter s] or until the current step is
        answered (lockstep); flush what the socket did not take."""
        link, tcp = self.link, self.tcp
        while not self._stop:
            if tcp.unsent:
                tcp.flush()
            while tcp.pending:
                self._take(tcp.recvfrom()[0])
            if link.answered and not self.realtime and link.lockstep_ready:
                return
            left = max(0.0, until - _clock())   # behind schedule: still read what has come
            w = [tcp.sock] if tcp.unsent else []
            r, _, _ = select.select([tcp.sock], w, [], left)
            if not r and left == 0.0:
                return
            if tcp.hung_up:
                raise Px4Failed(f"PX4 ({tcp.peer[0]}:{tcp.peer[1]}) closed the connection")
            if r:
                try:
                    frame, _ = tcp.recvfrom()
                except BlockingIOError:
                    continue
                except ConnectionError as exc:
                    raise Px4Failed(str(exc)) from None
                self._take(frame)
            if _clock() >= until:
                return
        raise _Stop

    def _take(self, frame: bytes) -> None:
        if self.link.receive(frame):
            now = _clock()
            if not self.realtime and self.link.answered:
                self.latency_us.append((now - self._sent_at) * 1e6)
            if math.isnan(self.t_first_reply):
                self.t_first_reply = now
                self.say(f"first HIL_ACTUATOR_CONTROLS at t = {self.link.wire_us * 1e-6:.3f} s "
                         f"({now - self.t_connect:.2f} s after connect): lockstep"
                         if not self.realtime else "first HIL_ACTUATOR_CONTROLS")

    # -- loop ------------------------------------------------------------------------------
    def _loop(self) -> None:
        link = self.link
        period = link.period_us * 1e-6
        t0 = _clock()
        last_reply = t0
        while not link.done and not self._stop:
            self._send(link.frames())
            was_flying = link.flying
            if self.realtime or not link.lockstep_ready:
                due = t0 + (link.n + 1) * period / (self.speed if self.realtime else 1.0)
                self._pump(due)
            else:
                self._pump(self._sent_at + self.stall_s)
                if not link.answered:
                    if _clock() - last_reply > self.timeout_s:
                        raise Px4Failed(f"no HIL_ACTUATOR_CONTROLS from PX4 for {self.timeout_s:g} s "
                                        f"(step at t = {link.wire_us * 1e-6:.3f} s)")
                    self.say(f"no reply to the step at t = {link.wire_us * 1e-6:.3f} s in {self.stall_s:g} s: "
                             f"going on with the controls held")
            if link.answered:
                last_reply = _clock()
            if not link.flying and _clock() - t0 > self.startup_timeout_s:
                raise Px4Failed(self._not_started())
            if self.gcs is not None and link.lockstep_ready:
                self.gcs.turn(link.wire_us * 1e-6, self.log)
            link.step()
            if link.flying and not was_flying:
                self.t_start = _clock()
                self.say(f"PX4 armed: the flight starts at t = {link.started_after_s:.3f} s "
                         f"(held level flight until then), {link.core.steps} steps")
        self.t_done = _clock()

    def _not_started(self) -> str:
        link = self.link
        if not link.lockstep_ready:
            return f"PX4 sent no HIL_ACTUATOR_CONTROLS in {self.startup_timeout_s:g} s"
        return (f"PX4 did not arm in {self.startup_timeout_s:g} s of wall time ({link.wire_us * 1e-6:.1f} s "
                f"simulated, {link.replies} replies): the harness arms it (a GCS heartbeat, then "
                f"MAV_CMD_COMPONENT_ARM_DISARM on its MAVLink port)" + self._gcs_state())

    def _gcs_state(self) -> str:
        if self.gcs is None:
            return ""
        gs = self.gcs.turns.gs
        return f"; ground station: phase {gs.phase}, PX4 said {[s for _, s in gs.statustext[-3:]]}"

    def _linger(self) -> None:
        """After the flight: keep the connection (PX4 must not find it closed) until PX4 closes
        it, ``linger_s`` passes or a signal comes; PX4's frames are read and dropped."""
        deadline = _clock() + self.linger_s
        tcp = self.tcp
        while not self._stop and _clock() < deadline:
            r, _, _ = select.select([tcp.sock], [], [], min(0.2, max(0.0, deadline - _clock())))
            if r:
                try:
                    tcp.recvfrom()
                except BlockingIOError:
                    continue
                except ConnectionError:
                    return

    def run(self) -> None:
        def on_signal(signum, _frame):
            self._stop = True
            self.stop_reason = signal.Signals(signum).name

        old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
        srv = listen(self.ep)
        try:
            host, port = srv.getsockname()[:2]
            self.say(f"PX4 SITL simulator listening on tcpin:{host}:{port} ({endpoints.exposure(host)}), "
                     f"{'real time' if self.realtime else 'lockstep'}, HIL_SENSOR every "
                     f"{self.link.period_us} µs")
            try:
                self._accept(srv)
            finally:
                srv.close()                  # one peer: nothing else may connect
            self._loop()
            if self.link.done:
                self.say(f"flight flown ({self.link.core.k} steps); waiting for PX4 to close the link")
                self._linger()
        except _Stop:
            pass
        finally:
            if math.isnan(self.t_done):
                self.t_done = _clock()
            for s, h in old.items():
                signal.signal(s, h)
            if self.tcp is not None:
                self.tcp.close()

    def report(self) -> dict:
        link = self.link
        lat = np.array(self.latency_us)
        wall = self.t_done - self.t_start if not math.isnan(self.t_start) else math.nan
        flown_s = link.core.k * link.period_us * 1e-6 if link.core is not None else 0.0
        r = {"mode": "px4-sitl", "lockstep": not self.realtime, "endpoint": str(self.ep),
             "stopped_by": self.stop_reason, "steps": link.core.k if link.core else 0,
             "started_after_s": link.started_after_s, "flight_wall_seconds": wall,
             "real_time_factor": flown_s / wall if wall and wall > 0 else None,
             "wire_real_time_factor": (link.wire_us * 1e-6 / (self.t_done - self.t_connect)
                                       if self.t_done > self.t_connect else None),
             "px4_link": link.report(), "tcp": None if self.tcp is None else self.tcp.report()}
        if lat.size:
            r["reply_latency_us"] = {"p50": float(np.percentile(lat, 50)), "p90": float(np.percentile(lat, 90)),
                                     "p99": float(np.percentile(lat, 99)), "max": float(lat.max()),
                                     "mean": float(lat.mean()), "n": int(lat.size)}
        if link.core is not None:
            r.update(link.core.control_age_report())
        if self.gcs is not None:
            r["gcs"] = self.gcs.report()
        return r


def run_px4_sim(sc: Scenario, hil_spec: str, channel_map: Px4ChannelMap, *, realtime: bool = False,
                speed: float = 1.0, sensor_rate_hz: float = 250.0, gps_rate_hz: float | None = None,
                timeout_s: float = 10.0, startup_timeout_s: float = 120.0, stall_s: float = 1.0,
                linger_s: float = 30.0, out_dir: str | None = None, allow_remote: bool = False,
                sysid: int = hil.SIM_SYSID, gcs_port: int | None = None, px4_instance: int = 0) -> int:
    """Be PX4 SITL's simulator on ``hil_spec`` (``tcpin:HOST:PORT``) to the end of the
    scenario; the exit status (0 flown, 1 PX4 failed or the flight diverged)."""
    ep = endpoints.parse(hil_spec)
    if not isinstance(ep, TcpEndpoint):
        raise endpoints.EndpointError(f"--px4-sitl needs a TCP server endpoint (tcpin:HOST:PORT), not {hil_spec}")
    endpoints.check_endpoint("sim: PX4 SITL link", ep, allow_remote)
    sensors = sc.sensors
    if gps_rate_hz is not None:
        sensors = dataclasses.replace(sensors, gps=sensors.gps.replace(rate_hz=gps_rate_hz))
    sc = sc.with_rate(sensor_rate_hz)
    warm_up(sc, sensors, channel_map)
    link = Px4SimLink(sc, channel_map, sensors=sensors, sysid=sysid)
    gs = gcs = None
    if gcs_port is not None:
        gs = GroundStation(tuple((c.t_s, c.altitude_m) for c in sc.commands), sc.geodesy.heading_rad,
                           px4_instance + 1)
        gcs = GcsPort(GcsTurns(gs, lockstep=not realtime), gcs_port,
                      Path(out_dir) / "gcs.tlog" if out_dir else None)
    shell = Px4SimShell(link, ep, realtime=realtime, speed=speed, timeout_s=timeout_s,
                        startup_timeout_s=startup_timeout_s, stall_s=stall_s, linger_s=linger_s, gcs=gcs)
    status = 0
    try:
        shell.run()
    except Px4Failed as exc:
        shell.say(f"ERROR: {exc}")
        status = 1
    finally:
        if gcs is not None:
            gcs.close()
    report = shell.report()
    if out_dir and gs is not None:
        Path(out_dir, "gcs_events.json").write_text(json.dumps(
            {"events": gs.events, "statustext": gs.statustext}, indent=1, default=str) + "\n")
    if out_dir:
        hist = link.core.flown() if link.core is not None else np.zeros((0, hc.N_SIM))
        rundir.write_simulator_run(out_dir, hist, report)
    core = link.core
    if core is not None and core.diverged:
        status = status or 1
    if core is None or not core.done:
        status = status or 1
    lk = report["px4_link"]
    shell.say(f"PX4 flight: {report['steps']} steps, started after {lk['started_after_s']} s, replies "
              f"{lk['replies']} ({lk['replies_armed']} armed), stalls {lk['reply_stalls']}, sent {lk['sent']}")
    return status


__all__ = ["run_px4_sim", "Px4SimShell", "Px4Failed"]
