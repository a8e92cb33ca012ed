"""The compiled control step of :class:`autopilot.core.AutopilotCore` (numba, the hot path):
estimator, predictor and law from a wire measurement to the framed reply, the numerical
guard and its :class:`Fault` codes, the reference lead, and where each controller keeps
what the core reaches into (reference filter, applied elevator)."""

from __future__ import annotations

import enum
import math

import numpy as np
from numba import njit

from autopilot import acfb, eso_backstepping, ins, pid
from autopilot import signals as sig
from autopilot.controller import N_FLAT, O_EST, O_INS, O_LINK, O_NOM, ControllerKind, controller_step, estimate
from autopilot.eso import DHAT
from autopilot.estimator import P_G, S_H, S_MU, path_angle
from autopilot.predictor import P_USE_DHAT, predict
from autopilot.reference import reference_step
from sitl.aircraft import P_V, U_DELTA1, U_DELTA2, U_DELTA3, U_THROTTLE, control_model
from sitl.link import hil
from sitl.link.hil import M_H, M_VD, M_VE, M_VN
from sitl.scenario import Scenario, command_at

#: ControllerKind.ESO as the compiled code compares it (numba freezes the int).
_ESO = int(ControllerKind.ESO)


@njit(cache=True)
def autopilot_compute(kind: int, pc: np.ndarray, s_est: np.ndarray, s_ctrl: np.ndarray,
                      m: np.ndarray, h_cmd: float, u_fixed: np.ndarray, cmap: np.ndarray,
                      period_s: float, ring: np.ndarray, pos: int, n_pred: int):
    """(estimator state, controller state, outputs, 16 controls) for one wire measurement.

    With ``n_pred`` > 0 the controller flies on the estimate predicted ``n_pred`` periods
    ahead over the elevators held in ``ring`` (:func:`autopilot.predictor.predict`; the ESO
    law's disturbance estimates are held over the horizon when PRED_USE_DHAT is 1).
    """
    s_est, est = estimate(pc, s_est, m, period_s)
    if n_pred > 0:
        d_mu = 0.0
        d_q = 0.0
        if kind == _ESO and pc[O_LINK + P_USE_DHAT] >= 0.5:
            d_mu = s_ctrl[eso_backstepping.S_ESO_MU + DHAT]
            d_q = s_ctrl[eso_backstepping.S_ESO_Q + DHAT]
        est = predict(pc[O_NOM:O_LINK], est, ring, pos, n_pred, period_s, d_mu, d_q)
    s_ctrl, out = controller_step(kind, pc, s_ctrl, est, h_cmd, period_s)
    cmd = np.empty(4)
    cmd[U_DELTA1] = out[sig.DELTA1]
    cmd[U_DELTA2] = u_fixed[0]        # u_fixed: [δ2LR, δ3, throttle], the scenario's fixed effectors
    cmd[U_DELTA3] = u_fixed[1]
    cmd[U_THROTTLE] = u_fixed[2]
    return s_est, s_ctrl, out, hil.actuators_to_controls(cmd, cmap)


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



@njit(cache=True)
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


@njit(cache=True)
def guarded_compute(kind: int, pc: np.ndarray, s_est: np.ndarray, s_ctrl: np.ndarray,
                    m: np.ndarray, h_cmd: float, u_fixed: np.ndarray, cmap: np.ndarray,
                    period_s: float, ring: np.ndarray, pos: int, n_pred: int):
    """:func:`autopilot_compute` and the numerical guard: (…, controls, fault code).

    The elevator in ``out`` is clamped to the effector limit of the channel map (the
    controls already are, by :func:`sitl.hil.actuators_to_controls`).
    """
    s_est, s_ctrl, out, controls = autopilot_compute(kind, pc, s_est, s_ctrl, m, h_cmd, u_fixed,
                                                     cmap, period_s, ring, pos, n_pred)
    fault = numeric_fault(s_est, s_ctrl, out, m)
    lim = cmap[hil.CM_ELEVATOR_LIM]
    if abs(out[sig.DELTA1]) > lim:
        out[sig.DELTA1] = min(max(out[sig.DELTA1], -lim), lim)
    return s_est, s_ctrl, out, controls, fault


