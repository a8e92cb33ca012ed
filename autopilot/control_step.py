"""The law-independent parts of the compiled control step of
:class:`autopilot.core.AutopilotCore` (numba, the hot path): the estimate the law flies on
(estimator and delay predictor), the reference filter the autopilot runs for every law, the
law's result completed and guarded (numerical guard and its :class:`Fault` codes, the
elevator limit), the reference lead and the trim elevator. The per-law kernels that call a
law between them are :mod:`autopilot.kernels`; a plain-Python law flies through
:mod:`autopilot.law_python`."""

from __future__ import annotations

import enum
import math

import numpy as np
from numba import njit

from autopilot import signals as sig
from autopilot.controller import O_LINK, O_NOM, O_REFC, O_REFZ, estimate
from autopilot.estimator import E_H, E_MU, E_Q, E_THETA, S_H, S_MU, path_angle
from autopilot.law import N_REF, R_BLEND, R_BLEND_T, R_CMD_PREV, R_HD, R_HD_DOT, R_INIT, R_OFF, R_OFF_DOT
from autopilot.predictor import P_USE_DHAT, predict
from autopilot.reference import reference_advance, reference_step
from autopilot.rejoin import SEEDED, blend
from sitl.aircraft import P_V, U_DELTA1, U_DELTA2, U_DELTA3, U_THROTTLE, control_model
from sitl.link import hil
from sitl.link.hil import M_H, M_VD, M_VE, M_VN
from sitl.scenario import Scenario


@njit(cache=True, error_model="numpy", inline="always")
def estimate_ahead(pc: np.ndarray, s_est: np.ndarray, s_ctrl: np.ndarray, m: np.ndarray, period_s: float,
                   ring: np.ndarray, pos: int, n_pred: int, i_dmu: int, i_dq: int):
    """(estimator state, estimate [h, μ, θ, q]) for measurement ``m``. With ``n_pred`` > 0
    the estimate is predicted ``n_pred`` periods ahead over the elevators held in ``ring``
    (:func:`autopilot.predictor.predict`); the law's disturbance estimates (its state slots
    ``i_dmu``, ``i_dq``; −1: none) are held over the horizon when PRED_USE_DHAT is 1."""
    s_est, est = estimate(pc, s_est, m, period_s)
    if n_pred > 0:
        d_mu = 0.0
        d_q = 0.0
        if i_dmu >= 0 and pc[O_LINK + P_USE_DHAT] >= 0.5:
            d_mu = s_ctrl[i_dmu]
            d_q = s_ctrl[i_dq]
        est = predict(pc[O_NOM:O_LINK], est, ring, pos, n_pred, period_s, d_mu, d_q)
    return s_est, est


@njit(cache=True, error_model="numpy", inline="always")
def law_reference(pc: np.ndarray, s_ctrl: np.ndarray, est: np.ndarray, h_cmd: float, period_s: float) -> np.ndarray:
    """[h_d, ḣ_d, ḧ_d, h_cmd] the law's step takes as ``ref`` (:mod:`autopilot.law`), then the
    filter's [h_d, ḣ_d]: the reference filter (its state
    after the law's in ``s_ctrl``) at rest at the estimated altitude on the first step, else
    advanced one period on the command held since the last; ḧ_d from the filter's equation
    with the command now in force. A rejoin blend (:func:`autopilot.rejoin.blend`) adds its
    offset, begun on its first step at the one that puts the law's reference at the estimate
    (h, V sin μ; V the nominal airspeed); then [o₀, ȯ₀, t] of the blend (zeros: none)."""
    n = s_ctrl.size - N_REF
    first = s_ctrl[n + R_INIT] == 0.0
    hd = reference_advance(pc[O_REFZ:O_REFZ + 6], s_ctrl[n + R_HD:n + R_HD + 2], s_ctrl[n + R_CMD_PREV],
                           est[E_H], first)
    ref = np.empty(9)
    ref[0] = hd[0]
    ref[1] = hd[1]
    ref[2] = pc[O_REFC] * (h_cmd - hd[0]) - pc[O_REFC + 1] * hd[1]
    ref[3] = h_cmd
    ref[4] = hd[0]
    ref[5] = hd[1]
    ref[6:] = 0.0
    w = s_ctrl[n + R_BLEND]
    if w > 0.0:
        if s_ctrl[n + R_INIT] == SEEDED:
            o0, od0, t = est[E_H] - hd[0], pc[O_NOM + P_V] * math.sin(est[E_MU]) - hd[1], 0.0
        else:
            o0, od0, t = s_ctrl[n + R_OFF], s_ctrl[n + R_OFF_DOT], s_ctrl[n + R_BLEND_T] + period_s
        o, od, odd, over = blend(o0, od0, w, t)
        if not over:
            ref[0] += o
            ref[1] += od
            ref[2] += odd
            ref[6] = o0
            ref[7] = od0
            ref[8] = t
    return ref


