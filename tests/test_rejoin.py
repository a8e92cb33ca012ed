"""An autopilot re-engaging mid-flight (issue 24): the reference resumes where the flight is
(autopilot/rejoin.py) and a restarted autopilot starts from the elevator the simulator says
it holds (ACTUATOR_OUTPUT_STATUS), in memory on the simulation clock (deterministic)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from autopilot import rejoin
from autopilot import signals as sig
from autopilot.controller import ControllerParams
from autopilot.core import AutopilotCore, trim_elevator_rad
from sitl import scenario
from sitl.flight.link_model import LinkFaults
from sitl.flight.memory_link import fly_link
from sitl.flight.tracking import ideal_reference
from sitl.link import hil
from sitl.link.units import state_fields


def _sc(duration_s: float):
    return dataclasses.replace(scenario.load(), duration_s=duration_s)


def test_the_scheduled_reference_is_the_tracking_metrics_and_a_resumed_one_keeps_its_velocity():
    sc = _sc(40.0)
    core = AutopilotCore(ControllerParams(), sc, lockstep=False)
    ideal = ideal_reference(sc, core.params)
    for k in (1, 6000, 30000):
        ref = rejoin.scheduled(core.law, sc.period_us, k * sc.period_us)
        assert ref[0] == ideal[k - 1] and ref[2] == (sc.h0_m if k == 1 else 450.0)  # command held since the last step
    assert rejoin.scheduled(core.law, sc.period_us, 0) is None
    assert rejoin.resumed(core.law, 10) is None                     # nothing flown yet: nothing to resume
    rejoin.seed(core.law.s_ctrl, rejoin.scheduled(core.law, sc.period_us, 30000 * sc.period_us))
    ahead = rejoin.resumed(core.law, 200)                            # 0.2 s on, on the held command
    assert ahead[0] == pytest.approx(ideal[29999 + 200], abs=1e-9)
    assert ahead[1] == pytest.approx(0.93, abs=0.01)                 # ḣ_d at t = 30.2 s: still climbing


def _state(t_us: int) -> bytes:
    return hil.encode_hil_state(state_fields(t_us, 0.0, 0.12, 0.0, 0.0, 0.0, 0.0, 30.0, 120.0, 420.0,
                                             21.9, 0.0, -0.9, 1.0, 0.0, -9.7), 0, hil.SIM_SYSID, hil.SIM_COMPID)


def _elevator(reply: bytes, core: AutopilotCore) -> float:
    f = hil.decode(reply)
    return float(hil.controls_to_actuators(np.array(f.fields[2:18], dtype=float), core.cmap)[0])


@pytest.mark.parametrize("reported", [True, False])
def test_a_restarted_autopilot_holds_the_elevator_the_simulator_reports_else_trim(reported):
    sc = _sc(40.0)
    core = AutopilotCore(ControllerParams(), sc, lockstep=False)
    t = 30_000_000
    flown = -0.031
    if reported:
        status = hil.encode_actuator_output_status(t - 1000, np.array([flown, 0.0, 0.0, 0.6]), 0,
                                                   hil.SIM_SYSID, hil.SIM_COMPID)
        assert core.receive(status, 1.0) is None and not core.rejected
    reply = core.receive(_state(t), 1.0)
    want = np.float32(flown) if reported else trim_elevator_rad(sc)
    assert _elevator(reply, core) == pytest.approx(want, abs=1e-6)
    fade = core.failsafe.fade_steps
    assert fade == (core.failsafe.engage_fade_steps if reported else core.failsafe.recovery_steps)


def test_a_report_older_than_the_reinit_gap_is_not_what_is_flown():
    sc = _sc(40.0)
    core = AutopilotCore(ControllerParams(), sc, lockstep=False)
    status = hil.encode_actuator_output_status(20_000_000, np.array([-0.05, 0.0, 0.0, 0.6]), 0,
                                               hil.SIM_SYSID, hil.SIM_COMPID)
    core.receive(status, 1.0)
    assert _elevator(core.receive(_state(30_000_000), 1.0), core) == pytest.approx(trim_elevator_rad(sc), abs=1e-6)


@pytest.mark.parametrize("t_restart", [6.0, 30.0])    # in the climb's transient, and later
def test_an_autopilot_restarted_mid_flight_holds_the_band(t_restart):
    """The autopilot dies at t_restart, a fresh core gets the states 0.2 s later (what the
    launcher's warm standby does): in the band throughout (before the fix: 2.3 m at t = 30 s
    against the scenario's h_d, divergence at t = 6 s with the start's short fade)."""
    sc = _sc(t_restart + 6.0)
    got = fly_link(sc, ControllerParams(), LinkFaults(), LinkFaults(), outage_at_s=t_restart)
    assert not got["diverged"] and got["sim_seconds"] == pytest.approx(sc.duration_s)
    assert got["max_abs_error_m"] < 0.05
    assert got["sim_report"]["held_periods"] >= 200                  # it did fly on held controls


def test_a_stream_back_after_a_replug_fades_from_the_elevator_flown_not_the_trim_sent_into_the_void():
    """The same autopilot, its link down 1 s (its stale-stream trim frames lost): the
    simulator's report of what it held is where the fade starts; the reference resumes."""
    sc = _sc(40.0)
    core = AutopilotCore(ControllerParams(), sc, lockstep=False, stale_timeout_s=0.25)
    t0 = 29_000_000
    for k in range(50):
        core.receive(_state(t0 + k * 1000), 1.0 + k * 1e-3)
    assert core.handle_timer(1.5) is not None and core.stale            # trim, into a dead link
    flown = float(np.float32(-0.0042))
    status = hil.encode_actuator_output_status(t0 + 1_049_000, np.array([flown, 0.0, 0.0, 0.6]), 0,
                                               hil.SIM_SYSID, hil.SIM_COMPID)
    core.receive(status, 2.05)
    h_d_before = core.rows[-1][sig.H_D]
    reply = core.receive(_state(t0 + 1_050_000), 2.05)
    assert core.reinits == 2 and _elevator(reply, core) == pytest.approx(flown, abs=1e-6)   # joined, resumed
    assert core.rows[-1][sig.H_D] > h_d_before + 0.5                     # the climb's reference went on


