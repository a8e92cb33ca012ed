"""Cascaded linear ADRC: linear extended state observers with Gao's bandwidth
parameterisation (Z. Gao, "Scaling and bandwidth-parameterization based controller tuning",
Proc. American Control Conference 2003, pp. 4989-4996; the ADRC idea is J. Han's, "From PID
to active disturbance rejection control", IEEE Trans. Ind. Electron. 56(3), 2009).

Each loop treats everything but the control gain b0 as one "total disturbance" that a
linear ESO estimates and the law cancels; the only model used is b0 (from Eq. (2) of the
nominal aircraft), and each loop is tuned by two numbers, its controller bandwidth ω_c and
observer bandwidth ω_o (all observer poles at −ω_o, all controller poles at −ω_c):

* altitude → path angle (proportional, with the reference's feed-forward):
  μ_r = (ḣ_d − k_h (h − h_d)) / V,   μ̇_r = (ḧ_d − k_h (ḣ − ḣ_d)) / V with ḣ = V μ;
* path angle, first order, μ̇ = b_μ θ + F_μ, b_μ = φ2: LESO [μ̂, F̂_μ] with gains
  (2ω_oμ, ω_oμ²), and θ_r = (ω_cμ (μ_r − μ̂) + μ̇_r − F̂_μ) / b_μ;
* pitch, second order, θ̈ = b_θ δ1LR + F_θ, b_θ = φ4: LESO [θ̂, θ̂̇, F̂_θ] with gains
  (3ω_oθ, 3ω_oθ², ω_oθ³), and δ1LR = (ω_cθ² (θ_r − θ̂) − 2ω_cθ θ̂̇ − F̂_θ) / b_θ.

The observers are integrated by explicit Euler over the period with the elevator held over
it (which the autopilot overwrites while its own output is held or fading:
``applied_elevator_slot``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from autopilot import law
from autopilot import signals as sig
from autopilot.estimator import E_H, E_MU, E_THETA
from autopilot.law import REF_HD, REF_HD_DDOT, REF_HD_DOT
from sitl.aircraft import ELEVATOR_LIMIT_RAD, P_V, control_model
from sitl.parameters import ParamBlock, param


@dataclass(frozen=True)
class ADRCParams(ParamBlock):
    """The loops' bandwidths (Gao 2003: ω_o 4-5 × ω_c; each loop 2-3 × faster than the one
    around it). Defaults: the best of a 48-point grid on the paper scenario (docs/own-controller.md)."""

    k_h: float = param(4.0, 0.0, 100.0, "1/s", "altitude loop gain", "ADRC_K_H")
    wc_mu: float = param(8.0, 0.01, 1e3, "rad/s", "path-angle controller bandwidth ω_cμ", "ADRC_WC_MU")
    wo_mu: float = param(40.0, 0.01, 1e3, "rad/s", "path-angle observer bandwidth ω_oμ", "ADRC_WO_MU")
    wc_th: float = param(25.0, 0.01, 1e3, "rad/s", "pitch controller bandwidth ω_cθ", "ADRC_WC_TH")
    wo_th: float = param(100.0, 0.01, 1e3, "rad/s", "pitch observer bandwidth ω_oθ", "ADRC_WO_TH")
    elevator_limit_rad: float = param(ELEVATOR_LIMIT_RAD, 0.01, 1.5, "rad", "commanded |δ1LR| limit", "ADRC_DE_LIM")


(P_KH, P_WC_MU, P_WO_MU, P_WC_TH, P_WO_TH, P_DE_LIM) = range(6)
#: State: μ-loop LESO [μ̂, F̂_μ], θ-loop LESO [θ̂, θ̂̇, F̂_θ], the θ_r and elevator of the last
#: step (held over the period the observers integrate), initialised flag.
S_MU, S_FMU, S_TH, S_THD, S_FTH, S_THR_PREV, S_DELTA_PREV, S_INIT = range(8)
N_STATE = 8


@njit(cache=True)
def init(p: np.ndarray, s: np.ndarray, est: np.ndarray, ref: np.ndarray, nominal: np.ndarray) -> np.ndarray:
    """Observers at the first estimate, the disturbances at 0, the elevator at level trim."""
    s0 = s.copy()
    s0[S_MU] = est[E_MU]
    s0[S_TH] = est[E_THETA]
    s0[S_THR_PREV] = est[E_THETA]
    _, _, f_q, phi4 = control_model(nominal, 0.0, est[E_THETA], 0.0)
    s0[S_DELTA_PREV] = -f_q / phi4
    return s0


@njit(cache=True)
def step(p: np.ndarray, s: np.ndarray, est: np.ndarray, ref: np.ndarray, nominal: np.ndarray,
         period_s: float):
    """(new state, outputs) of one control period (module docstring)."""
    h, mu, theta = est[E_H], est[E_MU], est[E_THETA]
    v = nominal[P_V]
    _, b_mu, _, b_th = control_model(nominal, mu, theta, 0.0)
    T = period_s
    ns = s.copy()
    # observers over the period that ends now: θ_r and δ held over it are the inputs
    wo = p[P_WO_MU]
    e = mu - s[S_MU]
    ns[S_MU] = s[S_MU] + T * (s[S_FMU] + b_mu * theta + 2.0 * wo * e)
    ns[S_FMU] = s[S_FMU] + T * (wo * wo * e)
    wo = p[P_WO_TH]
    e = theta - s[S_TH]
    ns[S_TH] = s[S_TH] + T * (s[S_THD] + 3.0 * wo * e)
    ns[S_THD] = s[S_THD] + T * (s[S_FTH] + b_th * s[S_DELTA_PREV] + 3.0 * wo * wo * e)
    ns[S_FTH] = s[S_FTH] + T * (wo * wo * wo * e)

    # altitude → path angle
    k_h = p[P_KH]
    e_h = h - ref[REF_HD]
    mu_r = (ref[REF_HD_DOT] - k_h * e_h) / v
    mu_r_dot = (ref[REF_HD_DDOT] - k_h * (v * mu - ref[REF_HD_DOT])) / v
    # path angle → pitch (first-order ADRC)
    th_r = (p[P_WC_MU] * (mu_r - ns[S_MU]) + mu_r_dot - ns[S_FMU]) / b_mu
    # pitch → elevator (second-order ADRC)
    wc = p[P_WC_TH]
    raw = (wc * wc * (th_r - ns[S_TH]) - 2.0 * wc * ns[S_THD] - ns[S_FTH]) / b_th
    lim = p[P_DE_LIM]
    delta = min(max(raw, -lim), lim)
    ns[S_THR_PREV] = th_r
    ns[S_DELTA_PREV] = delta
    ns[S_INIT] = 1.0

    out = np.zeros(sig.N_OUT)
    out[sig.DELTA1] = delta
    out[sig.MU_R] = mu_r
    out[sig.THETA_R] = th_r
    out[sig.Z_H] = e_h
    out[sig.Z_MU] = mu - mu_r
    out[sig.Z_THETA] = theta - th_r
    out[sig.D_MU_HAT] = ns[S_FMU]
    out[sig.D_Q_HAT] = ns[S_FTH]
    return ns, out


Law = law.Law(name="examples.adrc:Law", params=ADRCParams(), n_state=N_STATE, step=step, init=init,
              applied_elevator_slot=S_DELTA_PREV,
              doc="cascaded linear-ESO ADRC, Gao's bandwidth parameterisation (ACC 2003)")
