"""The proposed controller (Figure 2): FTCD + nonlinear ESO + backstepping, one step.

Per control period, with estimate (h, μ, θ, q) at t_k:
  reference filter → (h_d, ḣ_d); Eq. (9) μ_r → FTCD → x_μr; ESO (15) → d̂_μ;
  Eq. (16) θ_r → FTCD → x_θr; Eq. (23) q_r → FTCD → x_qr; ESO (27) → d̂_q; Eq. (29) δ1LR.

Each FTCD and ESO is advanced over the period that ends at t_k with its input interpolated
between the previous and the current sample; the q-loop ESO uses the elevator that was held
over that period. State layout below; all blocks initialise on the first call (FTCD at the
first virtual control, ESO at the first measurement, d̂ = 0, reference at rest at h).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from autopilot import backstepping as bs
from autopilot import signals as sig
from autopilot.differentiator import N_STATE as FTCD_N
from autopilot.differentiator import P_SUBSTEPS, X2, ftcd_step
from autopilot.eso import DHAT, eso_step
from autopilot.eso import N_STATE as ESO_N
from autopilot.estimator import E_H, E_MU, E_Q, E_THETA
from autopilot.reference import reference_advance
from sitl.aircraft import P_V, control_model

# state layout
S_REF = 0          # [h_d, ḣ_d]
S_FT_MU = 2        # FTCD state (5)
S_FT_TH = 7
S_FT_Q = 12
S_ESO_MU = 17      # ESO state (3)
S_ESO_Q = 20
S_MU_PREV, S_TH_PREV, S_Q_PREV, S_DELTA_PREV, S_DRIFT_MU_PREV, S_FQ_PREV, S_CMD_PREV, S_INIT = range(23, 31)
N_STATE = 31
assert FTCD_N == 5 and ESO_N == 3  # layout above

# law parameter indices (LawParams field order)
L_K1, L_K2, L_K3, L_K4, L_LAMBDA1, L_DE_LIM = range(6)


@njit(cache=True)
def step(law: np.ndarray, eso_mu: np.ndarray, eso_q: np.ndarray, ftcd: np.ndarray,
         ref_zoh: np.ndarray, nominal: np.ndarray, s: np.ndarray, est: np.ndarray, h_cmd: float,
         period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(new state, output vector of :mod:`autopilot.signals`) for estimate ``est``."""
    out = np.zeros(sig.N_OUT)
    ns = s.copy()
    h, mu, theta, q = est[E_H], est[E_MU], est[E_THETA], est[E_Q]
    v = nominal[P_V]
    first = s[S_INIT] == 0.0
    ns[S_REF:S_REF + 2] = reference_advance(ref_zoh, s[S_REF:S_REF + 2], s[S_CMD_PREV], h, first)
    h_d = ns[S_REF]
    h_d_dot = ns[S_REF + 1]
    f_mu, phi2, f_q, phi4 = control_model(nominal, mu, theta, q)
    n_sub = int(ftcd[P_SUBSTEPS])

    z_h = h - h_d
    mu_r = bs.mu_r(law[L_K1], v, z_h, h_d_dot)
    ns[S_FT_MU:S_FT_MU + 5] = ftcd_step(ftcd, s[S_FT_MU:S_FT_MU + 5], mu_r, period_s)
    x_mu_r = ns[S_FT_MU + X2]

    drift_mu = f_mu + phi2 * theta
    if first:
        ns[S_ESO_MU:S_ESO_MU + 3] = eso_step(eso_mu, s[S_ESO_MU:S_ESO_MU + 3], mu, mu, drift_mu,
                                             drift_mu, period_s, n_sub)
    else:
        ns[S_ESO_MU:S_ESO_MU + 3] = eso_step(eso_mu, s[S_ESO_MU:S_ESO_MU + 3], s[S_MU_PREV], mu,
                                             s[S_DRIFT_MU_PREV], drift_mu, period_s, n_sub)
    d_mu_hat = ns[S_ESO_MU + DHAT]

    z_mu = mu - mu_r
    th_r = bs.theta_r(law[L_K2], law[L_LAMBDA1], v, phi2, z_mu, f_mu, d_mu_hat, x_mu_r)
    ns[S_FT_TH:S_FT_TH + 5] = ftcd_step(ftcd, s[S_FT_TH:S_FT_TH + 5], th_r, period_s)
    x_th_r = ns[S_FT_TH + X2]

    z_th = theta - th_r
    qr = bs.q_r(law[L_K3], law[L_LAMBDA1], z_th, x_th_r)
    ns[S_FT_Q:S_FT_Q + 5] = ftcd_step(ftcd, s[S_FT_Q:S_FT_Q + 5], qr, period_s)
    x_q_r = ns[S_FT_Q + X2]

    delta_prev = s[S_DELTA_PREV]
    if first:
        dq = f_q + phi4 * delta_prev
        ns[S_ESO_Q:S_ESO_Q + 3] = eso_step(eso_q, s[S_ESO_Q:S_ESO_Q + 3], q, q, dq, dq, period_s, n_sub)
    else:
        ns[S_ESO_Q:S_ESO_Q + 3] = eso_step(eso_q, s[S_ESO_Q:S_ESO_Q + 3], s[S_Q_PREV], q,
                                           s[S_FQ_PREV] + phi4 * delta_prev,
                                           f_q + phi4 * delta_prev, period_s, n_sub)
    d_q_hat = ns[S_ESO_Q + DHAT]

    z_q = q - qr
    delta = bs.elevator(law[L_K4], phi4, z_q, f_q, d_q_hat, x_q_r)
    lim = law[L_DE_LIM]
    delta = min(max(delta, -lim), lim)

    ns[S_MU_PREV] = mu
    ns[S_TH_PREV] = theta
    ns[S_Q_PREV] = q
    ns[S_DELTA_PREV] = delta
    ns[S_DRIFT_MU_PREV] = drift_mu
    ns[S_FQ_PREV] = f_q
    ns[S_CMD_PREV] = h_cmd
    ns[S_INIT] = 1.0

    out[sig.DELTA1] = delta
    out[sig.H_D] = h_d
    out[sig.H_D_DOT] = h_d_dot
    out[sig.MU_R] = mu_r
    out[sig.THETA_R] = th_r
    out[sig.Q_R] = qr
    out[sig.X_MU_R] = x_mu_r
    out[sig.X_THETA_R] = x_th_r
    out[sig.X_Q_R] = x_q_r
    out[sig.Z_H] = z_h
    out[sig.Z_MU] = z_mu
    out[sig.Z_THETA] = z_th
    out[sig.Z_Q] = z_q
    out[sig.D_MU_HAT] = d_mu_hat
    out[sig.D_Q_HAT] = d_q_hat
    out[sig.H_EST] = h
    out[sig.MU_EST] = mu
    return ns, out