def test_the_same_autopilot_after_a_long_gap_rejoins_from_the_aircraft_without_a_second_excursion():
    """Link down 1.1 s at t = 30 s, the same core: on held controls the aircraft is 0.62 m
    below the scenario's h_d and sinking at 2 m/s relative to it when the stream is back, and
    no elevator stops that at once. The law's reference blends from the aircraft into the
    scenario's (:func:`autopilot.rejoin.blend`): the blend alone, from (−0.62 m, −2 m/s) at
    ω_b = 5 rad/s, goes 0.25 m further before it turns, and for the 0.3 s fade the elevator
    held still flies part of the law's: the peak after reconnection may exceed the error at it
    by 0.40 m (measured 0.34 m). Before: a 2 s fade from the held elevator and no blend, 1.10 m
    (0.48 m further); a 0.1 s fade without the blend diverged."""
    sc = _sc(36.0)
    got = fly_link(sc, ControllerParams(), LinkFaults(), LinkFaults(), outage_at_s=30.0, outage_s=1.1,
                   restart=False)
    assert not got["diverged"] and got["sim_seconds"] == pytest.approx(sc.duration_s)
    gap = got["outage"]
    assert got["autopilot_failsafe"]["reinits"] == 1 and got["sim_report"]["held_periods"] >= 1000
    assert 0.4 < gap["error_at_reconnect_m"] < 0.8                        # the drift is real, and measured
    assert gap["max_abs_error_after_m"] < gap["error_at_reconnect_m"] + 0.40
    assert gap["back_in_band_s"] < 1.2                                    # into ±0.2 m within 1.2 s
    assert got["max_abs_error_after_20s_m"] == pytest.approx(gap["max_abs_error_after_m"])  # nothing worse later


def test_a_blend_starts_at_the_aircraft_without_a_step_in_acceleration_and_ends_exactly():
    o0, od0, w = -0.62, -2.0, rejoin.BLEND_RAD_S
    o, od, odd, over = rejoin.blend(o0, od0, w, 0.0)
    assert (o, od, odd, over) == (o0, pytest.approx(od0, abs=1e-12), pytest.approx(0.0, abs=1e-12), False)
    t = np.arange(0, 4000) * 1e-3
    traj = np.array([rejoin.blend(o0, od0, w, x)[:3] for x in t])
    assert np.allclose(np.gradient(traj[:, 0], t)[5:-5], traj[5:-5, 1], atol=1e-4)   # ȯ is o's rate
    assert np.allclose(np.gradient(traj[:, 1], t)[5:-5], traj[5:-5, 2], atol=1e-3)   # ö is ȯ's
    assert traj[:, 0].min() == pytest.approx(-0.866, abs=2e-3) and np.all(traj[:, 0] < 0)  # no overshoot
    assert rejoin.blend(o0, od0, w, 8.0)[3]                              # over: the filter's reference again
