"""Where the reference resumes when the law is re-initialised mid-flight (issue 24).

The reference filter (Section 5's h_d) is a function of the scenario's time and commands, not
of the aircraft: the estimator, observers and differentiators restart from the measured state
after a gap, but h_d goes on where the flight is. Restarting it at rest at the measured
altitude (as at t = 0) during the climb drops its ḣ_d of up to 1 m/s: the aircraft, climbing,
overshoots a reference that has to start climbing again (0.5 m after an autopilot restart at
t = 30 s), and the error against the scenario's h_d grew to 2.3 m (in memory, measured).

* The same autopilot after a stale stream or a long gap (:func:`resumed`): its own reference,
  with its command (a ground station's target included), stepped over the gap.
* A new autopilot joining a flight in progress (a restart, :func:`scheduled`): the scenario's
  reference at the state's time (:func:`autopilot.reference.scheduled_reference`); a target a
  ground station had set in the dead autopilot's life is not known to it (as after a reboot).

Either is written into the controller state's reference slots with ``R_INIT`` = 2
(:func:`seed`): the law initialises on its next step from the estimate, the reference goes on.
"""

from __future__ import annotations

import numpy as np

from autopilot.controller import O_REFZ
from autopilot.law import N_REF, R_CMD_PREV, R_HD, R_INIT
from autopilot.reference import reference_step, scheduled_reference
from sitl.link.units import wire_altitude_m

#: ``R_INIT`` of a reference written by :func:`seed`: the law is still to initialise.
SEEDED = 2.0


def resumed(law, periods: int) -> np.ndarray | None:
    """[h_d, ḣ_d, command] of the reference in ``law.s_ctrl`` (:class:`autopilot.core_state.LawState`)
    stepped ``periods`` ahead on its held command; None when it has not started."""
    s_ctrl, i = law.s_ctrl, law.s_ctrl.size - N_REF
    if s_ctrl[i + R_INIT] == 0.0:
        return None
    s = s_ctrl[i + R_HD:i + R_HD + 2].copy()
    for _ in range(max(periods, 0)):
        s = reference_step(law.pc[O_REFZ:O_REFZ + 6], s, s_ctrl[i + R_CMD_PREV])
    return np.array([s[0], s[1], s_ctrl[i + R_CMD_PREV]])


def scheduled(law, period_us: int, time_usec: int) -> np.ndarray | None:
    """[h_d, ḣ_d, command] of the scenario's reference (``law.cmds`` from ``law.h0``, started at
    the wire altitude as the first life's) one period before ``time_usec`` (the next step
    advances it to the state's time); None at t = 0."""
    k = int(round(time_usec / period_us))
    if k < 1:
        return None
    ref = scheduled_reference(law.pc[O_REFZ:O_REFZ + 6], law.cmds, wire_altitude_m(law.h0), law.h0, period_us, k)
    return ref[k - 1].copy()


def seed(s_ctrl: np.ndarray, ref: np.ndarray) -> None:
    """Write ``ref`` ([h_d, ḣ_d, command]) into the reference slots of ``s_ctrl`` (in place)."""
    i = s_ctrl.size - N_REF
    s_ctrl[i + R_HD:i + R_HD + 2] = ref[:2]
    s_ctrl[i + R_CMD_PREV] = ref[2]
    s_ctrl[i + R_INIT] = SEEDED
