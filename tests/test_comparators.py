"""The two comparators of Section 5 (adaptive command-filtered backstepping, cascaded PID)
fly the paper scenario bounded, and the proposed ESO controller beats both.

Thresholds are about twice the worst values measured over the 64 sign corners of the ±15 %
uncertainty at 1 kHz and 500 Hz, wire and exact states, with two estimator versions
(autopilot/acfb.py and autopilot/pid.py docstrings): ACFB max |h − h_d| ≤ 0.27 m, ≤ 0.021 m
after 20 s, |δ1LR| ≤ 5.1°; PID ≤ 1.8 m, ≤ 0.18 m after 20 s, |δ1LR| ≤ 6.8°.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pytest

from autopilot import signals as sig
from autopilot.controller import ControllerKind, ControllerParams
from autopilot.laws.acfb import ACFBParams
from autopilot.laws.pid import PIDParams
from sitl import scenario
from sitl.aircraft import DEG
from sitl.flight.in_process import fly_compiled
from telemetry import history as hc

ELEVATOR_LIMIT_DEG = 25.0
#: kind → (max |error| [m], max |error| after 20 s [m], max |δ1LR| [deg])
BOUNDS = {
    "acfb": (0.6, 0.05, 10.0),
    "pid": (4.0, 0.4, 12.0),
}
#: the worst corners of the sweep (C_Lα and C_mδe low), (C_L0, C_Lα, C_m0, C_mα, C_mq, C_mδe)
WORST_CORNERS = (
    (1, -1, 1, 1, 1, -1),
    (-1, -1, 1, 1, 1, -1),
    (1, -1, 1, 1, -1, -1),
    (1, -1, -1, 1, -1, -1),
    (1, -1, -1, 1, 1, -1),
)


def _fly(kind: str, rate_hz: float = 1000.0, wire: bool = True, signs: tuple[int, ...] | None = None):
    """One flight of the paper scenario, flown once per test session."""
    return _fly_cached(kind, float(rate_hz), bool(wire), None if signs is None else tuple(signs))


@functools.cache
def _fly_cached(kind: str, rate_hz: float, wire: bool, signs: tuple[int, ...] | None):
    sc = scenario.load().with_rate(rate_hz)
    if signs is not None:
        sc = sc.with_signs(signs)
    return fly_compiled(sc, ControllerParams(kind=ControllerKind.parse(kind)), wire=wire)


def _check_bounded(kind: str, res) -> None:
    m = res.metrics
    max_err, max_err_20, max_de = BOUNDS[kind]
    assert not m["diverged"]
    assert m["sim_seconds"] == pytest.approx(res.scenario.duration_s)
    assert np.all(np.isfinite(res.sim)) and np.all(np.isfinite(res.ap))
    assert m["max_abs_error_m"] < max_err
    assert m["max_abs_error_after_20s_m"] < max_err_20
    assert m["rms_error_m"] < m["max_abs_error_m"]
    # applied and commanded elevator: inside ±25° with margin (never saturated)
    assert m["max_abs_elevator_deg"] < max_de < ELEVATOR_LIMIT_DEG
    assert np.max(np.abs(res.ap[:, sig.DELTA1])) / DEG < max_de
    alpha_deg = res.sim[:, hc.C_ALPHA] / DEG
    assert np.max(np.abs(alpha_deg)) < 45.0


def test_parameter_blocks_keep_their_flat_layout():
    # autopilot/controller.py hard-codes 11 ACFB and 14 PID fields in this order
    assert [f.name for f in dataclasses.fields(ACFBParams)] == [
        "k1", "k2", "k3", "k4", "omega_rad_s", "zeta", "gamma_mu", "gamma_q", "sigma_mu",
        "sigma_q", "elevator_limit_rad"]
    assert [f.name for f in dataclasses.fields(PIDParams)] == [
        "k_h", "climb_max_m_s", "k_gamma", "ki_gamma", "alpha_trim_rad", "theta_max_rad",
        "tau_theta_s", "q_max_rad_s", "k_p", "k_i", "k_ff", "i_max", "i_gamma_max_rad",
        "elevator_limit_rad"]


@pytest.mark.parametrize("kind", ["acfb", "pid"])
@pytest.mark.parametrize("rate_hz, wire", [(1000.0, True), (500.0, True), (500.0, False)])
def test_comparator_flies_paper_scenario_bounded(kind, rate_hz, wire):
    _check_bounded(kind, _fly(kind, rate_hz, wire))


@pytest.mark.parametrize("kind", ["acfb", "pid"])
@pytest.mark.parametrize("signs", WORST_CORNERS)
def test_comparator_bounded_on_worst_uncertainty_corners(kind, signs):
    _check_bounded(kind, _fly(kind, 1000.0, True, signs))


def test_acfb_tracks_time_varying_disturbance_only_approximately():
    # the adaptive estimate lags the paper's time-varying d_μ: clearly non-zero error and
    # d̂_μ follows d_μ only roughly, but it does follow it (not a frozen estimate)
    res = _fly("acfb")
    t = res.sim[:, hc.C_T]
    late = t > 2.0
    d_mu = res.sim[late, hc.C_DMU]
    d_mu_hat = res.ap[late, sig.D_MU_HAT]
    corr = np.corrcoef(d_mu, d_mu_hat)[0, 1]
    assert corr > 0.8
    assert res.metrics["max_abs_error_m"] > 0.05


@pytest.mark.parametrize("kind", ["acfb", "pid"])
def test_proposed_controller_beats_comparator(kind):
    eso = _fly("eso").metrics
    other = _fly(kind).metrics
    assert not eso["diverged"]
    assert eso["max_abs_error_after_20s_m"] < other["max_abs_error_after_20s_m"]
    assert eso["max_abs_error_m"] < other["max_abs_error_m"]
    assert math.isfinite(eso["max_abs_error_after_20s_m"])
