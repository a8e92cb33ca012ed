"""The simulator core's link side (sans-IO, literal times): TIMESYNC answers and the age of
the control flown in each period."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import took
from pymavlink.dialects.v20 import common as mavlink2

from autopilot.controller import ControllerParams
from autopilot.core import AutopilotCore
from sitl import scenario
from sitl.flight import in_process
from sitl.link import hil
from sitl.link.hil import Drop
from sitl.simulator import SimulatorCore

AP = (hil.AUTOPILOT_SYSID, hil.AUTOPILOT_COMPID)


def _sc(duration_s: float):
    return dataclasses.replace(scenario.load(), duration_s=duration_s)


def _request(ts1_ns: int, seq: int = 0) -> bytes:
    return hil.encode_timesync(0, ts1_ns, seq, *AP)


def _parse(frame: bytes):
    """Parsed by pymavlink (an independent codec)."""
    msgs = mavlink2.MAVLink(None).parse_buffer(frame)
    assert msgs is not None and len(msgs) == 1
    return msgs[0]


# ---------------------------------------------------------------- TIMESYNC

def test_timesync_request_is_answered_with_the_simulation_clock_and_ts1_echoed_exactly():
    sc = _sc(1.0)
    sim, ap = SimulatorCore(sc), AutopilotCore(ControllerParams(), sc)
    for _ in range(3):                                   # lockstep: simulation time is t_k
        assert took(sim, ap.receive(sim.state_frame()))
    ts1 = 2**62 + 12345                                  # past 2^53: a float64 would round it
    assert sim.datagrams_to_send() == [sim.state_frame()]   # the next state is due (and only once)
    assert not took(sim, _request(ts1, seq=9))
    assert sim.last_drop is None and sum(sim.rejected.values()) == 0 and sim.k == 3
    (answer,) = sim.datagrams_to_send()
    m = _parse(answer)
    assert m.get_type() == "TIMESYNC" and m.tc1 == 3 * sc.period_us * 1000 and m.ts1 == ts1
    assert (m.get_srcSystem(), m.get_srcComponent()) == (hil.SIM_SYSID, hil.SIM_COMPID)
    assert m.get_seq() == 3                              # the current state's number, not a new count
    assert sim.datagrams_to_send() == [] and sim.timesync_answered == 1
    # the autopilot's side of the link reads it as a TIMESYNC from its simulator
    code, _, v = hil.decode_state(answer, hil.SIM_SYSID, hil.SIM_COMPID)
    assert code == hil.TIMESYNC_CODE and v[0] == 3e6
    # real time: t_k before the clock starts; then the tick clock's continuous line at `now`
    rt, ap = SimulatorCore(sc, lockstep=False), AutopilotCore(ControllerParams(), sc, lockstep=False)
    rt.start(100.0)
    rt.receive(_request(4), 100.02)
    assert _parse(rt.datagrams_to_send()[0]).tc1 == 1            # t_0 = 0 ns, sent as 1 ns
    rt.receive(ap.receive(rt.state_frame(), 0.0), 100.5)         # the first actuator: the clock starts
    rt.datagrams_to_send()
    rt.receive(_request(5), 100.5 + 0.001_234_567)
    assert _parse(rt.datagrams_to_send()[0]).tc1 == 1_234_567


def test_timesync_at_time_zero_answers_1_ns_since_tc1_0_marks_a_request():
    sim = SimulatorCore(_sc(1.0))
    sim.receive(_request(77))
    sim.receive(_request(78), 3.0)                       # lockstep: t_k whatever the shell's clock
    assert [(_parse(a).tc1, _parse(a).ts1) for a in sim.datagrams_to_send()] == [(1, 77), (1, 78)]


def test_timesync_answers_and_strangers_are_not_answered():
    sim = SimulatorCore(_sc(1.0))
    assert not took(sim, hil.encode_timesync(5_000, 77, 0, *AP))     # an answer (tc1 != 0): ignored
    assert sim.last_drop is None and sum(sim.rejected.values()) == 0
    assert not took(sim, hil.encode_timesync(0, 77, 0, 42, 1))       # a request from another system
    assert sim.last_drop is Drop.WRONG_SOURCE and sim.rejected[Drop.WRONG_SOURCE] == 1
    assert sim.datagrams_to_send() == [] and sim.timesync_answered == 0


def test_lockstep_flight_is_bit_identical_with_timesync_requests():
    sc = _sc(2.0)
    ref = in_process.fly(sc)
    sim, ap = SimulatorCore(sc), AutopilotCore(ControllerParams(), sc)
    answers = 0
    sim.start(0.0)
    while not sim.done:
        (state,) = sim.datagrams_to_send()               # the core hands out each state once
        reply = ap.receive(state)
        if sim.k % 100 == 7:                             # ~10 Hz, between a state and its reply
            assert not took(sim, _request(sim.k))
            (a,) = sim.datagrams_to_send()
            assert ap.receive(a) is None                 # the autopilot ignores the answer today
            answers += 1
        assert took(sim, reply)
    assert answers == sim.timesync_answered == 20
    assert np.array_equal(sim.flown(), ref.sim) and np.array_equal(ap.history(), ref.ap)


def test_real_time_flight_is_bit_identical_with_timesync_requests():
    """Requests between a state, its reply and the tick change neither the actuator taken nor
    the state framed next."""
    sc = _sc(0.5)

    def fly(requests: bool) -> tuple[np.ndarray, list[bytes]]:
        sim, ap = SimulatorCore(sc, lockstep=False), AutopilotCore(ControllerParams(), sc, lockstep=False)
        states = []
        while not sim.done:
            t = sim.t_us * 1e-6
            states.append(sim.state_frame())
            reply = ap.receive(states[-1], t)
            if requests and sim.k % 3 == 0:                  # (tc1: t_k before the clock starts)
                sim.receive(_request(sim.k), t + 10e-9)
            sim.receive(reply, t)                            # the first one starts the clock at 0
            if requests and sim.k % 5 == 0:
                sim.receive(_request(sim.k), t + 900e-9)
            sim.advance_holding()
        return sim.flown(), states

    (h0, s0), (h1, s1) = fly(False), fly(True)
    assert np.array_equal(h0, h1) and s0 == s1


# ---------------------------------------------------------------- control age

def test_control_age_counts_periods_since_the_state_the_flown_actuator_answers():
    """Replies delivered by hand: the age of each period is known."""
    sc = _sc(1.0)
    T = sc.period_us
    sim, ap = SimulatorCore(sc, lockstep=False), AutopilotCore(ControllerParams(), sc, lockstep=False)
    replies = {}
    # deliver: period -> the reply (answering that state's step) taken before the tick
    # (1: step 0's reply again, a duplicate; 5..8 hold step 4's reply; 9: step 6's, late)
    plan = {0: 0, 1: 0, 3: 2, 4: 4, 9: 6}
    for k in range(12):
        replies[k] = ap.receive(sim.state_frame(), k * T * 1e-6)
        if k in plan:
            sim.receive(replies[plan[k]])
        sim.advance_holding()
    want_periods = [0, 1, 2, 1, 0, 1, 2, 3, 4, 3, 4, 5]
    assert sim.control_age_us[:12].tolist() == [a * T for a in want_periods]
    rep = sim.control_age_report()
    assert rep["control_age_periods"] == {"0": 2, "1": 3, "2": 2, "3": 2, "4": 2, "5": 1, "6": 0, "7": 0, ">=8": 0}
    ms = np.array(want_periods) * T * 1e-3
    assert rep["control_age_ms"]["max"] == 5 * T * 1e-3
    assert rep["control_age_ms"]["mean"] == pytest.approx(ms.mean())
    assert rep["control_age_ms"]["p50"] == pytest.approx(np.median(ms))
    assert rep["control_age_ms"]["std"] == pytest.approx(ms.std())
    assert rep["control_age_jitter_ms"] == pytest.approx(np.percentile(ms, 99) - np.median(ms))
    assert sim.held == 12 - 4 and sim.duplicates == 1 and sim.late == 2


def test_control_age_leaves_out_periods_before_any_actuator_and_is_zero_in_lockstep():
    sc = _sc(0.5)
    rt = SimulatorCore(sc, lockstep=False)
    assert rt.control_age_report()["control_age_ms"] is None
    rt.advance_holding()                                 # nothing arrived yet: no age
    assert rt.control_age_report()["control_age_ms"] is None and np.isnan(rt.control_age_us[0])
    sim, ap = SimulatorCore(sc), AutopilotCore(ControllerParams(), sc)
    while not sim.done:
        sim.receive(ap.receive(sim.state_frame()))
    rep = sim.control_age_report()
    assert rep["control_age_ms"]["max"] == 0.0 and rep["control_age_periods"]["0"] == sc.steps
