"""The simulated aircraft as a deterministic step function (no clock, no I/O).

``plant_step`` holds the actuator command over one control period and integrates the
model of :mod:`sitl.aircraft` with RK4 at a fixed physics step that does not depend on the
control rate: ``n = ceil(T / h_max)`` sub-steps of ``T / n`` (so 1 kHz and 500 Hz both use
1 ms steps with the default ``h_max`` = 1 ms, and a 10 µs control period uses 10 µs).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sitl import disturbances, turbulence
from sitl.aircraft import (
    DELTA1,
    MU,
    N_STATE,
    P_DE_LIM,
    P_IY,
    P_TAU,
    THETA,
    U_DELTA1,
    H,
    Q,
    apply_input,
    control_model,
    derivatives_in_wind_into,
    derivatives_into,
    specific_force_body,
)
from sitl.integrators import rk4_integrator_exo

#: Default maximum physics step [s].
H_MAX_S = 1e-3

# Truth vector (what the plant knows that no sensor tells):
(TRUTH_D_MU, TRUTH_D_Q, TRUTH_DMU_EXT, TRUTH_DQ_EXT, TRUTH_MU_DOT, TRUTH_Q_DOT, TRUTH_FX, TRUTH_FZ,
 TRUTH_U_G, TRUTH_W_G, TRUTH_Q_G) = range(11)
N_TRUTH = 11


@njit(cache=True, error_model="numpy")
def exogenous(t: float, p: np.ndarray, w: np.ndarray) -> tuple[float, float, float, float, float]:
    """(d_μ_ext [rad/s], d_q_ext [rad/s²], u_g, w_g [m/s], q_g [rad/s]) at t: the plant's inputs
    from outside, functions of time alone (:func:`sitl.disturbances.evaluate`, :func:`wind_at`)."""
    d_mu, d_q = disturbances.evaluate(w, t, p[P_IY])
    u_g, w_g, q_g = wind_at(w, t)
    return d_mu, d_q, u_g, w_g, q_g


@njit(cache=True, error_model="numpy")
def model_rhs_into(xdot: np.ndarray, t: float, x: np.ndarray, u: np.ndarray, p: np.ndarray, w: np.ndarray,
                   e) -> np.ndarray:
    """:func:`model_rhs` with its inputs from outside ``e`` = :func:`exogenous` (t, p, w) given,
    written into ``xdot`` (returned)."""
    if w.size > disturbances.table_end(w):
        return derivatives_in_wind_into(xdot, t, x, u, p, e[0], e[1], e[2], e[3], e[4])
    return derivatives_into(xdot, t, x, u, p, e[0], e[1])


@njit(cache=True, error_model="numpy")
def model_rhs_at(t: float, x: np.ndarray, u: np.ndarray, p: np.ndarray, w: np.ndarray, e) -> np.ndarray:
    """:func:`model_rhs_into` into a new array."""
    return model_rhs_into(np.empty(N_STATE), t, x, u, p, w, e)


@njit(cache=True, error_model="numpy")
def model_rhs(t: float, x: np.ndarray, u: np.ndarray, p: np.ndarray, w: np.ndarray) -> np.ndarray:
    """f(t, x, u, p, w): the aircraft with the scenario's disturbances ``w`` evaluated at t;
    the wind of :mod:`sitl.turbulence` when ``w`` carries its table (calm air: the plant of
    :func:`sitl.aircraft.derivatives` exactly, not the wind model with zeros)."""
    return model_rhs_at(t, x, u, p, w, exogenous(t, p, w))


@njit(cache=True, error_model="numpy")
def wind_at(w: np.ndarray, t: float) -> tuple[float, float, float]:
    """(u_g, w_g, q_g) the plant flies in at t [m/s, m/s, rad/s] (zeros in calm air)."""
    j = disturbances.table_end(w)
    if w.size > j:
        return turbulence.evaluate(w, j, t)
    return 0.0, 0.0, 0.0


@njit(cache=True, error_model="numpy")
def substeps(period_s: float, h_max_s: float) -> int:
    """Number of physics sub-steps for one control period."""
    return max(1, int(math.ceil(period_s / h_max_s - 1e-9)))


#: RK4 with the aircraft model bound (cacheable, unlike a function argument), the
#: disturbances and wind evaluated once per stage time.
_integrate = rk4_integrator_exo(model_rhs_into, exogenous)


@njit(cache=True, error_model="numpy")
def plant_step(t: float, x: np.ndarray, u: np.ndarray, p: np.ndarray, w: np.ndarray,
               period_s: float, h_max_s: float) -> np.ndarray:
    """State at t + period_s with ``u`` held (zero-order hold) from t."""
    n = substeps(period_s, h_max_s)
    return _integrate(t, apply_input(x, u, p), period_s / n, n, u, p, w, exogenous(t, p, w))[0]


@njit(cache=True, error_model="numpy")
def applied_elevator(x_next: np.ndarray, u: np.ndarray, p: np.ndarray) -> float:
    """Deflection flown over the period: the saturated command (no lag) or the servo state."""
    if p[P_TAU] > 0.0:
        return x_next[DELTA1]
    lim = p[P_DE_LIM]
    return min(max(u[U_DELTA1], -lim), lim)


@njit(cache=True, error_model="numpy", inline="always")
def truth_at(t: float, x: np.ndarray, u: np.ndarray, p: np.ndarray, w: np.ndarray,
             p_nominal: np.ndarray, e) -> np.ndarray:
    """:func:`truth` with ``e`` = :func:`exogenous` (t, p, w) given."""
    return _truth_applied(t, apply_input(x, u, p), u, p, w, p_nominal, e)


@njit(cache=True, error_model="numpy", inline="always")
def _truth_applied(t: float, x0: np.ndarray, u: np.ndarray, p: np.ndarray, w: np.ndarray,
                   p_nominal: np.ndarray, e) -> np.ndarray:
    """:func:`truth_at` from the state with the input applied (:func:`sitl.aircraft.apply_input`)."""
    return _truth_of(x0, model_rhs_at(t, x0, u, p, w, e), p, p_nominal, e)


@njit(cache=True, error_model="numpy", inline="always")
def _truth_of(x0: np.ndarray, xdot: np.ndarray, p: np.ndarray, p_nominal: np.ndarray, e) -> np.ndarray:
    """:func:`_truth_applied` from the model's derivative ``xdot`` there."""
    f_mu, phi2, f_q, phi4 = control_model(p_nominal, x0[MU], x0[THETA], x0[Q])
    fx, fz = specific_force_body(p, x0, xdot[MU])
    out = np.empty(N_TRUTH)
    out[TRUTH_D_MU] = xdot[MU] - f_mu - phi2 * x0[THETA]
    out[TRUTH_D_Q] = xdot[Q] - f_q - phi4 * x0[DELTA1]
    out[TRUTH_DMU_EXT] = e[0]
    out[TRUTH_DQ_EXT] = e[1]
    out[TRUTH_MU_DOT] = xdot[MU]
    out[TRUTH_Q_DOT] = xdot[Q]
    out[TRUTH_FX] = fx
    out[TRUTH_FZ] = fz
    out[TRUTH_U_G] = e[2]
    out[TRUTH_W_G] = e[3]
    out[TRUTH_Q_G] = e[4]
    return out


