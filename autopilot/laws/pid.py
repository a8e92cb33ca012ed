"""Comparator: cascaded PID altitude → flight-path angle/pitch → pitch rate, of the kind
PX4's fixed-wing attitude controller and a TECS-like height loop fly.

    climb_sp = clamp(ḣ_d + K_h (h_d − h), ±climb_max);   γ_sp = asin(climb_sp / V)
    θ_sp = clamp(γ_sp + α_trim + K_γ (γ_sp − μ) + I_γ, ±θ_max),  İ_γ = K_iγ (γ_sp − μ)
    q_sp = clamp((θ_sp − θ)/τ_θ, ±q_max)                       (PX4 FW_P_TC)
    δ1LR = δ_trim + (K_p e_q + I_q + K_ff q_sp) / φ4,   e_q = q_sp − q,  İ_q = K_i e_q

Gains are in units of the loops they close: the rate loop is scaled by the nominal elevator
power φ4 (as PX4 scales by airspeed), so K_p is a bandwidth in 1/s. Integrators are clamped
(anti-windup) and frozen while the elevator saturates.

Default tuning (Section 5 scenario, 1 kHz and 500 Hz, wire and exact states, all 64
uncertainty corners bounded; worst max |h − h_d| 1.6 m, 0.18 m after 20 s, |δ1LR| ≤ 6.3°):
  * I_max = 600 rad/s², i.e. |I_q/φ4| ≤ 10° = 40 % of the elevator travel (PX4's
    FW_PR_IMAX default is 0.4). The former 50 rad/s² (≈ 0.8°) could not hold the moment the
    off-trim α of the disturbance rejection needs (C_mα Δα at |Δα| ≈ 20° is ≈ 180 rad/s²):
    the rate loop lost q_sp by > 100°/s and the altitude error reached 26 m.
  * K_γ = 2, K_iγ = 5 1/s: with θ following θ_sp the path-angle loop is
    μ̇ ≈ φ2 ((1 + K_γ) e_γ + I_γ) + d_μ, crossover φ2 (1 + K_γ) ≈ 14 rad/s with the integral
    zero ≈ 1.7 rad/s (K_γ = 1, K_iγ = 2 gave twice the error). K_h, K_γ and K_iγ can each be
    doubled and stay well damped, also with a laggier estimator (EST_W_A = 40 rad/s); more
    aggressive sets (K_iγ = 15, K_h = 2 with K_iγ = 10, K_h = 3 with K_γ = 1) fall into an
    elevator limit cycle with μ̂ lag, so they are not used.
  * The rest as before: K_h = 1 1/s, τ_θ = 0.1 s, rate loop K_p = 40 1/s, K_i = 400 1/s².
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from autopilot import signals as sig
from autopilot.estimator import E_H, E_MU, E_Q, E_THETA
from autopilot.law import REF_HD, REF_HD_DOT, Law, block_array, keep_state
from sitl.aircraft import ALPHA0_RAD, DEG, ELEVATOR_LIMIT_RAD, P_V, control_model
from sitl.parameters import ParamBlock, param


@dataclass(frozen=True)
class PIDParams(ParamBlock):
    k_h: float = param(1.0, 0.0, 100.0, "1/s", "altitude → climb-rate gain", "PID_K_H")
    climb_max_m_s: float = param(10.0, 0.1, 100.0, "m/s", "climb-rate limit", "PID_CLIMB_MAX")
    k_gamma: float = param(2.0, 0.0, 100.0, "-", "path-angle P gain", "PID_K_GAM")
    ki_gamma: float = param(5.0, 0.0, 1000.0, "1/s", "path-angle I gain", "PID_KI_GAM")
    alpha_trim_rad: float = param(ALPHA0_RAD, -0.5, 0.5, "rad", "trim angle of attack", "PID_A_TRIM")
    theta_max_rad: float = param(45 * DEG, 0.01, 1.5, "rad", "pitch set-point limit", "PID_TH_MAX")
    tau_theta_s: float = param(0.1, 0.01, 10.0, "s", "pitch loop time constant", "PID_TAU_TH")
    q_max_rad_s: float = param(2.0, 0.01, 20.0, "rad/s", "pitch-rate set-point limit", "PID_Q_MAX")
    k_p: float = param(40.0, 0.0, 1e4, "1/s", "rate P (as bandwidth)", "PID_K_P")
    k_i: float = param(400.0, 0.0, 1e6, "1/s^2", "rate I", "PID_K_I")
    k_ff: float = param(0.0, 0.0, 1e3, "1/s", "rate feed-forward", "PID_K_FF")
    i_max: float = param(600.0, 0.0, 1e4, "rad/s^2", "rate integrator clamp", "PID_I_MAX")
    i_gamma_max_rad: float = param(0.8, 0.0, 1.5, "rad", "path-angle integrator clamp", "PID_IG_MAX")
    elevator_limit_rad: float = param(ELEVATOR_LIMIT_RAD, 0.01, 1.5, "rad", "commanded |δ1LR| limit", "PID_DE_LIM")


(K_H, CLIMB_MAX, K_GAM, KI_GAM, A_TRIM, TH_MAX, TAU_TH, Q_MAX, K_P, K_I, K_FF, I_MAX, IG_MAX,
 DE_LIM) = range(14)
S_IG, S_IQ, S_SAT, S_INIT = range(4)
N_STATE = 4


@njit(cache=True, error_model="numpy")
def step(pp: np.ndarray, s: np.ndarray, est: np.ndarray, ref: np.ndarray, nominal: np.ndarray,
         period_s: float):
    """(new state, outputs) of one control period (the :mod:`autopilot.law` interface)."""
    out = np.zeros(sig.N_OUT)
    ns = s.copy()
    h, mu, theta, q = est[E_H], est[E_MU], est[E_THETA], est[E_Q]
    v = nominal[P_V]
    h_d, h_d_dot = ref[REF_HD], ref[REF_HD_DOT]
    f_mu, phi2, f_q, phi4 = control_model(nominal, mu, theta, q)
    # trim elevator of the nominal model at the trim angle of attack, level flight
    _, _, f_trim, _ = control_model(nominal, 0.0, pp[A_TRIM], 0.0)
    delta_trim = -f_trim / phi4
    T = period_s

    climb = min(max(h_d_dot + pp[K_H] * (h_d - h), -pp[CLIMB_MAX]), pp[CLIMB_MAX])
    gamma_sp = math.asin(min(max(climb / v, -1.0), 1.0))
    e_g = gamma_sp - mu
    frozen = s[S_SAT] != 0.0
    ig = s[S_IG]
    if not frozen:
        ig = min(max(ig + T * pp[KI_GAM] * e_g, -pp[IG_MAX]), pp[IG_MAX])
    th_sp = min(max(gamma_sp + pp[A_TRIM] + pp[K_GAM] * e_g + ig, -pp[TH_MAX]), pp[TH_MAX])
    q_sp = min(max((th_sp - theta) / pp[TAU_TH], -pp[Q_MAX]), pp[Q_MAX])
    e_q = q_sp - q
    iq = s[S_IQ]
    if not frozen:
        iq = min(max(iq + T * pp[K_I] * e_q, -pp[I_MAX]), pp[I_MAX])
    raw = delta_trim + (pp[K_P] * e_q + iq + pp[K_FF] * q_sp) / phi4
    lim = pp[DE_LIM]
    delta = min(max(raw, -lim), lim)

    ns[S_IG] = ig
    ns[S_IQ] = iq
    ns[S_SAT] = 1.0 if delta != raw else 0.0
    ns[S_INIT] = 1.0
    out[sig.DELTA1] = delta
    out[sig.H_D] = h_d
    out[sig.H_D_DOT] = h_d_dot
    out[sig.MU_R] = gamma_sp
    out[sig.THETA_R] = th_sp
    out[sig.Q_R] = q_sp
    out[sig.Z_H] = h - h_d
    out[sig.Z_MU] = mu - gamma_sp
    out[sig.Z_THETA] = theta - th_sp
    out[sig.Z_Q] = -e_q
    out[sig.H_EST] = h
    out[sig.MU_EST] = mu
    return ns, out


LAW = Law(name="pid", params=None, n_state=N_STATE, step=step, init=keep_state, flatten=block_array,
          doc="cascaded PID (comparator)", select=lambda cp: cp.pid)