@njit(cache=True, error_model="numpy", inline="always")
def law_result(s_ctrl: np.ndarray, ns: np.ndarray, out: np.ndarray, est: np.ndarray, ref: np.ndarray):
    """(controller state, outputs) after the law's step: its new state ``ns``, then the
    reference slots (``ref`` of :func:`law_reference`; the blend ends with its offset); the
    filter's reference (the scenario's, never the blend's) and the estimate flown on written
    into ``out``."""
    full = s_ctrl.copy()
    n = s_ctrl.size - N_REF
    full[:n] = ns
    full[n + R_HD] = ref[4]
    full[n + R_HD_DOT] = ref[5]
    full[n + R_CMD_PREV] = ref[3]
    full[n + R_INIT] = 1.0
    full[n + R_OFF] = ref[6]
    full[n + R_OFF_DOT] = ref[7]
    full[n + R_BLEND_T] = ref[8]
    if ref[6] == 0.0 and ref[7] == 0.0:
        full[n + R_BLEND] = 0.0
    out[sig.H_D] = ref[4]
    out[sig.H_D_DOT] = ref[5]
    out[sig.H_EST] = est[E_H]
    out[sig.MU_EST] = est[E_MU]
    out[sig.THETA_EST] = est[E_THETA]
    out[sig.Q_EST] = est[E_Q]
    return full, out


@njit(cache=True, error_model="numpy", inline="always")
def effector_controls(delta_rad: float, u_fixed: np.ndarray, cmap: np.ndarray) -> np.ndarray:
    """The 16 normalised controls of elevator ``delta_rad`` [rad] and the scenario's fixed
    effectors ``u_fixed`` ([δ2LR, δ3, throttle]) through the channel map
    (:func:`sitl.link.hil.actuators_to_controls`)."""
    cmd = np.empty(4)
    cmd[U_DELTA1] = delta_rad
    cmd[U_DELTA2] = u_fixed[0]
    cmd[U_DELTA3] = u_fixed[1]
    cmd[U_THROTTLE] = u_fixed[2]
    return hil.actuators_to_controls(cmd, cmap)


@njit(cache=True, error_model="numpy", inline="always")
def law_controls(out: np.ndarray, u_fixed: np.ndarray, cmap: np.ndarray) -> np.ndarray:
    """The 16 normalised controls for the law's elevator (:func:`effector_controls`)."""
    return effector_controls(out[sig.DELTA1], u_fixed, cmap)


class Fault(enum.IntEnum):
    """Why the numerical guard replaced the output (latched; the ``fault`` output column)."""

    NONE = 0
    NON_FINITE = 1   # NaN/inf in the elevator command or in an estimator/controller state
    DIVERGED = 2     # a state beyond STATE_MAX, or an estimate far from its measurement


#: Fault codes as the compiled code returns them (numba freezes the ints).
_NONE, _NON_FINITE, _DIVERGED = int(Fault.NONE), int(Fault.NON_FINITE), int(Fault.DIVERGED)


#: Numerical-guard bounds: an estimate this far from the measurement it filters, or any
#: estimator/controller state this large, is a diverging computation, not flight.
EST_H_DEVIATION_MAX_M = 50.0
EST_MU_DEVIATION_MAX_RAD = 0.5
STATE_MAX = 1e9



