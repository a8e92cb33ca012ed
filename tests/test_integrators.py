"""sitl.integrators: classical RK4 against closed-form solutions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numba import njit

from sitl.integrators import rk4_integrate, rk4_step

EMPTY = np.zeros(0)


@njit
def oscillator(t, x, u, p, w):
    """x'' = -omega^2 x + u[0] (omega = p[0]); w unused."""
    out = np.empty(2)
    out[0] = x[1]
    out[1] = -p[0] * p[0] * x[0] + u[0]
    return out


@njit
def decay(t, x, u, p, w):
    """x' = lambda x (lambda = p[0])."""
    return p[0] * x


@njit
def forced(t, x, u, p, w):
    """x' = -x + w[0] cos(w[1] t): exercises the time argument of every stage."""
    return -x + w[0] * math.cos(w[1] * t)


def forced_exact(t, x0, a, om):
    """Closed form of x' = -x + a cos(om t), x(0) = x0."""
    c = a / (1.0 + om * om)
    return (x0 - c) * math.exp(-t) + c * (math.cos(om * t) + om * math.sin(om * t))


def test_single_step_is_fourth_order_taylor_polynomial():
    # For x' = lambda x, one RK4 step multiplies by 1 + z + z^2/2 + z^3/6 + z^4/24, z = lambda h.
    lam, h = -3.0, 0.1
    z = lam * h
    x = rk4_step(decay, 0.0, np.array([1.0, -2.0]), h, EMPTY, np.array([lam]), EMPTY)
    factor = 1 + z + z * z / 2 + z**3 / 6 + z**4 / 24
    np.testing.assert_allclose(x, [factor, -2.0 * factor], rtol=1e-14)


def test_integrate_equals_repeated_steps_with_absolute_times():
    t0, h, n = 2.5, 0.01, 37
    w = np.array([1.3, 2.0])
    x = np.array([0.4])
    ref = x.copy()
    for i in range(n):
        ref = rk4_step(forced, t0 + i * h, ref, h, EMPTY, EMPTY, w)
    out = rk4_integrate(forced, t0, x, h, n, EMPTY, EMPTY, w)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(x, [0.4])  # input not modified


def test_held_input_enters_the_model():
    # x'' = -x + 1 from rest: x = 1 - cos t.
    x = rk4_integrate(oscillator, 0.0, np.zeros(2), 1e-3, 2000, np.array([1.0]), np.array([1.0]),
                      EMPTY)
    np.testing.assert_allclose(x, [1 - math.cos(2.0), math.sin(2.0)], atol=1e-11)


def _oscillator_error(h: float, t_end: float = 3.0) -> float:
    om = 2.0
    n = int(round(t_end / h))
    x = rk4_integrate(oscillator, 0.0, np.array([1.0, 0.0]), h, n, np.zeros(1), np.array([om]),
                      EMPTY)
    exact = np.array([math.cos(om * t_end), -om * math.sin(om * t_end)])
    return float(np.max(np.abs(x - exact)))


def _forced_error(h: float, t0: float = 0.0, t_end: float = 3.0) -> float:
    a, om = 2.0, 3.0
    n = int(round((t_end - t0) / h))
    x0 = forced_exact(t0, 0.5, a, om)
    x = rk4_integrate(forced, t0, np.array([x0]), h, n, EMPTY, EMPTY, np.array([a, om]))
    return abs(x[0] - forced_exact(t_end, 0.5, a, om))


@pytest.mark.parametrize("error", [_oscillator_error, _forced_error])
def test_error_shrinks_at_fourth_order(error):
    h = 0.05
    e1, e2, e3 = error(h), error(h / 2), error(h / 4)
    assert e1 > 1e-10  # well above round-off, so the ratios are meaningful
    assert 12.0 <= e1 / e2 <= 20.0
    assert 12.0 <= e2 / e3 <= 20.0


def test_nonzero_start_time_is_used():
    # Starting at t0 = 1 from the exact state must still track the exact solution
    # (a model that ignored t0 would follow the forcing shifted by 1 s).
    assert _forced_error(1e-3, t0=1.0, t_end=2.0) < 1e-12


@pytest.mark.parametrize("scenario", ["paper_section5.toml", "paper_section5_turbulence.toml"])
def test_plant_integrator_is_the_classical_rk4_to_the_bit(scenario):
    """The plant's RK4 (disturbances once per stage time, shared buffers,
    sitl.integrators.rk4_integrator_exo) gives the classical step's floats exactly, over sub-steps
    whose end times are and are not the next start's float."""
    from importlib import resources

    from sitl import plant
    from sitl import scenario as scn
    from sitl.integrators import rk4_integrator
    from sitl.plant import _integrate, exogenous, model_rhs

    sc = scn.load(resources.files("sitl.scenarios").joinpath(scenario))
    p, w = sc.aircraft.to_array(), sc.plant_w()
    x = plant.initial_state(sc.h0_m, 0.01, sc.alpha0_rad, 0.02)
    u = np.array([-0.03, 0.01, 0.02, 0.5])
    _, classical = rk4_integrator(model_rhs)
    for t0 in (0.0, 0.003, 59.9995, 61.234):
        for n in (1, 3, 7):
            h = 1e-3 / n
            ours, t_end, e_end = _integrate(t0, x, h, n, u, p, w, exogenous(t0, p, w))
            assert ours.tobytes() == classical(t0, x, h, n, u, p, w).tobytes()
            assert t_end == t0 + (n - 1) * h + h and e_end == exogenous(t_end, p, w)
            # the first stage's derivative handed in (sitl.plant.advance shares it with the
            # truth): the same floats; a different one is used, not recomputed
            k0 = model_rhs(t0, x, u, p, w)
            given, _, _ = _integrate(t0, x, h, n, u, p, w, exogenous(t0, p, w), k0)
            assert given.tobytes() == ours.tobytes()
            wrong, _, _ = _integrate(t0, x, h, n, u, p, w, exogenous(t0, p, w), k0 + 1.0)
            assert wrong.tobytes() != ours.tobytes()


@pytest.mark.parametrize("scenario", ["paper_section5.toml", "paper_section5_turbulence.toml"])
def test_advance_shares_the_first_stage_with_the_truth_to_the_bit(scenario):
    """sitl.plant.advance evaluates the model at (t, x0) once for the truth and RK4's first
    stage: its truth and next state are truth_at's and plant_step's floats exactly."""
    from importlib import resources

    from sitl import plant
    from sitl import scenario as scn
    from sitl.plant import advance, exogenous, plant_step, truth_at

    sc = scn.load(resources.files("sitl.scenarios").joinpath(scenario))
    p, w = sc.aircraft.to_array(), sc.plant_w()
    pn = sc.nominal.to_array()
    x = plant.initial_state(sc.h0_m, 0.01, sc.alpha0_rad, 0.02)
    u = np.array([-0.03, 0.01, 0.02, 0.5])
    for t in (0.0, 0.003, 59.9995, 61.234):
        for h_max in (1e-3, 4e-4):
            e = exogenous(t, p, w)
            tr, x_next, _, _ = advance(t, x, u, p, w, pn, 1e-3, h_max, e)
            assert tr.tobytes() == truth_at(t, x, u, p, w, pn, e).tobytes()
            assert x_next.tobytes() == plant_step(t, x, u, p, w, 1e-3, h_max).tobytes()
