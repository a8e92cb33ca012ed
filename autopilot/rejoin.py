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

import math

import numpy as np
from numba import njit

from autopilot.controller import O_REFZ
from autopilot.law import N_REF, R_BLEND, R_CMD_PREV, R_HD, R_INIT
from autopilot.reference import reference_step, scheduled_reference
from sitl.link.units import wire_altitude_m

#: ``R_INIT`` of a reference written by :func:`seed`: the law is still to initialise.
SEEDED = 2.0
#: ω_b [rad/s] of the rejoin blend (:func:`blend`), measured in memory (same core, link down
#: 0.1-1.2 s at t = 15, 30, 50 s; docs/long-flights.md): 6 and 8 diverge after 1.1-1.2 s, 4 flies
#: but peaks 0.05-0.07 m higher, 5 flies them all (its blend alone asks at most 11.5 m/s²
#: of a rejoin at 0.62 m and −2 m/s).
BLEND_RAD_S = 5.0
#: The longest gap [s] a same-core rejoin blends over with :data:`REJOIN_FADE_S` (the swept
#: range, 1.2 s down and the period after it); a longer one fades over ``recovery_s`` without a
#: blend, as before (after 1.5 s the 0.1 s fade diverged, the 2 s one flew through at 2.3 m).
BLEND_MAX_GAP_S = 1.25
#: The fade [s] from the elevator flown to the law's after a blended rejoin, measured: the
#: engagement's 0.1 s steps the elevator by 0.6 deg in a period after 1 s on trim (the failsafe
#: tests' bumpless bound is 0.2 deg), 0.3 s keeps to it; the peak after a 1.1 s gap is 0.886 m
#: at 0.1 s, 0.961 m at 0.3 s, 1.013 m at 0.5 s, 1.102 m with the 2 s fade and no blend.
REJOIN_FADE_S = 0.3
#: Below this offset [m] and rate [m/s] the blend is over (set to 0: the law flies the filter's
#: reference itself again, bit for bit).
BLEND_END = 1e-6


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


def fresh_state(size: int, ref: np.ndarray | None, blend_rad_s: float) -> np.ndarray:
    """The controller state (``size`` floats) a re-initialisation starts from: zeros, so the
    law and its observers restart from the next estimate (its disturbance estimates from 0:
    keeping the last ones changed the peak after a 1.1 s gap by 3 mm, measured), with the
    reference seeded from ``ref`` (:func:`seed`; None: at rest at the estimate)."""
    s = np.zeros(size)
    if ref is not None:
        seed(s, ref, blend_rad_s)
    return s


def seed(s_ctrl: np.ndarray, ref: np.ndarray, blend_rad_s: float = 0.0) -> None:
    """Write ``ref`` ([h_d, ḣ_d, command]) into the reference slots of ``s_ctrl`` (in place);
    ``blend_rad_s`` > 0: the law's reference starts at the aircraft and blends into it at that
    rate (:func:`blend_step`)."""
    i = s_ctrl.size - N_REF
    s_ctrl[i + R_HD:i + R_HD + 2] = ref[:2]
    s_ctrl[i + R_CMD_PREV] = ref[2]
    s_ctrl[i + R_INIT] = SEEDED
    s_ctrl[i + R_BLEND] = blend_rad_s


@njit(cache=True, error_model="numpy", inline="always")
def blend(o0: float, o_dot0: float, w: float, t: float) -> tuple[float, float, float, bool]:
    """(o [m], ȯ [m/s], ö [m/s²], over) of the rejoin blend ``t`` [s] after it began at offset
    ``o0`` and rate ``o_dot0`` with no relative acceleration: o‴ + 3ω ö + 3ω² ȯ + ω³ o = 0
    (a triple pole at −ω_b, critically damped: no overshoot of its own, and ö starts at 0 so
    the law's virtual controls and their differentiators see no step),
    o(t) = (a + b t + c t²) e^(−ω t), a = o₀, b = ȯ₀ + ω o₀, c = ω ȯ₀ + ω² o₀ / 2.
    ``over`` once |o| and |ȯ| are below :data:`BLEND_END` after the start."""
    a = o0
    b = o_dot0 + w * o0
    c = w * o_dot0 + 0.5 * w * w * o0
    e = math.exp(-w * t)
    poly = a + (b + c * t) * t
    dpoly = b + 2.0 * c * t
    o = poly * e
    od = (dpoly - w * poly) * e
    odd = (2.0 * c - 2.0 * w * dpoly + w * w * poly) * e
    return o, od, odd, t > 0.0 and abs(o) < BLEND_END and abs(od) < BLEND_END
