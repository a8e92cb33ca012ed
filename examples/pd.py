"""The smallest law worth flying: cascaded proportional loops altitude → path angle → pitch
→ elevator, the file docs/own-controller.md writes from empty.

    μ_r = (ḣ_d − k_h (h − h_d)) / V
    θ_r = α_trim + μ_r + k_μ (μ_r − μ)
    δ1LR = δ_trim + (k_θ (θ_r − θ) − k_q q) / φ4

with φ4 the nominal elevator power of Eq. (2) and δ_trim the elevator of level flight at
α_trim. No integrator: a constant disturbance leaves an altitude offset (examples.lqr and
examples.adrc remove it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from autopilot import law
from autopilot import signals as sig
from sitl.aircraft import ALPHA0_RAD, P_V, control_model
from sitl.parameters import ParamBlock, param


@dataclass(frozen=True)
class PDParams(ParamBlock):
    k_h: float = param(1.0, 0.0, 100.0, "1/s", "altitude gain", "PD_K_H")
    k_mu: float = param(2.0, 0.0, 100.0, "-", "path-angle gain", "PD_K_MU")
    k_theta: float = param(400.0, 0.0, 1e5, "1/s^2", "pitch gain", "PD_K_TH")
    k_q: float = param(40.0, 0.0, 1e4, "1/s", "pitch-rate damping", "PD_K_Q")
    alpha_trim_rad: float = param(ALPHA0_RAD, -0.5, 0.5, "rad", "trim angle of attack", "PD_A_TRIM")


@njit(cache=True)       # delete this line and the law flies as plain Python
def step(p, s, est, ref, nominal, period_s):
    k_h, k_mu, k_theta, k_q, alpha_trim = p[0], p[1], p[2], p[3], p[4]
    h, mu, theta, q = est[0], est[1], est[2], est[3]
    h_d, h_d_dot = ref[0], ref[1]
    v = nominal[P_V]
    _, _, f_trim, phi4 = control_model(nominal, 0.0, alpha_trim, 0.0)
    mu_r = (h_d_dot - k_h * (h - h_d)) / v
    theta_r = alpha_trim + mu_r + k_mu * (mu_r - mu)
    delta = -f_trim / phi4 + (k_theta * (theta_r - theta) - k_q * q) / phi4
    out = np.zeros(sig.N_OUT)
    out[sig.DELTA1] = delta
    out[sig.MU_R] = mu_r
    out[sig.THETA_R] = theta_r
    return s.copy(), out


Law = law.Law(name="examples.pd:Law", params=PDParams(), n_state=1, step=step)
