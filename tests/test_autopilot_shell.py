"""autopilot.process: the shell's hot path (issue 10, item 1).

Real time answers the newest state of a wake-up only and never a superseded one; lockstep
answers one datagram per wake-up as before; ground-station work is done in turns, and a
state that arrives while a parameter list is being sent is answered before the list is done
(on the asyncio and the uvloop event loop); the warm-up leaves nothing to compile.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import subprocess
import sys

import pytest
import uvloop
from pymavlink.dialects.v20 import common as mav

from autopilot import ground_station as gs
from autopilot import process
from autopilot.controller import ControllerParams
from autopilot.core import AutopilotCore
from autopilot.process import AutopilotShell, DurationLog
from sitl import scenario
from sitl.link import endpoints, hil
from sitl.simulator import SimulatorCore

SIM = ("127.0.0.1", 40000)


class FakeSock:
    """What the shell reads (a list of datagrams, then BlockingIOError) and what it sends."""

    def __init__(self, datagrams) -> None:
        self.inbox = list(datagrams)
        self.sent: list[bytes] = []

    def recvfrom(self, size: int):
        if not self.inbox:
            raise BlockingIOError
        return self.inbox.pop(0), SIM

    def sendto(self, data: bytes, addr) -> None:
        self.sent.append(data)


def states(n: int, lockstep: bool = False) -> tuple[SimulatorCore, list[bytes]]:
    """n consecutive HIL_STATE frames of a real-time simulator holding its actuator."""
    sc = dataclasses.replace(scenario.load(), duration_s=max(1.0, (n + 1) * 1e-3))
    sim = SimulatorCore(sc, lockstep=lockstep)
    frames = []
    for _ in range(n):
        frames.append(sim.state_frame())
        sim.advance_holding()
    return sc, frames


def reply_times(sock: FakeSock) -> list[int]:
    """time_usec of the HIL_ACTUATOR_CONTROLS sent (not the TIMESYNC requests among them)."""
    return [f.fields[0] for b in sock.sent if (f := hil.decode(b)).msgid == hil.HIL_ACTUATOR_CONTROLS.msgid]


def test_real_time_answers_only_the_newest_state_of_a_wake_up():
    sc, frames = states(4)
    core = AutopilotCore(ControllerParams(), sc, lockstep=False)
    shell = AutopilotShell(core, endpoints.parse("udpin:127.0.0.1:0"), newest_only=True)
    junk = frames[0][:-1] + bytes([frames[0][-1] ^ 0xFF])          # bad CRC
    shell.hil_sock = FakeSock([frames[0]])
    shell.on_hil_readable()
    # a backlog (e.g. after a stall): three states, out of order, and a corrupt datagram
    shell.hil_sock = sock = FakeSock([frames[2], junk, frames[3], frames[1]])
    shell.on_hil_readable()
    assert reply_times(sock) == [3000]                  # the newest only, once
    assert shell.superseded == 2 and len(core.rows) == 2   # the superseded ones never stepped the law
    assert core.rejected[hil.Drop.BAD_CRC] == 1        # the corrupt one counted as before
    assert shell.reply_latency.n == 2 and core.last_time_usec == 3000   # the newest state stepped the law
    shell.hil_sock = sock = FakeSock([frames[2]])       # older than one answered: refused, not answered
    shell.on_hil_readable()
    assert reply_times(sock) == [] and core.rejected[hil.Drop.STALE_TIME] == 1


def test_real_time_from_sensors_answers_only_the_newest_sample_and_fuses_every_fix():
    sc = dataclasses.replace(scenario.load(), duration_s=1.0)
    sim = SimulatorCore(sc, lockstep=False, protocol=hil.Protocol.SENSORS)
    steps = []
    for _ in range(120):            # a GPS fix (10 Hz) at step 0 (before the first sample:
        #                             the INS has nothing to fuse it into) and at step 100
        steps.append(sim.frames())
        sim.advance_holding()
    core = AutopilotCore(ControllerParams(), sc, lockstep=False, protocol=hil.Protocol.SENSORS)
    shell = AutopilotShell(core, endpoints.parse("udpin:127.0.0.1:0"), newest_only=True)
    for k in range(99):             # flown as it comes, one sample a wake-up
        shell.hil_sock = FakeSock(steps[k])
        shell.on_hil_readable()
    assert core.gps_fixes == 0 and shell.superseded == 0
    assert shell.reply_latency.n == 98     # the first sample (reset bit) goes in order, unmeasured
    # a stall: samples 99..119 (and the fix of step 100 among them) wait; only the newest
    # sample is answered, late data never, and the fix is fused all the same
    shell.hil_sock = sock = FakeSock([f for k in range(99, 120) for f in steps[k]])
    shell.on_hil_readable()
    assert reply_times(sock) == [119_000]
    assert shell.superseded == 20 and core.gps_fixes == 1 and core.last_time_usec == 119_000
    assert core.gap_steps == 20     # the law stepped over the gap to the newest sample


def test_real_time_drains_at_most_hil_drain_max_datagrams_per_wake_up():
    sc, frames = states(process.HIL_DRAIN_MAX + 5)
    core = AutopilotCore(ControllerParams(), sc, lockstep=False)
    shell = AutopilotShell(core, endpoints.parse("udpin:127.0.0.1:0"), newest_only=True)
    shell.hil_sock = sock = FakeSock(frames)
    shell.on_hil_readable()
    assert reply_times(sock) == [(process.HIL_DRAIN_MAX - 1) * 1000] and len(sock.inbox) == 5
    shell.on_hil_readable()                             # the loop calls again: the rest
    assert reply_times(sock)[-1] == (len(frames) - 1) * 1000 and not sock.inbox


def test_lockstep_answers_every_datagram_one_per_wake_up():
    sc, frames = states(3, lockstep=True)
    core = AutopilotCore(ControllerParams(), sc)
    shell = AutopilotShell(core, endpoints.parse("udpin:127.0.0.1:0"))
    shell.hil_sock = sock = FakeSock(frames)
    shell.on_hil_readable()
    assert reply_times(sock) == [0] and len(sock.inbox) == 2
    shell.on_hil_readable()
    shell.on_hil_readable()
    assert reply_times(sock) == [0, 1000, 2000] and shell.superseded == 0 and shell.reply_latency.n == 3


def test_duration_log_grows_and_summarises_in_ms():
    log = DurationLog(16)
    for k in range(1, 1001):
        log.add(k * 1e-6)
    s = log.summary()
    assert s["n"] == 1000 and s["max"] == pytest.approx(1.0) and s["p50"] == pytest.approx(0.5005)
    assert s["p99"] == pytest.approx(0.99001) and s["p99.9"] == pytest.approx(0.999001)
    assert DurationLog().summary() == {"n": 0}


class FakeTransport:
    def __init__(self, log: list) -> None:
        self.log = log

    def sendto(self, data: bytes, addr) -> None:
        self.log.append(("gcs", mav.MAVLink(None).parse_buffer(data)[0].get_type()))


@pytest.mark.parametrize("loop_factory", [asyncio.new_event_loop, uvloop.new_event_loop], ids=["asyncio", "uvloop"])
def test_a_state_arriving_during_a_parameter_list_is_answered_before_the_list_is_done(loop_factory):
    import socket

    sc, frames = states(2)
    params = ControllerParams()
    core = AutopilotCore(params, sc, lockstep=False)
    station = gs.GroundStation(params, gs.GcsConfig())
    station.add_link("client", ("127.0.0.1", 9))
    log: list = []
    shell = AutopilotShell(core, endpoints.parse("udpin:127.0.0.1:0"), gcs=station, newest_only=True)
    shell.gcs_turn_budget_s = 0.0                      # one unit of work per turn: the order is exact
    shell.gcs_socks = [FakeTransport(log)]
    send_hil = shell._send_hil
    shell._send_hil = lambda frame, addr: (log.append(("hil", hil.decode(frame).fields[0])), send_hil(frame, addr))
    client = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    request = bytes(mav.MAVLink_param_request_list_message(1, 1).pack(client))

    async def run() -> None:
        loop = asyncio.get_running_loop()
        shell._loop = loop
        shell.gcs_ready = True
        shell.hil_sock = endpoints.udp_socket(shell.ep)
        loop.add_reader(shell.hil_sock.fileno(), shell.on_hil_readable)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sim:
            target = shell.hil_sock.getsockname()
            sim.sendto(frames[0], target)
            while not log:
                await asyncio.sleep(0.001)
            shell.on_gcs_datagram(0, request, ("127.0.0.1", 9))   # a client asks for the list ...
            sim.sendto(frames[1], target)                         # ... and the next state arrives
            for _ in range(200):
                await asyncio.sleep(0)
            loop.remove_reader(shell.hil_sock.fileno())
            shell.hil_sock.close()
            if shell._timer is not None:
                shell._timer.cancel()

    loop = loop_factory()
    try:
        loop.run_until_complete(run())
    finally:
        loop.close()
    params_sent = [i for i, e in enumerate(log) if e == ("gcs", "PARAM_VALUE")]
    assert len(params_sent) == len(params.parameter_table())       # the whole list went out ...
    answer = log.index(("hil", 1000))
    assert answer < params_sent[process.GCS_SEND_CHUNK]            # ... after the state was answered
    assert shell.gcs_turns.n > len(params_sent) // process.GCS_SEND_CHUNK   # in turns


def test_after_the_warm_up_nothing_a_flight_and_its_ground_stations_reach_compiles(tmp_path):
    # a fresh interpreter: warm up, then a real-time flight in memory with a ground station
    # that is asked for everything (the fuzz test's message mix) and the failsafe paths
    code = r'''
import dataclasses, json, sys
import numpy as np
from autopilot import ground_station as gs, process
from autopilot.controller import ControllerParams
from autopilot.core import AutopilotCore
from sitl import scenario
from sitl.simulator import SimulatorCore
from pymavlink.dialects.v20 import common as mav
sc = dataclasses.replace(scenario.load(), duration_s=2.0)
params = ControllerParams()
process.warm_up(sc, params, gs.GcsConfig(storage=True), signing=True)
from sitl.process import warm_up as warm_up_simulator   # the simulator below is warmed as its process warms it
warm_up_simulator(sc)                                    # (the autopilot's warm-up builds none, issue 23)
ready = process.numba_overloads()
from sitl.link.signing import Signing
key = bytes(range(32))
station = gs.GroundStation(params, gs.GcsConfig(storage=True), signing=Signing(key, unix_offset_s=1.7e9))
station.add_link("a", ("127.0.0.1", 9))
client = mav.MAVLink(None, srcSystem=250, srcComponent=1)
client.signing.secret_key, client.signing.sign_outgoing, client.signing.timestamp = key, True, 0
core = AutopilotCore(dataclasses.replace(params, link=params.link.replace(delay_ms=3.0)), sc, lockstep=False)
sim = SimulatorCore(sc, lockstep=False)
rng = np.random.default_rng(1)
msgs = [mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3), mav.MAVLink_param_request_list_message(1, 1),
        mav.MAVLink_param_set_message(1, 1, b"EMU_W1", 6.0, 9),
        mav.MAVLink_command_long_message(1, 1, 512, 0, 33, 0, 0, 0, 0, 0, 0),
        mav.MAVLink_command_long_message(1, 1, 511, 0, 74, 50000, 0, 0, 0, 0, 0),
        mav.MAVLink_command_int_message(1, 1, 0, 192, 0, 0, -1, 0, 0, 0, 473977420, 85455940, 352.0),
        mav.MAVLink_mission_request_list_message(1, 1, 0), mav.MAVLink_timesync_message(0, 7)]
now = 0.0
for k in range(sc.steps):
    frame = sim.state_frame()
    if 300 <= k < 305 or 500 <= k < 800:   # 5 ms without states: stepped through; 0.3 s:
        now += 1e-3                          # stale, trim frame, re-init, fade
        core.handle_timer(now)
        sim.advance_holding()
        continue
    sim.receive(core.receive(frame, now))
    for request in core.datagrams_to_send():   # TIMESYNC both ways, the predictor over 3 ms
        sim.receive(request, int(now * 1e9))
    for answer in sim.datagrams_to_send():
        core.receive(answer, now + 1e-4)
    sim.advance_holding()
    now += 1e-3
    if k % 50 == 0:
        snap = core.snapshot(now)
        m = msgs[int(rng.integers(len(msgs)))]
        client.signing.timestamp = max(client.signing.timestamp, int((now + 1.7e9 - 1420070400) * 1e5))
        station.receive_datagram(0, bytes(m.pack(client)), ("127.0.0.1", 9), now, snap)
        station.handle_timer(now, snap)
        while (ev := station.next_event()) is not None:
            if isinstance(ev, gs.ParamsChanged):
                core.set_params(ev.params)
        station.datagrams_to_send()
print(json.dumps({"late": sorted(k for k, n in process.numba_overloads().items() if n > ready.get(k, 0)),
                  "reinits": core.reinits, "rx": station.links[0].stats["rx_messages"],
                  "gap_steps": core.gap_steps, "timesync": core.link.report()["timesync_answers"]}))
'''
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["reinits"] >= 1 and out["rx"] > 30 and out["gap_steps"] >= 5 and out["timesync"] > 5  # the paths ...
    assert out["late"] == []                                # ... and none compiled after the warm-up


def test_the_warm_up_covers_the_predictor_at_a_low_rate():
    """At 80 Hz (a 115200-baud serial line's rate) a 3 ms warm-up delay predicted nothing, and
    the reference lead compiled in flight: a 0.4 s stall at start, measured."""
    code = r'''
import dataclasses, json
from autopilot import process
from autopilot.controller import ControllerParams
from autopilot.core import AutopilotCore
from sitl import scenario
from sitl.simulator import SimulatorCore
sc = dataclasses.replace(scenario.load(), duration_s=1.0).with_rate(80.0)
params = ControllerParams()
process.warm_up(sc, params)
from sitl.process import warm_up as warm_up_simulator   # the simulator below is warmed as its process warms it
warm_up_simulator(sc)                                    # (the autopilot's warm-up builds none, issue 23)
ready = process.numba_overloads()
core = AutopilotCore(dataclasses.replace(params, link=params.link.replace(delay_ms=25.0)), sc, lockstep=False)
sim = SimulatorCore(sc, lockstep=False)
now = 0.0
for k in range(sc.steps):
    sim.receive(core.receive(sim.state_frame(), now))
    sim.advance_holding()
    now += sc.period_us * 1e-6
print(json.dumps({"late": sorted(k for k, n in process.numba_overloads().items() if n > ready.get(k, 0)),
                  "periods": core.link_report()["predicted_periods"]}))
'''
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["periods"] == 2                 # the lead and the predictor ran ...
    assert out["late"] == []                   # ... and nothing compiled after the warm-up


def test_a_lockstep_flights_own_warm_up_leaves_nothing_it_reaches_to_compile():
    """A first run compiles only its flight's paths (lockstep, state mode, a UDP link): a
    lockstep flight with a ground station, a gap (re-initialised, faded back) and a
    parameter change compiles nothing after it."""
    code = r'''
import dataclasses, json
from autopilot import ground_station as gs, process
from autopilot.controller import ControllerParams
from autopilot.core import AutopilotCore
from sitl import scenario
from sitl.link import hil
from sitl.simulator import SimulatorCore
from pymavlink.dialects.v20 import common as mav
sc = dataclasses.replace(scenario.load(), duration_s=1.0)
params = ControllerParams()
process.warm_up(sc, params, gs.GcsConfig(), lockstep=True, protocol=hil.Protocol.STATE, serial=False)
from sitl.process import warm_up as warm_up_simulator
warm_up_simulator(sc, lockstep=True, serial=False)
ready = process.numba_overloads()
station = gs.GroundStation(params, gs.GcsConfig())
station.add_link("a", ("127.0.0.1", 9))
client = mav.MAVLink(None, srcSystem=250, srcComponent=1)
core, sim = AutopilotCore(params, sc), SimulatorCore(sc)
msgs = [mav.MAVLink_param_request_list_message(1, 1), mav.MAVLink_param_set_message(1, 1, b"BS_K3", 8.5, 9)]
for k in range(sc.steps):
    frame = sim.state_frame()
    if k == 500:     # a restarted autopilot joins the flight in progress: re-initialised, faded
        core = AutopilotCore(params, sc)
    sim.receive(core.receive(frame, k * 1e-3))
    if k % 100 == 0:
        snap = core.snapshot(k * 1e-3)
        station.receive_datagram(0, bytes(msgs[(k // 100) % 2].pack(client)), ("127.0.0.1", 9), k * 1e-3, snap)
        station.handle_timer(k * 1e-3, snap)
        while (ev := station.next_event()) is not None:
            if isinstance(ev, gs.ParamsChanged):
                core.set_params(ev.params)
        station.datagrams_to_send()
print(json.dumps({"late": sorted(k for k, n in process.numba_overloads().items() if n > ready.get(k, 0)),
                  "reinits": core.reinits, "steps": sim.k}))
'''
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["steps"] == 1000 and out["reinits"] >= 1    # the paths ...
    assert out["late"] == []                                # ... and none compiled after the warm-up
