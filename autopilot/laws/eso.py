"""The proposed controller (Figure 2): FTCD + nonlinear ESO + backstepping, one step; the
first client of the controller interface (:mod:`autopilot.law`).

Per control period, with estimate (h, μ, θ, q) at t_k and the reference (h_d, ḣ_d):
  Eq. (9) μ_r → FTCD → x_μr; ESO (15) → d̂_μ;
  Eq. (16) θ_r → FTCD → x_θr; Eq. (23) q_r → FTCD → x_qr; ESO (27) → d̂_q; Eq. (29) δ1LR.

Each FTCD and ESO is advanced over the period that ends at t_k with its input interpolated
between the previous and the current sample; the q-loop ESO uses the elevator that was held
over that period. State layout below; all blocks initialise on the first call (FTCD at the
first virtual control, ESO at the first measurement, d̂ = 0; the autopilot starts the
reference at rest at h).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from autopilot import backstepping as bs
from autopilot import signals as sig
from autopilot.backstepping import LawParams
from autopilot.differentiator import N_STATE as FTCD_N
from autopilot.differentiator import P_SUBSTEPS, X2, FTCDParams, ftcd_step
from autopilot.eso import DHAT, XHAT, ESOParams, eso_step
from autopilot.eso import N_STATE as ESO_N
from autopilot.estimator import E_H, E_MU, E_Q, E_THETA
from autopilot.law import REF_HD, REF_HD_DOT, Law, keep_state
from sitl.aircraft import P_V, control_model

# state layout
S_FT_MU = 0        # FTCD state (5)
S_FT_TH = 5
S_FT_Q = 10
S_ESO_MU = 15      # ESO state (3)
S_ESO_Q = 18
S_MU_PREV, S_TH_PREV, S_Q_PREV, S_DELTA_PREV, S_DRIFT_MU_PREV, S_FQ_PREV, S_INIT = range(21, 28)
N_STATE = 28
assert FTCD_N == 5 and ESO_N == 3  # layout above

# law parameter indices (LawParams field order)
L_K1, L_K2, L_K3, L_K4, L_LAMBDA1, L_DE_LIM = range(6)
#: The law's flat parameters: LawParams, the μ-loop ESO, the q-loop ESO, the FTCD (each in
#: field order; offsets derived from the blocks).
_SIZES = (len(LawParams.table()), len(ESOParams.table()), len(ESOParams.table()), len(FTCDParams.table()))
P_LAW, P_EMU, P_EQ, P_FTCD, N_P = (int(o) for o in np.concatenate([[0], np.cumsum(_SIZES)]))


@njit(cache=True, error_model="numpy")
def step(p: np.ndarray, s: np.ndarray, est: np.ndarray, ref: np.ndarray, nominal: np.ndarray,
         period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(new state, output vector of :mod:`autopilot.signals`) for estimate ``est`` and
    reference ``ref`` (the :mod:`autopilot.law` interface)."""
    law, eso_mu, eso_q, ftcd = p[P_LAW:P_EMU], p[P_EMU:P_EQ], p[P_EQ:P_FTCD], p[P_FTCD:N_P]
    out = np.zeros(sig.N_OUT)
    ns = s.copy()
    h, mu, theta, q = est[E_H], est[E_MU], est[E_THETA], est[E_Q]
    v = nominal[P_V]
    first = s[S_INIT] == 0.0
    h_d = ref[REF_HD]
    h_d_dot = ref[REF_HD_DOT]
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


def flatten(cp, period_s: float) -> np.ndarray:
    """The law's parameters from :class:`autopilot.controller.ControllerParams` ``cp``."""
    return np.concatenate([cp.law.to_array(), cp.eso_mu.to_array(), cp.eso_q.to_array(), cp.ftcd.to_array()])


def observer_error(s: np.ndarray) -> tuple[float, float]:
    """(μ − μ̂ [rad], q − q̂ [rad/s]) of the two ESOs at their last update."""
    return (float(s[S_MU_PREV] - s[S_ESO_MU + XHAT]), float(s[S_Q_PREV] - s[S_ESO_Q + XHAT]))


LAW = Law(name="eso", params=None, n_state=N_STATE, step=step, init=keep_state, flatten=flatten,
          doc="FTCD + nonlinear ESO + backstepping (Figure 2, Eqs. 9, 16, 23, 29)",
          applied_elevator_slot=S_DELTA_PREV, disturbance_slots=(S_ESO_MU + DHAT, S_ESO_Q + DHAT),
          observer_error=observer_error, select=lambda cp: cp)