@njit(cache=True)
def autopilot_step(kind: int, pc: np.ndarray, s_est: np.ndarray, s_ctrl: np.ndarray, v: np.ndarray,
                   t: float, cmds: np.ndarray, h0: float, h_cmd_override: float, u_fixed: np.ndarray,
                   cmap: np.ndarray, period_s: float, buf: np.ndarray, time_usec: int, seq: int,
                   wire: np.ndarray, ring: np.ndarray, pos: int, n_pred: int):
    """One control step from HIL_STATE wire fields ``v`` (float64[16], wire order) to the
    framed reply, in one compiled call (the hot path): :func:`sitl.hil.wire_to_measurement`,
    :func:`command_at` (``h_cmd_override`` NaN: the schedule), :func:`guarded_compute` and
    :func:`sitl.hil.controls_frame_into` (``wire`` = [mode, flags, sysid, compid]).
    ``t`` [s] is the time the command schedule is read at (the state's time plus the
    predicted horizon). Returns (outputs, reply length, fault code).

    The new estimator and controller states and the reply are written into ``s_est``,
    ``s_ctrl`` and ``buf`` in place: output arguments, against the house style, because
    boxing fresh arrays per step is a measurable share of the step (sitl/flight/bench.py). On a
    fault the caller re-initialises both states and frames the held output instead
    (:meth:`AutopilotCore._on_fault`).
    """
    m = hil.wire_to_measurement(v[2], v[5], v[9], v[10], v[11], v[12], v[13], v[15])
    h_cmd = command_at(cmds, t, h0) if math.isnan(h_cmd_override) else h_cmd_override
    s_e, s_c, out, controls, fault = guarded_compute(kind, pc, s_est, s_ctrl, m, h_cmd, u_fixed,
                                                     cmap, period_s, ring, pos, n_pred)
    s_est[:] = s_e
    s_ctrl[:] = s_c
    n = hil.controls_frame_into(buf, time_usec, controls, wire[0], wire[1], seq, wire[2], wire[3])
    return out, n, fault


@njit(cache=True)
def autopilot_sensor_step(kind: int, pc: np.ndarray, s_ins: np.ndarray, s_est: np.ndarray,
                          s_ctrl: np.ndarray, imu: np.ndarray, t: float, cmds: np.ndarray, h0: float,
                          h_cmd_override: float, u_fixed: np.ndarray, cmap: np.ndarray, period_s: float,
                          buf: np.ndarray, time_usec: int, seq: int, wire: np.ndarray, ring: np.ndarray,
                          pos: int, n_pred: int):
    """:func:`autopilot_step` from a HIL_SENSOR sample ``imu`` (decoded, sitl.hil IMU_*):
    the INS (:func:`autopilot.ins.ins_imu`) makes the measurement the estimator takes from
    HIL_STATE in state mode, then the same guarded step and reply. ``s_ins`` is written in
    place too; a non-finite INS state is a NON_FINITE fault."""
    s_i, m = ins.ins_imu(pc[O_INS:N_FLAT], s_ins, imu, pc[O_EST + P_G], pc[O_NOM + P_V], period_s)
    h_cmd = command_at(cmds, t, h0) if math.isnan(h_cmd_override) else h_cmd_override
    s_e, s_c, out, controls, fault = guarded_compute(kind, pc, s_est, s_ctrl, m, h_cmd, u_fixed,
                                                     cmap, period_s, ring, pos, n_pred)
    if fault == _NONE:
        for i in range(ins.N_X):
            if not math.isfinite(s_i[i]):
                fault = _NON_FINITE
    s_ins[:] = s_i
    s_est[:] = s_e
    s_ctrl[:] = s_c
    n = hil.controls_frame_into(buf, time_usec, controls, wire[0], wire[1], seq, wire[2], wire[3])
    return out, n, fault


#: Where each controller keeps its reference filter [h_d, ḣ_d] and the command of its
#: previous step (keyed by ControllerKind; an int kind finds its member: IntEnum hashes alike).
REF_SLOTS = {ControllerKind.ESO: (eso_backstepping.S_REF, eso_backstepping.S_CMD_PREV),
             ControllerKind.ACFB: (acfb.S_REF, acfb.S_CMD_PREV), ControllerKind.PID: (pid.S_REF, pid.S_CMD_PREV)}


@njit(cache=True)
def reference_lead(ref_zoh: np.ndarray, s_ctrl: np.ndarray, i_ref: int, i_cmd: int, n: int) -> None:
    """Step the controller's reference filter n periods ahead on its current command (in
    place): the filter is time-invariant, so from then on it gives h_d(t + n T), the
    reference the predicted state at t + n T is to meet."""
    for _ in range(n):
        s_ctrl[i_ref:i_ref + 2] = reference_step(ref_zoh, s_ctrl[i_ref:i_ref + 2], s_ctrl[i_cmd])


#: Where a controller's observer reads the elevator held over the last period (the ESO of
#: Eq. (27) takes φ4 δ as a known input). While the output is held or fading, the elevator
#: actually sent goes there (back-calculation): otherwise the ESO books the difference
#: between its law's δ and the applied one as disturbance, fights the fade, and the
#: recovery from a 1 s outage diverges (measured). The comparators have no such input.
APPLIED_ELEVATOR_SLOT = {ControllerKind.ESO: eso_backstepping.S_DELTA_PREV}


def trim_elevator_rad(sc: Scenario) -> float:
    """δ1LR of the nominal model in level flight at the scenario's initial α, q = 0 (q̇ = 0 in Eq. (2))."""
    _, _, f_q, phi4 = control_model(sc.nominal.to_array(), 0.0, sc.alpha0_rad, 0.0)
    return -f_q / phi4



__all__ = ["APPLIED_ELEVATOR_SLOT", "EST_H_DEVIATION_MAX_M", "EST_MU_DEVIATION_MAX_RAD", "REF_SLOTS", "STATE_MAX",
           "Fault", "autopilot_compute", "autopilot_sensor_step", "autopilot_step", "guarded_compute",
           "numeric_fault", "reference_lead", "trim_elevator_rad"]
