"""The compiled control step of :class:`autopilot.core.AutopilotCore` for one law (numba,
the hot path): estimator, predictor, reference, the law and the guard, from a wire
measurement to the framed reply in one compiled call.

This module is written for the paper's law (:mod:`autopilot.laws.eso`) and is the
template of every compiled law's kernels: :func:`kernels_for` writes a copy with the law
binding below pointed at another law into the kernel cache directory and imports it, so
each law's step is inlined into its own kernels (numba freezes a global function at
compile time; a function passed as an argument would be neither inlined nor cached) and
flies at the built-in laws' speed, with one definition of the loop for all of them.

The three steps between the hot entry (:func:`autopilot_step`) and the law are inlined into
their callers at numba's IR level (``inline="always"``): a jitted callee is otherwise
compiled, optimised and machine-coded on its own and then linked into, and optimised again
with, each caller, so every level of the chain paid for everything beneath it (a cold
autopilot warm-up took 15-20 % more CPU, measured: issue 20 item 4). Called from Python they
are still compiled functions of their own.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from autopilot import ins
from autopilot.control_step import (
    estimate_ahead,
    guard,
    law_controls,
    law_reference,
    law_result,
    sent_controls,
)
from autopilot.controller import O_EST, O_INS, O_LAW, O_LINK, O_NOM
from autopilot.estimator import P_G
from autopilot.law import N_REF, R_INIT
from sitl.aircraft import P_V
from sitl.link import hil
from sitl.link.sign_kernel import seal_into
from sitl.scenario import command_at

# ---- law binding: kernels_for() rewrites these lines for each law --------------------------
# isort: split
from autopilot.laws.eso import LAW  # isort: skip

law_step = LAW.step
law_init = LAW.init
I_DMU, I_DQ = LAW.disturbance_slots or (-1, -1)
# ---- end of the law binding ---------------------------------------------------------------


@njit(cache=True, inline="always", error_model="numpy")
def controller_step(pc: np.ndarray, s_ctrl: np.ndarray, est: np.ndarray, h_cmd: float, period_s: float):
    """(new controller state, output vector) of the law for estimate ``est`` and command
    ``h_cmd`` [m]: the reference (:func:`autopilot.control_step.law_reference`), the law's
    ``init`` on its first step, its ``step`` (the :mod:`autopilot.law` interface)."""
    ref = law_reference(pc, s_ctrl, est, h_cmd, period_s)
    n = s_ctrl.size - N_REF
    p = pc[O_LAW:]
    nominal = pc[O_NOM:O_LINK]
    s = s_ctrl[:n]
    if s_ctrl[n + R_INIT] != 1.0:      # 0: fresh, 2: reference seeded (autopilot.rejoin)
        s = law_init(p, s, est, ref[:4], nominal)
    ns, out = law_step(p, s, est, ref[:4], nominal, period_s)
    return law_result(s_ctrl, ns, out, est, ref)


@njit(cache=True, inline="always", error_model="numpy")
def autopilot_compute(pc: np.ndarray, s_est: np.ndarray, s_ctrl: np.ndarray, m: np.ndarray, h_cmd: float,
                      u_fixed: np.ndarray, cmap: np.ndarray, period_s: float, ring: np.ndarray, pos: int,
                      n_pred: int):
    """(estimator state, controller state, outputs, 16 controls) for one wire measurement.

    With ``n_pred`` > 0 the law flies on the estimate predicted ``n_pred`` periods ahead over
    the elevators held in ``ring`` (:func:`autopilot.control_step.estimate_ahead`)."""
    s_est, est = estimate_ahead(pc, s_est, s_ctrl, m, period_s, ring, pos, n_pred, I_DMU, I_DQ)
    s_ctrl, out = controller_step(pc, s_ctrl, est, h_cmd, period_s)
    return s_est, s_ctrl, out, law_controls(out, u_fixed, cmap)


@njit(cache=True, inline="always", error_model="numpy")
def guarded_compute(pc: np.ndarray, s_est: np.ndarray, s_ctrl: np.ndarray, m: np.ndarray, h_cmd: float,
                    u_fixed: np.ndarray, cmap: np.ndarray, period_s: float, ring: np.ndarray, pos: int,
                    n_pred: int):
    """:func:`autopilot_compute` and the numerical guard: (…, controls, fault code)."""
    s_est, s_ctrl, out, controls = autopilot_compute(pc, s_est, s_ctrl, m, h_cmd, u_fixed, cmap, period_s,
                                                     ring, pos, n_pred)
    fault = guard(s_est, s_ctrl, out, m, cmap)
    return s_est, s_ctrl, out, controls, fault


@njit(cache=True, error_model="numpy")
def autopilot_step(pc: np.ndarray, s_est: np.ndarray, s_ctrl: np.ndarray, v: np.ndarray, t: float,
                   cmds: np.ndarray, h0: float, h_cmd_override: float, u_fixed: np.ndarray, cmap: np.ndarray,
                   period_s: float, buf: np.ndarray, time_usec: int, seq: int, wire: np.ndarray,
                   ring: np.ndarray, pos: int, n_pred: int, fade_w: float = 0.0, fade_from: float = 0.0,
                   held_rad: float = 0.0):
    """One control step from HIL_STATE wire fields ``v`` (float64[16], wire order) to the
    framed reply, in one compiled call (the hot path): :func:`sitl.hil.wire_to_measurement`,
    :func:`command_at` (``h_cmd_override`` NaN: the schedule), :func:`guarded_compute` and
    :func:`sitl.hil.controls_frame_into` (``wire`` = [mode, flags, sysid, compid, incompat] and
    the signing words :func:`sitl.link.sign_kernel.seal_into` signs the reply with).
    ``t`` [s] is the time the command schedule is read at (the state's time plus the
    predicted horizon). The reply carries :func:`autopilot.control_step.sent_controls`
    (``fade_w``, ``fade_from``, ``held_rad``: the failsafe's hold and fade, and the elevator a
    fault holds), framed once. Returns (outputs, reply length, fault code).

    The new estimator and controller states and the reply are written into ``s_est``,
    ``s_ctrl`` and ``buf`` in place: output arguments, against the house style, because
    boxing fresh arrays per step is a measurable share of the step (sitl/flight/bench.py). On a
    fault the reply holds ``held_rad`` and the caller re-initialises both states
    (:meth:`AutopilotCore._on_fault`).
    """
    m = hil.wire_to_measurement(v[2], v[5], v[9], v[10], v[11], v[12], v[13], v[15])
    h_cmd = command_at(cmds, t, h0) if math.isnan(h_cmd_override) else h_cmd_override
    s_e, s_c, out, controls, fault = guarded_compute(pc, s_est, s_ctrl, m, h_cmd, u_fixed, cmap, period_s,
                                                     ring, pos, n_pred)
    s_est[:] = s_e
    s_ctrl[:] = s_c
    controls = sent_controls(out, controls, fault, fade_w, fade_from, held_rad, u_fixed, cmap)
    n = hil.controls_frame_into(buf, time_usec, controls, wire[0], wire[1], seq, wire[2], wire[3], wire[4])
    if wire[4] & hil.IFLAG_SIGNED:
        seal_into(buf, n, wire)      # signed here if the link gave the core its key (sign_kernel)
    return out, n, fault


@njit(cache=True, error_model="numpy")
def autopilot_sensor_step(pc: np.ndarray, s_ins: np.ndarray, s_est: np.ndarray, s_ctrl: np.ndarray,
                          imu: np.ndarray, t: float, cmds: np.ndarray, h0: float, h_cmd_override: float,
                          u_fixed: np.ndarray, cmap: np.ndarray, period_s: float, buf: np.ndarray,
                          time_usec: int, seq: int, wire: np.ndarray, ring: np.ndarray, pos: int, n_pred: int,
                          fade_w: float = 0.0, fade_from: float = 0.0, held_rad: float = 0.0):
    """:func:`autopilot_step` from a HIL_SENSOR sample ``imu`` (decoded, sitl.hil IMU_*):
    the INS (:func:`autopilot.ins.ins_imu`) makes the measurement the estimator takes from
    HIL_STATE in state mode, then the same guarded step and reply. ``s_ins`` is written in
    place too; a non-finite INS state is a NON_FINITE fault."""
    s_i, m = ins.ins_imu(pc[O_INS:O_LAW], s_ins, imu, pc[O_EST + P_G], pc[O_NOM + P_V], period_s)
    h_cmd = command_at(cmds, t, h0) if math.isnan(h_cmd_override) else h_cmd_override
    s_e, s_c, out, controls, fault = guarded_compute(pc, s_est, s_ctrl, m, h_cmd, u_fixed, cmap, period_s,
                                                     ring, pos, n_pred)
    if fault == 0:
        for i in range(ins.N_X):
            if not math.isfinite(s_i[i]):
                fault = 1      # Fault.NON_FINITE
    s_ins[:] = s_i
    s_est[:] = s_e
    s_ctrl[:] = s_c
    controls = sent_controls(out, controls, fault, fade_w, fade_from, held_rad, u_fixed, cmap)
    n = hil.controls_frame_into(buf, time_usec, controls, wire[0], wire[1], seq, wire[2], wire[3], wire[4])
    if wire[4] & hil.IFLAG_SIGNED:
        seal_into(buf, n, wire)      # signed here if the link gave the core its key (sign_kernel)
    return out, n, fault


__all__ = ["autopilot_compute", "autopilot_sensor_step", "autopilot_step", "controller_step", "guarded_compute"]
