"""The simulator core's timers (sans-IO, literal times): ``get_timer`` / ``handle_timer(now)``
own the lockstep re-send and the real-time tick policy (held controls, catch-up, slips), and
the process shell only feeds the core and sends what it hands out."""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from autopilot.controller import ControllerParams
from autopilot.core import AutopilotCore
from sitl import scenario
from sitl.link import hil
from sitl.pacing import Pacing
from sitl.simulator import SimulatorCore

ROOT = Path(__file__).resolve().parent.parent


def _sc(duration_s: float):
    return dataclasses.replace(scenario.load(), duration_s=duration_s)


def _t_us(frame: bytes) -> int:
    return hil.decode(frame).fields[0]


def test_lockstep_re_sends_an_unanswered_state_on_its_timer_and_a_reply_re_arms_it():
    sc = _sc(0.01)
    sim = SimulatorCore(sc, pacing=Pacing(resend_s=0.5))
    assert sim.get_timer() is None                        # nothing sent yet: no timer
    sim.start(10.0)
    (state,) = sim.datagrams_to_send()
    assert sim.get_timer() == 10.5 and sim.datagrams_to_send() == []
    sim.handle_timer(10.4)                                # early: nothing
    assert sim.datagrams_to_send() == [] and sim.pacer.resends == 0
    sim.handle_timer(10.5)
    assert sim.datagrams_to_send() == [state] and sim.pacer.resends == 1 and sim.get_timer() == 11.0
    ap = AutopilotCore(ControllerParams(), sc)
    sim.receive(ap.receive(state), 10.7)                  # the reply flies the period at once
    (nxt,) = sim.datagrams_to_send()
    assert sim.k == 1 and _t_us(nxt) == sc.period_us and sim.get_timer() == pytest.approx(11.2)
    sim.handle_timer(11.0)                                # the old deadline: moved on, nothing due
    assert sim.datagrams_to_send() == [] and sim.pacer.resends == 1


def test_real_time_ticks_fly_held_controls_on_the_core_clock_with_a_fake_now():
    """Before the first actuator: re-sends every 50 ms; the first actuator starts the clock
    at its arrival; each tick at t0 + (k + 1) T flies one period, on the newest actuator or
    a held one (counted, ageing); a handle_timer before the deadline does nothing."""
    sc = _sc(0.05)
    T = sc.period_us * 1e-6
    sim = SimulatorCore(sc, lockstep=False)
    ap = AutopilotCore(ControllerParams(), sc, lockstep=False)
    sim.start(10.0)
    (state,) = sim.datagrams_to_send()
    assert sim.get_timer() == pytest.approx(10.05)        # min(resend_s, 50 ms) before the clock
    sim.handle_timer(10.05)
    assert sim.datagrams_to_send() == [state] and sim.k == 0 and not sim.pacer.started
    sim.receive(ap.receive(state, 0.0), 10.07)            # the first actuator: the clock starts now
    (again,) = sim.datagrams_to_send()                    # the then-current state, once more
    assert _t_us(again) == 0 and sim.pacer.started and sim.get_timer() == pytest.approx(10.07 + T)
    sim.handle_timer(10.07 + 0.5 * T)                     # early: nothing flown
    assert sim.k == 0 and sim.datagrams_to_send() == []
    sim.handle_timer(sim.get_timer())                     # tick 0: the actuator that came
    (s1,) = sim.datagrams_to_send()
    assert sim.k == 1 and sim.held == 0 and _t_us(s1) == sc.period_us
    for k in (1, 2, 3):                                   # no reply: the actuator is held
        sim.handle_timer(sim.get_timer())
        assert sim.k == k + 1 and sim.held == k and len(sim.datagrams_to_send()) == 1
    assert sim.control_age_us[:4].tolist() == [0, 1000, 2000, 3000]
    # the same periods flown by the step itself, on the same actuators: the tick is that step
    ref = SimulatorCore(sc, lockstep=False)
    ref.receive(_first_reply(sc))                         # no clock given: stepped by hand
    for _ in range(4):
        ref.advance_holding()
    assert np.array_equal(ref.flown(), sim.flown())
    assert max(map(abs, sim.pacer.lateness_s)) < 1e-9     # each tick handled at its deadline


