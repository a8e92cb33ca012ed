"""Comparator: adaptive command-filtered backstepping (no ESO), in the spirit of the
compared controller of Section 5 (Farrell et al. 2009 command-filtered backstepping with
compensated tracking errors; lumped disturbances estimated by σ-modified adaptive laws).

Design model (Eq. (2), sin μ ≈ μ): ḣ = V μ, μ̇ = f_μ + φ2 θ + d_μ, θ̇ = q,
q̇ = f + φ4 δ1LR + d_q, a strict-feedback chain with input gains g = (V, φ2, 1, φ4).
Tracking errors z_h = h − h_d, z_μ = μ − μ_c, z_θ = θ − θ_c, z_q = q − q_c; compensated
errors z̄ = z − ξ. Virtual controls (superscript 0: before the command filter):

    μ_c⁰ = (−k1 z_h + ḣ_d)/V                            → filter → μ_c, μ̇_c
    θ_c⁰ = (−k2 z_μ − f_μ − d̂_μ + μ̇_c − z̄_h/V)/φ2       → filter → θ_c, θ̇_c
    q_c⁰ = −k3 z_θ + θ̇_c − φ2 z̄_μ                       → filter → q_c, q̇_c
    δ⁰   = (−k4 z_q − f − d̂_q + q̇_c − z̄_θ)/φ4,   δ1LR = sat(δ⁰)

Each filter is ω²/(s² + 2ζω s + ω²) (exact ZOH discretisation; its state after the current
input is used, so the filtered command carries no extra sample of delay). Compensation
(Farrell et al.; explicit Euler over the period, the ξ_{i+1} of the previous period):

    ξ̇_h = −k1 ξ_h + V (μ_c − μ_c⁰) + V ξ_μ
    ξ̇_μ = −k2 ξ_μ + φ2 (θ_c − θ_c⁰) + φ2 ξ_θ
    ξ̇_θ = −k3 ξ_θ + (q_c − q_c⁰) + ξ_q
    ξ̇_q = −k4 ξ_q + φ4 (δ1LR − δ⁰)                      (elevator saturation)

so that, with d̃ = d − d̂, z̄̇_h = −k1 z̄_h + V z̄_μ, z̄̇_μ = −k2 z̄_μ − z̄_h/V + φ2 z̄_θ + d̃_μ,
z̄̇_θ = −k3 z̄_θ − φ2 z̄_μ + z̄_q, z̄̇_q = −k4 z̄_q − z̄_θ + d̃_q. With

    L = z̄_h²/(2V²) + ½(z̄_μ² + z̄_θ² + z̄_q²) + d̃_μ²/(2γ_μ) + d̃_q²/(2γ_q)

the couplings cancel and, for constant d, the σ-modified adaptive laws

    d̂̇_μ = γ_μ (z̄_μ − σ_μ d̂_μ),   d̂̇_q = γ_q (z̄_q − σ_q d̂_q)

give L̇ ≤ −Σ k_i (weighted) z̄_i² − ½σ_μ d̃_μ² − ½σ_q d̃_q² + const (uniform ultimate
boundedness). The weight 1/V² on the altitude error (backstepping on z_h/V, the error in
path-angle units) is a design choice: the unweighted L = ½Σz̄² puts −V z̄_h in θ_c⁰ and gives
the (z̄_h, z̄_μ) pair s² + (k1 + k2)s + k1 k2 + V², a mode at ≈ V rad/s with ζ ≈ 0.3 that the
estimator's μ̂ lag destabilises (on the wire it diverges once the estimator's accelerometer
low-pass EST_W_A is ≤ 100 rad/s); weighted, the pair is s² + (k1 + k2)s + k1 k2 + 1 and the
defaults stay bounded down to EST_W_A = 40 rad/s.

The adaptive laws assume slowly varying disturbances, so this design degrades under the
paper's time-varying ones: d̂ follows d only through the adaptation dynamics ≈ γ/(s² + ks + γ).
First call: reference at rest at h, each filter at rest at its first virtual control,
ξ = 0, d̂ = 0.

Default tuning (Section 5 scenario, 1 kHz and 500 Hz, wire and exact states, all 64
uncertainty corners bounded; worst max |h − h_d| 0.25 m, 0.021 m after 20 s, |δ1LR| ≤ 5.1°):
  * k1..k4 = 5, 10, 20, 40 1/s: the paper's k1 = 5 for the altitude loop, then a factor-2
    time-scale separation per inner loop (k3, k4 matter little beyond that: the q loop has
    ample authority, φ4 ≈ −3400 rad/s² per rad).
  * ω = 150 rad/s, ζ = 0.9: filters well above the fastest loop (k4 = 40), ωT ≤ 0.3 at
    500 Hz. Slower filters cost tracking and margin (ω = 40 diverges with EST_W_A = 60).
  * γ_μ = k2²/2 = 50, γ_q = k4²/2 = 800 1/s²: each adaptation loop γ/(s² + ks + γ) damped at
    ζ ≈ 0.7, i.e. adaptation slower than the error loop it rides on. Larger γ_μ or k1 track
    better with the default estimator (γ_μ = 200: 0.06 m) but have no margin against μ̂ lag:
    with EST_W_A = 60 rad/s γ_μ = 200 and k1 = 20 diverge; the defaults keep γ_μ ×3 (and
    ×2 at EST_W_A = 40).
  * σ_μ = σ_q = 1e-3 s: leakage time constant 1/(γ_μ σ_μ) = 20 s, so the σ-modification
    bounds the estimates without biasing them much (σ_μ = 0.1 gives 6× the error after 20 s).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from autopilot import signals as sig
from autopilot.command_filter import discretise as cf_discretise
from autopilot.command_filter import filter_step
from autopilot.estimator import E_H, E_MU, E_Q, E_THETA
from autopilot.law import REF_HD, REF_HD_DOT, Law, keep_state
from sitl.aircraft import ELEVATOR_LIMIT_RAD, P_V, control_model
from sitl.parameters import ParamBlock, param


@dataclass(frozen=True)
class ACFBParams(ParamBlock):
    k1: float = param(5.0, 1e-3, 100.0, "1/s", "altitude gain", "CF_K1")
    k2: float = param(10.0, 1e-3, 100.0, "1/s", "path-angle gain", "CF_K2")
    k3: float = param(20.0, 1e-3, 100.0, "1/s", "pitch gain", "CF_K3")
    k4: float = param(40.0, 1e-3, 200.0, "1/s", "pitch-rate gain", "CF_K4")
    omega_rad_s: float = param(150.0, 1.0, 1000.0, "rad/s", "command-filter ω_n", "CF_OMEGA")
    zeta: float = param(0.9, 0.1, 5.0, "-", "command-filter ζ", "CF_ZETA")
    gamma_mu: float = param(50.0, 0.0, 1e5, "1/s^2", "adaptation gain γ_μ", "CF_GAMMA_MU")
    gamma_q: float = param(800.0, 0.0, 1e5, "1/s^2", "adaptation gain γ_q", "CF_GAMMA_Q")
    sigma_mu: float = param(0.001, 0.0, 10.0, "s", "σ-modification, μ loop", "CF_SIGMA_MU")
    sigma_q: float = param(0.001, 0.0, 10.0, "s", "σ-modification, q loop", "CF_SIGMA_Q")
    elevator_limit_rad: float = param(ELEVATOR_LIMIT_RAD, 0.01, 1.5, "rad", "commanded |δ1LR| limit", "CF_DE_LIM")


(A_K1, A_K2, A_K3, A_K4, A_OMEGA, A_ZETA, A_GMU, A_GQ, A_SMU, A_SQ, A_DE_LIM) = range(11)
#: Flat parameters: ACFBParams (field order), then the command filter's ZOH transition.
N_A = len(ACFBParams.table())
S_CMU, S_CTH, S_CQ = 0, 2, 4
S_XI_H, S_XI_MU, S_XI_TH, S_XI_Q, S_DMU, S_DQ, S_INIT = range(6, 13)
N_STATE = 13


@njit(cache=True, error_model="numpy")
def step(p: np.ndarray, s: np.ndarray, est: np.ndarray, ref: np.ndarray, nominal: np.ndarray,
         period_s: float):
    """(new state, outputs) of one control period (the :mod:`autopilot.law` interface)."""
    pa, cf_zoh = p[:N_A], p[N_A:]
    out = np.zeros(sig.N_OUT)
    ns = s.copy()
    h, mu, theta, q = est[E_H], est[E_MU], est[E_THETA], est[E_Q]
    v = nominal[P_V]
    first = s[S_INIT] == 0.0
    h_d, h_d_dot = ref[REF_HD], ref[REF_HD_DOT]
    f_mu, phi2, f_q, phi4 = control_model(nominal, mu, theta, q)
    k1, k2, k3, k4 = pa[A_K1], pa[A_K2], pa[A_K3], pa[A_K4]
    T = period_s
    # compensation states of the previous period (the ξ_{i+1} coupling uses these)
    xi_h, xi_mu, xi_th, xi_q = s[S_XI_H], s[S_XI_MU], s[S_XI_TH], s[S_XI_Q]

    # altitude → path angle
    z_h = h - h_d
    mu_c0 = (-k1 * z_h + h_d_dot) / v
    if first:
        ns[S_CMU] = mu_c0
        ns[S_CMU + 1] = 0.0
    else:
        ns[S_CMU:S_CMU + 2] = filter_step(cf_zoh, s[S_CMU:S_CMU + 2], mu_c0)
    mu_c, mu_c_dot = ns[S_CMU], ns[S_CMU + 1]
    ns[S_XI_H] = xi_h + T * (-k1 * xi_h + v * (mu_c - mu_c0) + v * xi_mu)
    zb_h = z_h - ns[S_XI_H]

    # path angle → pitch
    z_mu = mu - mu_c
    d_mu_hat = s[S_DMU]
    th_c0 = (-k2 * z_mu - f_mu - d_mu_hat + mu_c_dot - zb_h / v) / phi2
    if first:
        ns[S_CTH] = th_c0
        ns[S_CTH + 1] = 0.0
    else:
        ns[S_CTH:S_CTH + 2] = filter_step(cf_zoh, s[S_CTH:S_CTH + 2], th_c0)
    th_c, th_c_dot = ns[S_CTH], ns[S_CTH + 1]
    ns[S_XI_MU] = xi_mu + T * (-k2 * xi_mu + phi2 * (th_c - th_c0) + phi2 * xi_th)
    zb_mu = z_mu - ns[S_XI_MU]

    # pitch → pitch rate
    z_th = theta - th_c
    q_c0 = -k3 * z_th + th_c_dot - phi2 * zb_mu
    if first:
        ns[S_CQ] = q_c0
        ns[S_CQ + 1] = 0.0
    else:
        ns[S_CQ:S_CQ + 2] = filter_step(cf_zoh, s[S_CQ:S_CQ + 2], q_c0)
    q_c, q_c_dot = ns[S_CQ], ns[S_CQ + 1]
    ns[S_XI_TH] = xi_th + T * (-k3 * xi_th + (q_c - q_c0) + xi_q)
    zb_th = z_th - ns[S_XI_TH]

    # pitch rate → elevator
    z_q = q - q_c
    d_q_hat = s[S_DQ]
    delta0 = (-k4 * z_q - f_q - d_q_hat + q_c_dot - zb_th) / phi4
    lim = pa[A_DE_LIM]
    delta = min(max(delta0, -lim), lim)
    ns[S_XI_Q] = xi_q + T * (-k4 * xi_q + phi4 * (delta - delta0))
    zb_q = z_q - ns[S_XI_Q]

    # σ-modified adaptive laws driven by the compensated errors
    ns[S_DMU] = d_mu_hat + T * pa[A_GMU] * (zb_mu - pa[A_SMU] * d_mu_hat)
    ns[S_DQ] = d_q_hat + T * pa[A_GQ] * (zb_q - pa[A_SQ] * d_q_hat)
    ns[S_INIT] = 1.0

    out[sig.DELTA1] = delta
    out[sig.H_D] = h_d
    out[sig.H_D_DOT] = h_d_dot
    out[sig.MU_R] = mu_c
    out[sig.THETA_R] = th_c
    out[sig.Q_R] = q_c
    out[sig.X_MU_R] = mu_c_dot
    out[sig.X_THETA_R] = th_c_dot
    out[sig.X_Q_R] = q_c_dot
    out[sig.Z_H] = z_h
    out[sig.Z_MU] = z_mu
    out[sig.Z_THETA] = z_th
    out[sig.Z_Q] = z_q
    out[sig.D_MU_HAT] = d_mu_hat
    out[sig.D_Q_HAT] = d_q_hat
    out[sig.H_EST] = h
    out[sig.MU_EST] = mu
    return ns, out


def flatten(block: ACFBParams, period_s: float) -> np.ndarray:
    """ACFBParams and the command filter discretised for ``period_s``."""
    return np.concatenate([block.to_array(), cf_discretise(block.omega_rad_s, block.zeta, period_s)])


LAW = Law(name="acfb", params=None, n_state=N_STATE, step=step, init=keep_state, flatten=flatten,
          doc="adaptive command-filtered backstepping (comparator)", select=lambda cp: cp.acfb)
