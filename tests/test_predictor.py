"""The loop-delay predictor, the reference lead and the link monitor (issue 10, item 4)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from autopilot.controller import ControllerParams
from autopilot.core import reference_lead
from autopilot.law import N_REF, R_CMD_PREV, R_HD, R_HD_DOT, R_INIT
from autopilot.link_monitor import FAST_REQUESTS, LinkMonitor
from autopilot.predictor import RING, delay_margin_s, delay_periods, predict
from autopilot.reference import ReferenceParams, discretise
from sitl import plant, scenario
from sitl.aircraft import MU, THETA, AircraftParams, Q
from sitl.disturbances import Disturbances
from sitl.flight.link_model import LinkFaults
from sitl.flight.memory_link import fly_link


def _ring(u_seq: np.ndarray, pos: int) -> np.ndarray:
    ring = np.zeros(RING)
    for j, u in enumerate(u_seq):
        ring[(pos - len(u_seq) + j) % RING] = u
    return ring


@pytest.mark.parametrize("n", [1, 7, 40])
def test_prediction_is_the_plant_over_the_horizon_when_the_model_is_exact(n):
    """Nominal model = plant, no disturbance: the state predicted over n periods with the
    elevators held in them is the plant's own (same RK4 at the same step)."""
    p = AircraftParams().to_array()
    w = Disturbances().to_array() * 0.0
    x = plant.initial_state(350.0, 0.02, 0.06, 0.1)
    u_seq = np.random.default_rng(n).uniform(-0.05, 0.05, n)
    pos = 3 * RING + 5                        # the ring wraps
    period = 1e-3
    est = np.array([x[0], x[MU], x[THETA], x[Q]])
    for j in range(n):
        x = plant.plant_step(j * period, x, np.array([u_seq[j], 0.0, 0.0, 0.0]), p, w, period, 1e-3)
    got = predict(p, est, _ring(u_seq, pos), pos, n, period, 0.0, 0.0)
    assert got == pytest.approx(np.array([x[0], x[MU], x[THETA], x[Q]]), abs=1e-12)
    assert np.array_equal(predict(p, est, _ring(u_seq, pos), pos, 0, period, 0.0, 0.0), est)


def test_held_disturbance_estimates_enter_the_prediction_as_constant_inputs():
    p = AircraftParams().to_array()
    est = np.array([350.0, 0.0, 0.06, 0.0])
    ring = np.zeros(RING)
    a = predict(p, est, ring, 0, 10, 1e-3, 0.0, 0.0)
    b = predict(p, est, ring, 0, 10, 1e-3, 0.0, 2.0)
    # q̇ gains 2 rad/s² over 10 ms: q by 0.02 rad/s, θ by ½ · 2 · 0.01² (to first order)
    assert b[3] - a[3] == pytest.approx(0.02, rel=0.05)
    assert b[2] - a[2] == pytest.approx(1e-4, rel=0.1)


def test_reference_lead_steps_the_filter_to_t_plus_the_horizon():
    """The filter is time-invariant: n periods of lead from rest equal the filter
    discretised for n T applied once on the same command."""
    ref = ReferenceParams()
    n, period = 39, 1e-3
    s = np.zeros(1 + N_REF)       # a law's slot, then the reference slots: [h_d, ḣ_d] at rest, the command, init
    s[0], s[1 + R_HD], s[1 + R_CMD_PREV], s[1 + R_INIT] = 7.0, 350.0, 450.0, 1.0
    before = s.copy()
    reference_lead(discretise(ref, period), s, n)
    z = discretise(ref, n * period)
    want = [z[0] * 350.0 + z[4] * 450.0, z[2] * 350.0 + z[5] * 450.0]
    assert s[1 + R_HD:1 + R_HD_DOT + 1] == pytest.approx(want, rel=1e-12)
    rest = [i for i in range(s.size) if i not in (1 + R_HD, 1 + R_HD_DOT)]
    assert (s[rest] == before[rest]).all()      # the law's slot, the command and the rest untouched


