"""The control step for a law written in plain Python (issue 22): the same compiled blocks
as :mod:`autopilot.kernels` (estimator, predictor, reference, guard, codec) around a Python
call of the law's ``init`` and ``step``. Same functions, same signatures, as the compiled
kernels, so the core and the harness call either without knowing which; the cost is the
Python law itself and a few more compiled calls per step (docs/own-controller.md)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

from autopilot import ins
from autopilot.control_step import estimate_ahead, guard, law_controls, law_reference, law_result, sent_controls
from autopilot.controller import O_EST, O_INS, O_LAW, O_LINK, O_NOM
from autopilot.estimator import P_G
from autopilot.law import N_REF, R_INIT, Law
from sitl.aircraft import P_V
from sitl.link import hil
from sitl.scenario import command_at


def python_kernels(law: Law) -> SimpleNamespace:
    """:mod:`autopilot.kernels`' step functions for the plain-Python ``law``."""
    i_dmu, i_dq = law.disturbance_slots or (-1, -1)

    def controller_step(pc, s_ctrl, est, h_cmd, period_s):
        ref = law_reference(pc, s_ctrl, est, h_cmd, period_s)
        n = s_ctrl.size - N_REF
        p, nominal = pc[O_LAW:], pc[O_NOM:O_LINK]
        s = s_ctrl[:n].copy()
        if s_ctrl[n + R_INIT] != 1.0:
            s = np.asarray(law.init(p, s, est, ref[:4], nominal), dtype=np.float64)
        ns, out = law.step(p, s, est, ref[:4], nominal, period_s)
        return law_result(s_ctrl, np.asarray(ns, dtype=np.float64), np.array(out, dtype=np.float64), est, ref)

    def autopilot_compute(pc, s_est, s_ctrl, m, h_cmd, u_fixed, cmap, period_s, ring, pos, n_pred):
        s_est, est = estimate_ahead(pc, s_est, s_ctrl, m, period_s, ring, pos, n_pred, i_dmu, i_dq)
        s_ctrl, out = controller_step(pc, s_ctrl, est, h_cmd, period_s)
        return s_est, s_ctrl, out, law_controls(out, u_fixed, cmap)

    def guarded_compute(pc, s_est, s_ctrl, m, h_cmd, u_fixed, cmap, period_s, ring, pos, n_pred):
        s_est, s_ctrl, out, controls = autopilot_compute(pc, s_est, s_ctrl, m, h_cmd, u_fixed, cmap, period_s,
                                                         ring, pos, n_pred)
        return s_est, s_ctrl, out, controls, guard(s_est, s_ctrl, out, m, cmap)

    def _compute(m, t, cmds, h0, h_cmd_override, pc, s_est, s_ctrl, u_fixed, cmap, period_s, ring, pos, n_pred):
        h_cmd = command_at(cmds, t, h0) if math.isnan(h_cmd_override) else h_cmd_override
        s_e, s_c, out, controls, fault = guarded_compute(pc, s_est, s_ctrl, m, h_cmd, u_fixed, cmap, period_s,
                                                         ring, pos, n_pred)
        s_est[:] = s_e
        s_ctrl[:] = s_c
        return out, controls, fault

    def _frame(out, controls, fault, fade_w, fade_from, held_rad, u_fixed, cmap, buf, time_usec, seq, wire):
        controls = sent_controls(out, controls, fault, fade_w, fade_from, held_rad, u_fixed, cmap)
        n = hil.controls_frame_into(buf, time_usec, controls, wire[0], wire[1], seq, wire[2], wire[3], wire[4])
        return out, n, fault

    def autopilot_step(pc, s_est, s_ctrl, v, t, cmds, h0, h_cmd_override, u_fixed, cmap, period_s, buf,
                       time_usec, seq, wire, ring, pos, n_pred, fade_w=0.0, fade_from=0.0, held_rad=0.0):
        m = hil.wire_to_measurement(v[2], v[5], v[9], v[10], v[11], v[12], v[13], v[15])
        out, controls, fault = _compute(m, t, cmds, h0, h_cmd_override, pc, s_est, s_ctrl, u_fixed, cmap,
                                        period_s, ring, pos, n_pred)
        return _frame(out, controls, fault, fade_w, fade_from, held_rad, u_fixed, cmap, buf, time_usec, seq, wire)

    def autopilot_sensor_step(pc, s_ins, s_est, s_ctrl, imu, t, cmds, h0, h_cmd_override, u_fixed, cmap,
                              period_s, buf, time_usec, seq, wire, ring, pos, n_pred, fade_w=0.0, fade_from=0.0,
                              held_rad=0.0):
        s_i, m = ins.ins_imu(pc[O_INS:O_LAW], s_ins, imu, pc[O_EST + P_G], pc[O_NOM + P_V], period_s)
        out, controls, fault = _compute(m, t, cmds, h0, h_cmd_override, pc, s_est, s_ctrl, u_fixed, cmap,
                                        period_s, ring, pos, n_pred)
        if fault == 0 and not np.all(np.isfinite(s_i[:ins.N_X])):
            fault = 1      # Fault.NON_FINITE
        s_ins[:] = s_i
        return _frame(out, controls, fault, fade_w, fade_from, held_rad, u_fixed, cmap, buf, time_usec, seq, wire)

    return SimpleNamespace(controller_step=controller_step, autopilot_compute=autopilot_compute,
                           guarded_compute=guarded_compute, autopilot_step=autopilot_step,
                           autopilot_sensor_step=autopilot_sensor_step, compiled=False)


__all__ = ["python_kernels"]
