"""autopilot.estimator: kinematics of the inputs, convergence on known trajectories, and the
effect of the HIL wire quantisation (sitl.link.hil)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.estimator import (
    E_H,
    E_MU,
    E_Q,
    E_THETA,
    N_STATE,
    EstimatorParams,
    estimator_step,
    path_angle,
    path_angle_rate,
)
from sitl import aircraft as ac
from sitl.aircraft import ALPHA0_RAD, MU, THETA, AircraftParams, Q
from sitl.geodesy import Geodesy
from sitl.link.hil import wire_to_measurement
from sitl.sensors import state_to_wire

AC = AircraftParams()
PA = AC.to_array()
V = AC.V_m_s


def test_path_angle_from_ned_velocity():
    rng = np.random.default_rng(1)
    for _ in range(50):
        mu, hdg, v = rng.uniform(-1.2, 1.2), rng.uniform(-math.pi, math.pi), rng.uniform(5, 50)
        vn, ve, vd = v * math.cos(mu) * math.cos(hdg), v * math.cos(mu) * math.sin(hdg), -v * math.sin(mu)
        assert path_angle(vn, ve, vd) == pytest.approx(mu, abs=1e-12)


def test_path_angle_rate_inverts_specific_force():
    assert EstimatorParams().g_m_s2 == AC.g_m_s2
    rng = np.random.default_rng(2)
    for _ in range(50):
        x = np.zeros(ac.N_STATE)
        x[MU] = rng.uniform(-0.5, 0.5)
        x[THETA] = x[MU] + rng.uniform(-0.3, 0.3)
        mu_dot = rng.uniform(-1, 1)
        fx, fz = ac.specific_force_body(PA, x, mu_dot)
        est = path_angle_rate(AC.g_m_s2, V, x[THETA], x[MU], fx, fz)
        assert est == pytest.approx(mu_dot, abs=1e-12)


# ------------------------------------------------------------------ trajectories
# Each returns (state x, mu_dot) at time t with h consistent with h' = V sin(mu).

def steady(mu0: float, mu_dot: float):
    def traj(t):
        mu = mu0 + mu_dot * t
        if mu_dot:
            h = 350 + V / mu_dot * (math.cos(mu0) - math.cos(mu))
        else:
            h = 350 + V * math.sin(mu0) * t
        x = np.zeros(ac.N_STATE)
        x[0], x[MU], x[THETA], x[Q] = h, mu, mu + ALPHA0_RAD, mu_dot
        return x, mu_dot
    return traj


def manoeuvre(t, a=0.05, w=0.5):
    """sin(mu) = a sin(w t): h = 350 + V a/w (1 - cos w t) in closed form."""
    s = a * math.sin(w * t)
    mu = math.asin(s)
    mu_dot = a * w * math.cos(w * t) / math.sqrt(1 - s * s)
    x = np.zeros(ac.N_STATE)
    x[0] = 350 + V * a / w * (1 - math.cos(w * t))
    x[MU] = mu
    x[THETA] = mu + ALPHA0_RAD + 0.01 * math.sin(1.3 * t)
    x[Q] = mu_dot + 0.013 * math.cos(1.3 * t)
    return x, mu_dot


def run(traj, wire: bool, rate_hz: float = 1000.0, t_end: float = 8.0, settle: float = 4.0):
    """Estimator over the trajectory; returns dict of arrays after ``settle``."""
    period = 1.0 / rate_hz
    period_us = int(round(1e6 / rate_hz))
    pe = EstimatorParams().to_array()
    geo = Geodesy().to_array()
    s = np.zeros(N_STATE)
    rec = {k: [] for k in ("t", "h", "mu", "h_hat", "mu_hat", "h_meas", "mu_meas", "theta", "q",
                           "theta_hat", "q_hat")}
    for k in range(int(round(t_end * rate_hz)) + 1):
        t = k * period
        x, mu_dot = traj(t)
        fx, fz = ac.specific_force_body(PA, x, mu_dot)
        if wire:
            f = state_to_wire(k * period_us, x, 0.0, V, fx, fz, geo)
            m = wire_to_measurement(f[2], f[5], f[9], f[10], f[11], f[12], f[13], f[15])
        else:
            m = np.array([x[0], V * math.cos(x[MU]), 0.0, -V * math.sin(x[MU]), x[THETA], x[Q],
                          fx, fz])
        s, e = estimator_step(pe, s, m, V, period)
        if t >= settle - 1e-9:
            for key, val in (("t", t), ("h", x[0]), ("mu", x[MU]), ("h_hat", e[E_H]),
                             ("mu_hat", e[E_MU]), ("h_meas", m[0]),
                             ("mu_meas", path_angle(m[1], m[2], m[3])), ("theta", m[4]),
                             ("q", m[5]), ("theta_hat", e[E_THETA]), ("q_hat", e[E_Q])):
                rec[key].append(val)
    return {k: np.array(v) for k, v in rec.items()}


def test_pitch_and_rate_pass_through():
    r = run(manoeuvre, wire=True, t_end=1.0, settle=0.0)
    np.testing.assert_array_equal(r["theta_hat"], r["theta"])
    np.testing.assert_array_equal(r["q_hat"], r["q"])


@pytest.mark.parametrize("rate_hz", [1000.0, 500.0])
@pytest.mark.parametrize("mu0,mu_dot", [(0.05, 0.0), (0.0, 0.01)], ids=["climb", "pull-up"])
def test_converges_on_steady_trajectory_with_exact_inputs(mu0, mu_dot, rate_hz):
    # Constant climb and constant mu' are reproduced exactly by the inertial path, so the
    # estimate must converge to the truth (no lag, no lead, independent of the rate).
    r = run(steady(mu0, mu_dot), wire=False, rate_hz=rate_hz)
    assert np.max(np.abs(r["mu_hat"] - r["mu"])) < 1e-7
    assert np.max(np.abs(r["h_hat"] - r["h"])) < 1e-6


def test_tracks_manoeuvre_with_exact_inputs():
    r = run(manoeuvre, wire=False)
    assert np.max(np.abs(r["mu_hat"] - r["mu"])) < 1e-3
    assert np.max(np.abs(r["h_hat"] - r["h"])) < 1e-2


def test_wire_quantisation_effect_is_submm_submrad_in_manoeuvre():
    exact = run(manoeuvre, wire=False)
    wire = run(manoeuvre, wire=True)
    assert np.max(np.abs(wire["h_hat"] - exact["h_hat"])) < 1e-3
    assert np.max(np.abs(wire["mu_hat"] - exact["mu_hat"])) < 1e-3
    assert np.max(np.abs(wire["mu_hat"] - wire["mu"])) < 1e-3


def test_wire_steady_climb_error_is_submm_submrad():
    # In a steady climb the velocity rounding (<= 0.5 cm/s, i.e. <= 0.23 mrad on mu) is a
    # constant bias, not dither; the altitude itself is measured to 1 mm, so the altitude
    # estimate should stay within the altitude quantisation.
    r = run(steady(0.05, 0.0), wire=True)
    assert np.max(np.abs(r["mu_hat"] - r["mu"])) < 1e-3
    assert np.max(np.abs(r["h_hat"] - r["h"])) < 1e-3


def _d3(a):
    return float(np.max(np.abs(np.diff(a, 3))))


def test_estimate_is_smooth_despite_quantised_inputs():
    r = run(manoeuvre, wire=True, t_end=6.0, settle=2.0)
    assert _d3(r["h_meas"]) >= 1e-3  # raw altitude moves in 1 mm steps
    assert _d3(r["h_hat"]) < 1e-4 * _d3(r["h_meas"])
    assert _d3(r["mu_meas"]) > 1e-4  # raw mu from 1 cm/s velocities moves in ~0.5 mrad steps
    assert _d3(r["mu_hat"]) < 1e-3 * _d3(r["mu_meas"])