def test_horizon_and_margin():
    assert delay_periods(0.0194, 1e-3) == 19 and delay_periods(-1.0, 1e-3) == 0
    assert delay_periods(10.0, 1e-3) == RING - 1
    # 1 / (0.15 × 80 rad/s): the μ ESO's w1/ς2 = 4 / 0.05 is the fastest mode
    assert delay_margin_s(ControllerParams()) == pytest.approx(1.0 / (0.15 * 80.0))


def test_link_monitor_measures_round_trip_clock_rate_and_uplink_age():
    """Synthetic TIMESYNC answers from a simulator running at 2× with a 12 ms round trip
    (6 ms each way) on a 1 ms control period."""
    mon = LinkMonitor()
    sim_clock = lambda wall: 2.0 * wall + 5.0   # noqa: E731  [s of simulation time]
    wall = 0.0
    for i in range(30):
        ts1 = mon.request_due(wall)
        gap = 0.01 if i < FAST_REQUESTS else 0.1                        # 100 Hz at first, then 10 Hz
        assert ts1 is not None and mon.request_due(wall + 0.5 * gap) is None
        answered = wall + 0.006
        assert mon.on_answer(sim_clock(answered) * 1e9, ts1, wall + 0.012)
        assert mon.next_request_s == pytest.approx(wall + gap)
        wall = mon.next_request_s
    assert mon.speed == pytest.approx(2.0, rel=1e-9)
    assert mon.loop_delay_s(1e-3) == pytest.approx(0.023)    # ⌈24 ms / 1 ms⌉ − 1 periods
    mon.on_state(int(round(sim_clock(wall) * 1e6)), wall + 0.006)
    assert mon.state_age_s[-1] == pytest.approx(0.012, abs=1e-6)   # 6 ms of wall at 2×
    assert not mon.on_answer(123.0, (wall + 5.0) * 1e9, wall)      # from the future: ignored
    rep = mon.report()
    assert rep["rtt_ms"]["p50"] == pytest.approx(12.0) and rep["timesync_ignored"] == 1


def _with_delay(ms: float) -> ControllerParams:
    p = ControllerParams()
    return dataclasses.replace(p, link=p.link.replace(delay_ms=ms))


def test_predictor_keeps_20_ms_each_way_in_band_and_without_it_the_law_diverges():
    """The plant behind a link of 20 ms each way (loop delay 39 periods at 1 kHz in the
    in-memory link) with the paper's uncertainty and disturbances."""
    sc = dataclasses.replace(scenario.load(), duration_s=25.0)
    link = LinkFaults(delay_s=0.020)
    with_pred = fly_link(sc, _with_delay(39.0), link, link)
    assert not with_pred["diverged"]
    assert with_pred["max_abs_error_m"] < 0.5 and with_pred["max_abs_error_after_20s_m"] < 0.2
    without = fly_link(dataclasses.replace(sc, duration_s=5.0), _with_delay(0.0), link, link)
    assert without["diverged"]


def test_automatic_mode_measures_the_loop_delay_with_timesync_and_flies_in_band():
    """Default LINK_DELAY_MS = -1: the TIMESYNC round trip through the link (20 ms at
    10 ms each way) gives the horizon, 19 periods, the age at which the simulator flies
    each control (its own measurement)."""
    sc = dataclasses.replace(scenario.load(), duration_s=25.0)
    link = LinkFaults(delay_s=0.010)
    got = fly_link(sc, ControllerParams(), link, link)
    assert not got["diverged"] and got["max_abs_error_after_20s_m"] < 0.2
    ap = got["autopilot_link"]
    assert ap["predicted_periods"] == 19 and ap["rtt_ms"]["p50"] == pytest.approx(20.0, abs=1e-6)
    assert got["sim_report"]["control_age_ms"]["p50"] == pytest.approx(19.0)
    assert ap["timesync_answers"] > 200 and not ap["beyond_delay_margin"]