def _first_reply(sc) -> bytes:
    """The reply a fresh real-time autopilot core gives a fresh real-time simulator's first state."""
    sim = SimulatorCore(sc, lockstep=False)
    return AutopilotCore(ControllerParams(), sc, lockstep=False).receive(sim.state_frame(), 0.0)


def test_late_ticks_are_flown_back_to_back_and_a_stall_re_bases_the_clock():
    sc = _sc(0.2)
    T = sc.period_us * 1e-6
    sim = SimulatorCore(sc, lockstep=False, pacing=Pacing(max_catchup_s=0.02))
    sim.start(0.0)
    sim.receive(_first_reply(sc), 1.0)
    due = sim.get_timer()
    sim.handle_timer(due + 0.005)                         # 5 ms late: caught up, not re-based
    assert sim.pacer.catchup_ticks == 1 and sim.pacer.slips == 0
    assert sim.get_timer() == pytest.approx(due + T)      # already past: flown back to back
    assert sim.pacer.sim_ns(due + 0.005) == round((T + 0.005) * 1e9)   # the tick line's clock
    due = sim.get_timer()
    sim.handle_timer(due + 0.5)                           # a 0.5 s stall: a slip, the clock re-based
    assert sim.pacer.slips == 1 and sim.pacer.slipped_s == pytest.approx(0.5)
    assert sim.get_timer() == pytest.approx(due + 0.5 + T)
    assert sim.held == 1 and sim.k == 2                   # tick 0 flew the actuator that came


def test_a_byte_stream_sends_no_state_for_a_catch_up_tick_whose_successor_is_due():
    sc = _sc(0.2)
    T = sc.period_us * 1e-6
    sim = SimulatorCore(sc, lockstep=False, pacing=Pacing(skip_superseded=True))
    sim.start(0.0)
    sim.receive(_first_reply(sc), 1.0)
    sim.datagrams_to_send()
    sim.handle_timer(1.0 + 2.5 * T)                       # tick 0 late by 1.5 T: tick 1 due already
    assert sim.k == 1 and sim.datagrams_to_send() == [] and sim.pacer.states_skipped == 1
    sim.handle_timer(1.0 + 2.5 * T)                       # tick 1, on time enough: its state goes
    assert sim.k == 2 and len(sim.datagrams_to_send()) == 1


def test_a_finished_flight_wants_no_timer():
    sc = _sc(0.003)
    sim = SimulatorCore(sc, lockstep=False)
    sim.start(0.0)
    sim.receive(_first_reply(sc), 0.0)
    while sim.get_timer() is not None:
        sim.handle_timer(sim.get_timer())
    assert sim.done and sim.k == sc.steps and sim.held == sc.steps - 1


#: What the core decides about time and frames: the shell never calls these itself.
CORE_POLICY = {"advance_holding", "frames", "state_frame", "tick", "deadline", "sent", "sim_ns", "apply_controls"}


def test_the_process_shell_only_feeds_the_core():
    """sitl/process.py calls none of the core's step or pacing internals and reads no
    ``fresh``: the tick policy is the core's (this test fails if the shell takes it back)."""
    tree = ast.parse((ROOT / "sitl" / "process.py").read_text())
    shell = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "SimulatorShell")
    calls = {n.func.attr for n in ast.walk(shell) if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute)}
    reads = {n.attr for n in ast.walk(shell) if isinstance(n, ast.Attribute)}
    assert not calls & CORE_POLICY, calls & CORE_POLICY
    assert "fresh" not in reads and {"receive", "handle_timer", "get_timer", "datagrams_to_send"} <= calls


def test_the_shell_check_sees_a_shell_that_ticks_itself(tmp_path):
    """The check above on a small tree: a shell that steps the core on its own clock is found."""
    src = ("class SimulatorShell:\n    async def loop(self):\n        while not self.core.fresh:\n"
           "            pass\n        self.core.advance_holding()\n")
    shell = ast.parse(src).body[0]
    calls = {n.func.attr for n in ast.walk(shell) if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute)}
    reads = {n.attr for n in ast.walk(shell) if isinstance(n, ast.Attribute)}
    assert calls & CORE_POLICY == {"advance_holding"} and "fresh" in reads
