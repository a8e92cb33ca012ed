"""Failsafes, each asserted on its behaviour: the stale-stream timeout fires at the configured
time, the trim output is held, recovery re-initialises from the measured state without an
output jump, a lockstep stall changes nothing, a restarted autopilot resumes the flight,
and a NaN or a diverging state inside the controller never reaches the actuator.

Core-level tests are sans-IO with literal times (the wall clock of a real-time run is
stood in for by the simulation time, speed 1); the process restart is an e2e test.
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import threading

import numpy as np
import pytest
from conftest import cli, took

from autopilot import signals as sig
from autopilot.controller import ControllerKind, ControllerParams
from autopilot.core import AutopilotCore, Fault, trim_elevator_rad
from autopilot.estimator import path_angle
from autopilot.laws import eso as eso_backstepping
from sitl import scenario
from sitl.flight import in_process, launcher
from sitl.flight.tracking import ideal_reference
from sitl.link import hil
from sitl.link.hil import Drop
from sitl.simulator import SimulatorCore
from telemetry import rundir

R2D = 180.0 / math.pi
#: Bound on the elevator's change per 1 ms step through a recovery [deg]; the law's own
#: start-up from a cold state moves it by up to 2.5 deg in one step without the fade.
MAX_RECOVERY_STEP_DEG = 0.2
#: Bound on |h − h_d| after joining the climb at t = 10 s [m]: 0.076 m measured with the
#: reference resumed on the schedule (1.1 m when it restarted at rest at the measured altitude).
JOIN_ERROR_M = 0.15


def _sc(duration_s: float):
    return dataclasses.replace(scenario.load(), duration_s=duration_s)


def _delta(frame: bytes, cmap) -> float:
    f = hil.decode(frame)
    return float(hil.controls_to_actuators(np.array(f.fields[2:18], dtype=float), cmap)[0])


class RealTime:
    """Both cores on the real-time protocol in memory; wall time = simulation time (speed 1)."""

    def __init__(self, duration_s: float, kind: ControllerKind = ControllerKind.ESO, **ap_kw) -> None:
        self.sc = _sc(duration_s)
        self.T = self.sc.period_us * 1e-6
        self.sim = SimulatorCore(self.sc, lockstep=False)
        self.ap = AutopilotCore(ControllerParams(kind=kind), self.sc, lockstep=False, **ap_kw)
        self.sent: list[float] = []      # elevator of every frame the autopilot sent [rad]

    def tick(self, states: bool = True, actuators: bool = True) -> None:
        """One period: state out / reply back (if that direction is up), timer, plant step."""
        t = self.sim.k * self.T
        if states:
            reply = self.ap.receive(self.sim.state_frame(), t)
            assert reply is not None
            self.sent.append(_delta(reply, self.ap.cmap))
            if actuators:
                assert took(self.sim, reply)
        trim = self.ap.handle_timer(t)
        if trim is not None:
            self.sent.append(_delta(trim, self.ap.cmap))
            if actuators:                # a re-sent trim is a duplicate for the simulator
                self.sim.receive(trim)
        self.sim.advance_holding()

    def fly_until(self, t_s: float, **kw) -> None:
        while self.sim.k * self.T < t_s - 1e-9 and not self.sim.done:
            self.tick(**kw)


# ---------------------------------------------------------------- stale state stream

def test_stale_timeout_fires_at_the_configured_time_and_holds_trim():
    rt = RealTime(5.0, stale_timeout_s=0.25)
    rt.fly_until(2.0)
    ap, sim = rt.ap, rt.sim
    assert [e.split(":")[0] for e in ap.pop_events()] == ["engaging"]   # real time engages the law
    t_last = 1.999                                   # wall time of the last state
    assert ap.last_rx_s == pytest.approx(t_last, abs=1e-12)
    assert ap.get_timer() == pytest.approx(t_last + 0.25, abs=1e-12)
    assert ap.handle_timer(t_last + 0.2499) is None and not ap.stale
    trim = ap.handle_timer(t_last + 0.25)
    assert trim is not None and ap.stale and ap.stale_events == 1
    events = ap.pop_events()
    assert len(events) == 1 and "stale" in events[0] and "trim" in events[0]
    # the trim frame: trim elevator, fixed effectors as scheduled, newer than the last state
    f = hil.decode(trim)
    assert f.fields[0] == ap.last_time_usec + 1
    u = hil.controls_to_actuators(np.array(f.fields[2:18], dtype=float), ap.cmap)
    assert u[0] == pytest.approx(trim_elevator_rad(rt.sc), abs=1e-7)
    assert list(u[1:]) == pytest.approx([rt.sc.delta2_rad, rt.sc.delta3_rad, rt.sc.throttle], abs=1e-7)
    assert abs(u[0]) < 2 * math.pi / 180            # a level-flight trim, about -0.6 deg
    # a real-time simulator that flew on holding the last actuator takes it, and holds it
    for _ in range(300):
        sim.advance_holding()
    held = sim.held
    assert took(sim, trim)
    sim.advance_holding()
    assert sim.u[0] == pytest.approx(u[0], abs=0) and sim.late == 1
    for _ in range(10):
        sim.advance_holding()
    assert sim.held == held + 10 and sim.u[0] == u[0]
    # while stale it is sent again every timeout, not more often, and counted once
    assert ap.handle_timer(t_last + 0.49) is None
    again = ap.handle_timer(t_last + 0.50)
    assert again is not None and _delta(again, ap.cmap) == pytest.approx(u[0], abs=1e-7)
    assert ap.stale_events == 1
    assert ap.failsafe_report()["stale"] is True


def test_lockstep_stale_is_reported_but_sends_nothing_and_changes_nothing():
    sc = _sc(3.0)
    ref = in_process.fly(sc)
    sim, ap = SimulatorCore(sc), AutopilotCore(ControllerParams(), sc, stale_timeout_s=0.25)
    t = 0.0
    while not sim.done:
        if sim.k == 1500:
            delayed = ap.receive(sim.state_frame(), t)   # the reply is held up in the network;
            t += 10.0                                    # the simulator waits (lockstep)
            assert ap.handle_timer(t) is None and ap.stale and ap.get_timer() is None
            again = ap.receive(sim.state_frame(), t)     # its re-send: a repeat, answered alike
            assert again == delayed and ap.repeats == 1 and not ap.stale
            assert took(sim, again)
            assert not took(sim, delayed) and sim.duplicates == 1   # the late copy: benign
            continue
        reply = ap.receive(sim.state_frame(), t)
        assert took(sim, reply)
        t += 1e-4
    assert not ap.stale and ap.stale_events == 1 and ap.reinits == 0
    assert np.array_equal(sim.flown(), ref.sim) and np.array_equal(ap.history(), ref.ap)


# ---------------------------------------------------------------- recovery

@pytest.mark.parametrize("t_out", [10.0, 20.0])     # in the climb, and nearly level
@pytest.mark.parametrize("kind", list(ControllerKind))
def test_recovery_after_a_1s_outage_reinitialises_from_measurement_without_a_jump(kind, t_out):
    rt = RealTime(t_out + 10.0, kind=kind, stale_timeout_s=0.25)
    rt.fly_until(t_out)
    n_before = len(rt.sent)
    rt.fly_until(t_out + 1.0, states=False)          # simulator → autopilot link down 1 s
    assert rt.ap.stale and rt.ap.stale_events == 1
    trim = trim_elevator_rad(rt.sc)
    assert rt.sent[n_before:] == pytest.approx([trim] * 4, abs=1e-7)   # trim at 0.25, 0.5, 0.75, 1.0 s
    rt.ap.pop_events()
    state = hil.decode(rt.sim.state_frame()).fields
    i_first = len(rt.sent)
    rt.tick()                                        # states resume
    ap = rt.ap
    assert not ap.stale and ap.reinits == 1
    assert any("re-initialised from the measured state" in e for e in ap.pop_events())
    row = ap.rows[-1]
    # estimator re-initialised from the measured state, not carried over from 1 s ago
    assert row[sig.H_EST] == state[9] * 1e-3
    if kind == ControllerKind.ESO:
        assert row[sig.MU_EST] == path_angle(state[10] * 1e-2, state[11] * 1e-2, state[12] * 1e-2)
    # no output jump: the first reply is the held trim, then a bounded fade to the law
    assert rt.sent[i_first] == pytest.approx(trim, abs=1e-7)
    rt.fly_until(t_out + 10.0)
    assert not rt.sim.diverged and rt.sim.k == rt.sc.steps
    steps = np.abs(np.diff(np.array(rt.sent[i_first - 1:]))) * R2D
    assert steps.max() <= MAX_RECOVERY_STEP_DEG
    # and it flies again: tracking its (restarted) reference within 1 cm at the end
    ap_h_d = np.array([r[sig.H_D] for r in ap.rows[-2000:]])
    h = rt.sim.flown()[-2000:, 1]
    assert np.max(np.abs(h - ap_h_d)) < 0.1


def test_lost_states_keep_the_reference_on_the_simulation_clock():
    rt = RealTime(12.0)
    lost = 0
    while not rt.sim.done:                           # every 5th state lost from 1 s to 10 s
        drop = 1000 <= rt.sim.k < 10000 and rt.sim.k % 5 == 0
        lost += drop
        rt.tick(states=not drop)
    ap = rt.ap
    assert ap.reinits == 0 and lost == 1800
    ideal = ideal_reference(rt.sc, ap.params)
    got = np.array([r[sig.H_D] for r in ap.rows])
    at = np.array(ap.times_us) // rt.sc.period_us
    assert np.max(np.abs(got - ideal[at])) < 1e-9    # h_d(t) as if no state had been lost
    e = rt.sim.flown()[:, 1] - ideal
    assert np.max(np.abs(e[2000:])) < 0.02


def test_joining_a_flight_in_progress_fades_in_from_trim():
    """A restarted autopilot (a fresh core) answering a lockstep re-send mid-flight."""
    sc = _sc(20.0)
    sim, ap = SimulatorCore(sc), AutopilotCore(ControllerParams(), sc)
    while sim.k < 10000:
        assert took(sim, ap.receive(sim.state_frame()))
    last = ap.rows[-1][sig.DELTA1]
    new = AutopilotCore(ControllerParams(), sc)
    deltas = [last]
    while not sim.done:
        assert took(sim, new.receive(sim.state_frame()))
        deltas.append(new.rows[-1][sig.DELTA1])
    assert new.reinits == 1 and not sim.diverged and sim.k == sc.steps
    trim = trim_elevator_rad(sc)
    assert deltas[1] == pytest.approx(trim, abs=1e-12)
    steps = np.abs(np.diff(deltas)) * R2D
    assert steps[0] == pytest.approx(abs(last - trim) * R2D)   # the one step: last output → trim
    assert steps[1:].max() <= MAX_RECOVERY_STEP_DEG
    # its reference is the scenario's at the state's time (autopilot.rejoin), not one restarted
    # at rest at the measured altitude, which the aircraft climbing at ~4 m/s overshot by 1.1 m
    ideal = ideal_reference(sc, new.params)[10000:]
    assert np.array_equal(new.history()[:, sig.H_D], ideal)
    e = sim.flown()[10000:, 1] - ideal
    assert np.max(np.abs(e)) < JOIN_ERROR_M and np.max(np.abs(e[3000:])) < 0.01


# ---------------------------------------------------------------- numerical guard

def _lockstep_pair(duration_s: float, **kw):
    sc = _sc(duration_s)
    return sc, SimulatorCore(sc, **kw), AutopilotCore(ControllerParams(), sc)


@pytest.mark.parametrize("poison, fault", [
    (lambda ap: ap.s_ctrl.__setitem__(eso_backstepping.S_ESO_Q + 2, math.nan), Fault.NON_FINITE),
    (lambda ap: ap.s_ctrl.__setitem__(eso_backstepping.S_FT_TH, math.inf), Fault.NON_FINITE),
    (lambda ap: ap.s_ctrl.__setitem__(eso_backstepping.S_ESO_MU + 2, 1e12), Fault.DIVERGED),
    (lambda ap: ap.s_est.__setitem__(0, ap.s_est[0] + 1000.0), Fault.DIVERGED),
])
def test_nan_or_diverging_state_inside_the_controller_never_reaches_the_actuator(poison, fault):
    sc, sim, ap = _lockstep_pair(15.0)
    while sim.k < 5000:
        sim.receive(ap.receive(sim.state_frame()))
    held = ap.rows[-1][sig.DELTA1]
    poison(ap)
    reply = ap.receive(sim.state_frame())
    assert reply is not None
    f = hil.decode(reply)
    assert all(math.isfinite(c) and abs(c) <= 1.0 for c in f.fields[2:18])
    assert _delta(reply, ap.cmap) == pytest.approx(held, abs=1e-7)   # the last sound output
    assert ap.fault == fault and ap.faults[fault] == 1
    assert ap.failsafe_report()["fault"] == fault.name.lower()
    assert any("FAULT" in e for e in ap.pop_events())
    assert np.all(np.isfinite(ap.rows[-1]))
    assert took(sim, reply)
    deltas = [held]
    while not sim.done:
        sim.receive(ap.receive(sim.state_frame()))
        deltas.append(ap.rows[-1][sig.DELTA1])
    rows = ap.history()
    assert np.all(rows[5000:, sig.FAULT] == float(fault)) and np.all(rows[:5000, sig.FAULT] == 0)  # latched
    assert np.all(np.isfinite(rows)) and not sim.diverged and sim.k == sc.steps
    assert ap.faults[fault] == 1                     # re-initialised once, then sound again
    lim = hil.ChannelMap().elevator_limit_rad
    assert np.all(np.abs(rows[:, sig.DELTA1]) <= lim)
    assert np.max(np.abs(np.diff(deltas))) * R2D <= MAX_RECOVERY_STEP_DEG


def test_output_is_clamped_to_the_effector_limits():
    sc = _sc(2.0)
    cmap = hil.ChannelMap(elevator_limit_rad=0.02)   # narrower than the law's own 25 deg limit
    sim = SimulatorCore(sc, channel_map=cmap)
    ap = AutopilotCore(ControllerParams(), sc, channel_map=cmap)
    clamped = 0
    while not sim.done:
        reply = ap.receive(sim.state_frame())
        c = hil.decode(reply).fields[2:18]
        assert all(abs(v) <= 1.0 for v in c)
        assert abs(ap.rows[-1][sig.DELTA1]) <= 0.02
        clamped += abs(ap.rows[-1][sig.DELTA1]) == 0.02
        sim.receive(reply)
    assert clamped > 0 and ap.fault == Fault.NONE


# ---------------------------------------------------------------- the simulator's side

def test_real_time_simulator_holds_the_last_actuator_and_takes_the_newest_reply():
    sc = _sc(2.0)
    sim, ap = SimulatorCore(sc, lockstep=False), AutopilotCore(ControllerParams(), sc, lockstep=False)
    replies = []
    for _ in range(5):
        replies.append(ap.receive(sim.state_frame()))
        sim.advance_holding()
    assert sim.held == 5 and sim.replies == 0        # nothing arrived: five held periods
    assert took(sim, replies[3])                   # a late reply (step 3 at step 5): taken
    assert sim.late == 1 and sim.fresh
    assert not took(sim, replies[3]) and sim.duplicates == 1          # the same again: benign
    assert not took(sim, replies[1]) and sim.last_drop is Drop.STALE_TIME   # older: refused
    future = hil.encode_hil_actuator_controls(sim.t_us + 1000, [0.0] * 16, 0, 0, 0,
                                              hil.AUTOPILOT_SYSID, hil.AUTOPILOT_COMPID)
    assert not took(sim, future) and sim.last_drop is Drop.STALE_TIME
    u = sim.u.copy()
    sim.advance_holding()
    assert sim.held == 5                             # this period flew the late reply
    sim.advance_holding()
    assert sim.held == 6 and np.array_equal(sim.u, u)


# ---------------------------------------------------------------- restarting the process

@pytest.mark.e2e
def test_restarting_the_autopilot_mid_flight_in_lockstep_resumes_the_flight(tmp_path, procs, env):
    duration = 30.0
    port = launcher.free_udp_port()
    dur = ["--duration", repr(duration)]

    def autopilot(out):
        p = subprocess.Popen(cli("autopilot", "--hil", f"udpin:127.0.0.1:{port}", "--out", str(out), *dur),
                             stderr=subprocess.DEVNULL, env=env)
        procs.append(p)
        return p

    ap1 = autopilot(tmp_path / "ap1")
    sim = subprocess.Popen(cli("sim", "--hil", f"udpout:127.0.0.1:{port}", "--out", str(tmp_path / "sim"),
                               "--timeout", "90", *dur), stderr=subprocess.PIPE, text=True, env=env)
    procs.append(sim)
    lines: list[str] = []
    at10 = threading.Event()

    def follow():
        for line in sim.stderr:
            lines.append(line)
            if "sim t=   10.0" in line:
                at10.set()
    threading.Thread(target=follow, daemon=True).start()
    assert at10.wait(180), "".join(lines[-10:])
    ap1.kill()                                       # the autopilot process dies mid-flight
    ap1.wait(timeout=10)
    ap2 = autopilot(tmp_path / "ap2")                # and is started again on the same port
    assert sim.wait(timeout=300) == 0, "".join(lines[-10:])
    ap2.terminate()
    assert ap2.wait(timeout=30) == 0
    rep = json.loads((tmp_path / "sim" / "sim_report.json").read_text())
    assert rep["steps"] == int(duration * 1000) and rep["resends"] >= 1
    assert any("waiting for HIL_ACTUATOR_CONTROLS" in ln for ln in lines)
    _, simh = rundir.read_sim(tmp_path / "sim")
    _, ap1h, _ = rundir.read_autopilot(tmp_path / "ap1") if (tmp_path / "ap1" / rundir.AP_FILE).exists() \
        else (None, None, None)
    assert ap1h is None                              # killed: it wrote nothing
    _, ap2h, _ = rundir.read_autopilot(tmp_path / "ap2")
    n2 = len(ap2h)                                   # lockstep: one row per step, to the end
    assert 10_000 <= simh.shape[0] - n2 < 25_000
    e = simh[-n2:, 1] - ap2h[:, sig.H_D]             # it flew on, tracking its reference
    assert np.max(np.abs(e)) < JOIN_ERROR_M and np.max(np.abs(e[3000:])) < 0.01
    assert np.max(np.abs(np.diff(simh[-n2:, 6]))) * R2D <= MAX_RECOVERY_STEP_DEG   # applied elevator


def test_held_fading_and_fault_replies_are_framed_once_by_the_compiled_step(monkeypatch):
    """Engagement hold and fade (real time), a re-initialisation after a dropout and a fault's
    held output: each reply is the compiled step's frame, never framed again in Python, and
    carries the elevator the history says was sent."""
    import autopilot.core as core_mod

    def no_second_framing(*a, **k):
        raise AssertionError("a reply was framed again outside the compiled step")

    monkeypatch.setattr(core_mod.hil, "encode_hil_actuator_controls", no_second_framing)
    sc = dataclasses.replace(scenario.load(), duration_s=3.0)
    sim, ap = SimulatorCore(sc, lockstep=False), AutopilotCore(ControllerParams(), sc, lockstep=False)
    held = faded = 0
    while not sim.done:
        k, t = sim.k, sim.k * sc.period_us * 1e-6
        state = sim.state_frame()
        if 1000 <= k < 1400:                                   # a dropout: re-initialised after it
            sim.advance_holding()
            continue
        if k == 2500:                                          # 400 m off: the guard's fault
            f = list(hil.decode(state).fields)
            f[hil.HS_ALT] += 400_000
            state = hil.encode_hil_state(tuple(f), k, hil.SIM_SYSID, hil.SIM_COMPID)
        hold, fade = ap.failsafe.hold_left, ap.failsafe.fade_left
        reply = ap.receive(state, t)
        held += bool(hold)
        faded += bool(fade) and not hold
        code, _, controls = hil.decode_controls(reply, hil.AUTOPILOT_SYSID, hil.AUTOPILOT_COMPID)
        sent = hil.controls_to_actuators(controls, sim.cmap)
        assert sent[0] == pytest.approx(ap.rows[-1][sig.DELTA1], abs=1e-6)   # float32 on the wire
        sim.receive(reply)
        sim.advance_holding()
    assert ap.reinits == 2 and ap.faults[Fault.DIVERGED] == 1 and held > 0 and faded > 100
