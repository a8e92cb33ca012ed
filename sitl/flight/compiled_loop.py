"""The whole flight in one compiled loop for one law (:func:`sitl.flight.in_process.fly_compiled`,
sweeps, campaigns, the continuous-time reference): simulator, codec conversions and the
law's compiled kernels (:mod:`autopilot.kernels`).

Written for the paper's law; the template of every compiled law's loop
(:func:`autopilot.law_kernels.instantiate` rewrites the law binding below).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from autopilot import signals as sig
from autopilot.estimator import N_STATE as N_EST_STATE
from autopilot.law import N_REF
from sitl.link import hil
from sitl.plant import exogenous
from sitl.scenario import command_at
from sitl.simulator import diverged, sim_advance_at, sim_sense
from telemetry import history as hc

# ---- law binding: kernels_for() rewrites these lines for each law --------------------------
# isort: split
from autopilot.kernels import LAW, autopilot_compute, controller_step  # isort: skip

N_CTRL_STATE = LAW.n_state + N_REF
# ---- end of the law binding ---------------------------------------------------------------


@njit(cache=True, error_model="numpy")
def run_loop(pc, p, pn, w, x0, cmds, geo, cmap, u_fixed, period_us, steps, h_max, wire):
    """The whole flight in one compiled loop (:func:`sitl.flight.in_process.fly_compiled`):
    simulator histories, autopilot outputs, diverged. ``wire``: quantised as the frames are;
    else the law gets the exact states and no estimator."""
    sim = np.zeros((steps, hc.N_SIM))
    ap = np.zeros((steps, sig.N_OUT))
    x = x0.copy()
    s_ctrl = np.zeros(N_CTRL_STATE)
    s_est = np.zeros(N_EST_STATE)
    ring = np.zeros(1)   # no predictor: lockstep has no loop delay
    u = np.zeros(4)
    u[1] = u_fixed[0]
    u[2] = u_fixed[1]
    u[3] = u_fixed[2]
    period = period_us * 1e-6
    n = steps
    t_end, e_end = -1.0, exogenous(0.0, p, w)    # the plant's last stage (time, disturbances there)
    for k in range(steps):
        t_us = k * period_us
        t = t_us * 1e-6
        e = e_end if t == t_end else exogenous(t, p, w)    # the same float: the same disturbances
        h_cmd = command_at(cmds, t, x0[0])
        if wire:
            f = sim_sense(t_us, x, u, p, w, pn, geo, e)
            m = hil.state_measurement(f)
            s_est, s_ctrl, out, c = autopilot_compute(pc, s_est, s_ctrl, m, h_cmd, u_fixed, cmap, period,
                                                      ring, 0, 0)
            u = hil.controls_to_actuators(c, cmap)
        else:
            s_ctrl, out = controller_step(pc, s_ctrl, x[:4].copy(), h_cmd, period)
            u = np.empty(4)
            u[0] = out[sig.DELTA1]
            u[1] = u_fixed[0]
            u[2] = u_fixed[1]
            u[3] = u_fixed[2]
        row, x, t_end, e_end = sim_advance_at(t_us, x, u, p, w, pn, period_us, h_max, e)
        sim[k] = row
        ap[k] = out
        if diverged(x, out[sig.H_D]):
            n = k + 1
            break
    return sim[:n], ap[:n], n < steps


__all__ = ["loop_for", "run_loop"]


def loop_for(law):
    """:func:`run_loop` of this module instantiated for ``law`` (this module for the paper's law)."""
    import sys
    from pathlib import Path

    from autopilot.law_kernels import instantiate, kernels_for
    from autopilot.laws import eso

    if law is eso.LAW:
        return sys.modules[__name__].run_loop
    k = kernels_for(law)
    binding = (f"import sys as _sys  # noqa: E402\n\n_K = _sys.modules[{k.__name__!r}]\n"
               "LAW, autopilot_compute, controller_step = _K.LAW, _K.autopilot_compute, _K.controller_step\n\n"
               "N_CTRL_STATE = LAW.n_state + N_REF\n")
    return instantiate(Path(__file__), binding, law).run_loop