@njit(cache=True, error_model="numpy")
def truth(t: float, x: np.ndarray, u: np.ndarray, p: np.ndarray, w: np.ndarray,
          p_nominal: np.ndarray) -> np.ndarray:
    """Ground truth at (t, x) under input u: compound disturbances of Eq. (2) against the
    nominal model ``p_nominal`` (d_μ = μ̇ − f_μ − φ2 θ, d_q = q̇ − f − φ4 δ1LR, δ1LR the
    applied deflection), the external parts alone, μ̇, q̇, the specific force and the wind
    (u_g, w_g, q_g of :mod:`sitl.turbulence`; its effect is inside d_μ, d_q)."""
    return truth_at(t, x, u, p, w, p_nominal, exogenous(t, p, w))


@njit(cache=True, error_model="numpy")
def advance(t: float, x: np.ndarray, u: np.ndarray, p: np.ndarray, w: np.ndarray, p_nominal: np.ndarray,
            period_s: float, h_max_s: float, e):
    """(:func:`truth` at t, :func:`plant_step` from t, t_end, :func:`exogenous` at t_end) with
    ``e`` = :func:`exogenous` (t, p, w) given: one evaluation of the disturbances serves both,
    and the last stage's serves a caller whose next time is t_end (the same float). The truth
    and RK4's first stage share one evaluation of the model: the same derivative at (t, x0)."""
    n = substeps(period_s, h_max_s)
    x0 = apply_input(x, u, p)
    xdot = model_rhs_at(t, x0, u, p, w, e)
    x_next, t_end, e_end = _integrate(t, x0, period_s / n, n, u, p, w, e, xdot)
    return _truth_of(x0, xdot, p, p_nominal, e), x_next, t_end, e_end


def initial_state(h0_m: float, mu0_rad: float, alpha0_rad: float, q0_rad_s: float,
                  delta0_rad: float = 0.0) -> np.ndarray:
    """Plant state from the scenario's initial condition (θ0 = μ0 + α0)."""
    x = np.zeros(N_STATE)
    x[H] = h0_m
    x[MU] = mu0_rad
    x[THETA] = mu0_rad + alpha0_rad
    x[Q] = q0_rad_s
    x[DELTA1] = delta0_rad
    return x


__all__ = ["plant_step", "truth", "truth_at", "advance", "exogenous", "model_rhs", "model_rhs_at",
           "model_rhs_into", "wind_at",
           "applied_elevator", "initial_state", "substeps", "H_MAX_S", "U_DELTA1"]
