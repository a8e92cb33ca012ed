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
    P_IY,
    THETA,
    U_DELTA1,
    H,
    Q,
    apply_input,
    control_model,
    derivatives,
    derivatives_in_wind,
    specific_force_body,
)
from sitl.integrators import rk4_integrator

#: Default maximum physics step [s].
H_MAX_S = 1e-3

# Truth vector (what the plant knows that no sensor tells):
(TRUTH_D_MU, TRUTH_D_Q, TRUTH_DMU_EXT, TRUTH_DQ_EXT, TRUTH_MU_DOT, TRUTH_Q_DOT, TRUTH_FX, TRUTH_FZ,
 TRUTH_U_G, TRUTH_W_G, TRUTH_Q_G) = range(11)
N_TRUTH = 11


@njit(cache=True)
def model_rhs(t: float, x: np.ndarray, u: np.ndarray, p: np.ndarray, w: np.ndarray) -> np.ndarray:
    """f(t, x, u, p, w): the aircraft with the scenario's disturbances ``w`` evaluated at t;
    the wind of :mod:`sitl.turbulence` when ``w`` carries its table (calm air: the plant of
    :func:`sitl.aircraft.derivatives` exactly, not the wind model with zeros)."""
    d_mu, d_q = disturbances.evaluate(w, t, p[P_IY])
    j = disturbances.table_end(w)
    if w.size > j:
        u_g, w_g, q_g = turbulence.evaluate(w, j, t)
        return derivatives_in_wind(t, x, u, p, d_mu, d_q, u_g, w_g, q_g)
    return derivatives(t, x, u, p, d_mu, d_q)


@njit(cache=True)
def wind_at(w: np.ndarray, t: float) -> tuple[float, float, float]:
    """(u_g, w_g, q_g) the plant flies in at t [m/s, m/s, rad/s] (zeros in calm air)."""
    j = disturbances.table_end(w)
    if w.size > j:
        return turbulence.evaluate(w, j, t)
    return 0.0, 0.0, 0.0


@njit(cache=True)
def substeps(period_s: float, h_max_s: float) -> int:
    """Number of physics sub-steps for one control period."""
    return max(1, int(math.ceil(period_s / h_max_s - 1e-9)))


#: RK4 with the aircraft model bound (cacheable, unlike a function argument).
_, _integrate = rk4_integrator(model_rhs)


@njit(cache=True)
def plant_step(t: float, x: np.ndarray, u: np.ndarray, p: np.ndarray, w: np.ndarray,
               period_s: float, h_max_s: float) -> np.ndarray:
    """State at t + period_s with ``u`` held (zero-order hold) from t."""
    n = substeps(period_s, h_max_s)
    x0 = apply_input(x, u, p)
    return _integrate(t, x0, period_s / n, n, u, p, w)


@njit(cache=True)
def truth(t: float, x: np.ndarray, u: np.ndarray, p: np.ndarray, w: np.ndarray,
          p_nominal: np.ndarray) -> np.ndarray:
    """Ground truth at (t, x) under input u: compound disturbances of Eq. (2) against the
    nominal model ``p_nominal`` (d_μ = μ̇ − f_μ − φ2 θ, d_q = q̇ − f − φ4 δ1LR, δ1LR the
    applied deflection), the external parts alone, μ̇, q̇, the specific force and the wind
    (u_g, w_g, q_g of :mod:`sitl.turbulence`; its effect is inside d_μ, d_q)."""
    x0 = apply_input(x, u, p)
    xdot = model_rhs(t, x0, u, p, w)
    f_mu, phi2, f_q, phi4 = control_model(p_nominal, x0[MU], x0[THETA], x0[Q])
    d_mu_ext, d_q_ext = disturbances.evaluate(w, t, p[P_IY])
    fx, fz = specific_force_body(p, x0, xdot[MU])
    out = np.empty(N_TRUTH)
    out[TRUTH_D_MU] = xdot[MU] - f_mu - phi2 * x0[THETA]
    out[TRUTH_D_Q] = xdot[Q] - f_q - phi4 * x0[DELTA1]
    out[TRUTH_DMU_EXT] = d_mu_ext
    out[TRUTH_DQ_EXT] = d_q_ext
    out[TRUTH_MU_DOT] = xdot[MU]
    out[TRUTH_Q_DOT] = xdot[Q]
    out[TRUTH_FX] = fx
    out[TRUTH_FZ] = fz
    u_g, w_g, q_g = wind_at(w, t)
    out[TRUTH_U_G] = u_g
    out[TRUTH_W_G] = w_g
    out[TRUTH_Q_G] = q_g
    return out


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


__all__ = ["plant_step", "truth", "model_rhs", "wind_at", "initial_state", "substeps", "H_MAX_S", "U_DELTA1"]