@njit(cache=True, error_model="numpy")
def numeric_fault(s_est: np.ndarray, s_ctrl: np.ndarray, out: np.ndarray, m: np.ndarray) -> int:
    """:class:`Fault` code of one step's result (NONE when sound)."""
    if not math.isfinite(out[sig.DELTA1]):
        return _NON_FINITE
    big = False
    for i in range(s_est.size):
        if not math.isfinite(s_est[i]):
            return _NON_FINITE
        big = big or abs(s_est[i]) > STATE_MAX
    for i in range(s_ctrl.size):
        if not math.isfinite(s_ctrl[i]):
            return _NON_FINITE
        big = big or abs(s_ctrl[i]) > STATE_MAX
    if big or abs(s_est[S_H] - m[M_H]) > EST_H_DEVIATION_MAX_M:
        return _DIVERGED
    if abs(s_est[S_MU] - path_angle(m[M_VN], m[M_VE], m[M_VD])) > EST_MU_DEVIATION_MAX_RAD:
        return _DIVERGED
    return _NONE


@njit(cache=True, error_model="numpy")
def guard(s_est: np.ndarray, s_ctrl: np.ndarray, out: np.ndarray, m: np.ndarray, cmap: np.ndarray) -> int:
    """The numerical guard on one step's result (:func:`numeric_fault`), then the elevator in
    ``out`` clamped to the effector limit of the channel map (the controls already are, by
    :func:`sitl.hil.actuators_to_controls`)."""
    fault = numeric_fault(s_est, s_ctrl, out, m)
    lim = cmap[hil.CM_ELEVATOR_LIM]
    if abs(out[sig.DELTA1]) > lim:
        out[sig.DELTA1] = min(max(out[sig.DELTA1], -lim), lim)
    return fault


@njit(cache=True, error_model="numpy")
def sent_controls(out: np.ndarray, controls: np.ndarray, fault: int, fade_w: float, fade_from: float,
                  held_rad: float, u_fixed: np.ndarray, cmap: np.ndarray) -> np.ndarray:
    """What the reply carries, decided before it is framed (framed once, by the compiled
    step): the law's ``controls``; on a fault the held elevator ``held_rad`` [rad]; while held
    or fading (``fade_w`` > 0, the failsafe's weight) the bumpless transfer
    δ = δ_law + w (δ_held − δ_law) from ``fade_from`` [rad], written into ``out`` too."""
    if fault != _NONE:
        return effector_controls(held_rad, u_fixed, cmap)
    if fade_w > 0.0:
        d = out[sig.DELTA1] + fade_w * (fade_from - out[sig.DELTA1])
        out[sig.DELTA1] = d
        return effector_controls(d, u_fixed, cmap)
    return controls


@njit(cache=True, error_model="numpy")
def reference_lead(ref_zoh: np.ndarray, s_ctrl: np.ndarray, n: int) -> None:
    """Step the reference filter (after the law's state in ``s_ctrl``) n periods ahead on its
    current command (in place): the filter is time-invariant, so from then on it gives
    h_d(t + n T), the reference the predicted state at t + n T is to meet."""
    i = s_ctrl.size - N_REF
    for _ in range(n):
        s_ctrl[i + R_HD:i + R_HD + 2] = reference_step(ref_zoh, s_ctrl[i + R_HD:i + R_HD + 2], s_ctrl[i + R_CMD_PREV])


def trim_elevator_rad(sc: Scenario) -> float:
    """δ1LR of the nominal model in level flight at the scenario's initial α, q = 0 (q̇ = 0 in Eq. (2))."""
    _, _, f_q, phi4 = control_model(sc.nominal.to_array(), 0.0, sc.alpha0_rad, 0.0)
    return -f_q / phi4


__all__ = ["EST_H_DEVIATION_MAX_M", "EST_MU_DEVIATION_MAX_RAD", "STATE_MAX", "Fault", "estimate_ahead", "guard",
           "effector_controls", "law_controls", "law_reference", "law_result", "numeric_fault", "reference_lead",
           "sent_controls", "trim_elevator_rad"]
