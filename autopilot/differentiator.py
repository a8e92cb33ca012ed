"""Finite-time-convergent second-order differentiator (FTCD), Lemma 1 (Wang et al. [38]).

    ẋ1 = x2
    ε² ẋ2 = −sat_εb( sig(φ)^(β/(2−β)) ) − sat_εb( sig(ε x2)^β )
    φ = x1 − r(t) + sig(ε x2)^(2−β) / (2−β),        x_out = x2 ≈ ṙ

with sig(a)^p = sign(a)|a|^p. Section 5: ε_b = 1, β = 1/3, ε = 0.006.

Discretisation. With ε = 0.006 the system is stiff and, being finite-time (infinite gain at
φ = 0), explicit Euler chatters at the step size: it needs ~10 µs steps to match the
continuous design. The default scheme is **implicit (backward) Euler** on sub-steps of the
control period with the input r interpolated linearly across the period (first-order hold
between the previous and the current sample). Each implicit step solves one scalar
equation F(x2⁺) = 0 that is strictly increasing in x2⁺, so its root is unique and bracketed;
it is found by a safeguarded Newton/bisection iteration. Implicit Euler of such homogeneous
finite-time systems does not chatter (Polyakov, Efimov & Brogliato 2019; Acary & Brogliato
2010). ``SCHEME_EXPLICIT`` keeps the plain forward-Euler form for comparison.

State array: [x1, x2, r_prev, initialised, x2 one sub-step earlier].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from sitl.parameters import ParamBlock, param

SCHEME_EXPLICIT = 0
SCHEME_IMPLICIT = 1

X1, X2, R_PREV, INIT, X2_PREV = range(5)
N_STATE = 5


@dataclass(frozen=True)
class FTCDParams(ParamBlock):
    """Lemma 1 parameters and the discretisation (shared by the three differentiators)."""

    eps_b: float = param(1.0, 1e-3, 1e3, "-", "saturation bound ε_b", "FTCD_EPS_B")
    beta: float = param(1.0 / 3.0, 0.05, 0.95, "-", "exponent β in (0, 1)", "FTCD_BETA")
    eps: float = param(0.006, 1e-4, 1.0, "s", "perturbation parameter ε", "FTCD_EPS")
    substeps: float = param(2.0, 1.0, 1000.0, "-", "sub-steps per control period", "FTCD_SUBSTEPS")
    scheme: float = param(1.0, 0.0, 1.0, "-", "0 explicit Euler, 1 implicit Euler", "FTCD_SCHEME")


P_EPS_B, P_BETA, P_EPS, P_SUBSTEPS, P_SCHEME = range(5)


@njit(cache=True, error_model="numpy", inline="always")
def _sig(a: float, p: float) -> float:
    if a > 0.0:
        return a ** p
    if a < 0.0:
        return -((-a) ** p)
    return 0.0


@njit(cache=True, error_model="numpy", inline="always")
def _sat(a: float, b: float) -> float:
    return min(max(a, -b), b)


@njit(cache=True, error_model="numpy", inline="always")
def _sig_pair(a: float, beta: float) -> tuple[float, float]:
    """(sig(a)^β, sig(a)^(2−β)) with one pow: |a|^(2−β) = |a|² / |a|^β."""
    if a == 0.0:
        return 0.0, 0.0
    m = abs(a)
    mb = m ** beta
    m2b = m * m / mb
    if a > 0.0:
        return mb, m2b
    return -mb, -m2b


@njit(cache=True, error_model="numpy", inline="always")
def acceleration(p: np.ndarray, x1: float, x2: float, r: float) -> float:
    """ẋ2 of Lemma 1 at (x1, x2) for input r."""
    beta = p[P_BETA]
    eps = p[P_EPS]
    eb = p[P_EPS_B]
    sb, s2b = _sig_pair(eps * x2, beta)
    phi = x1 - r + s2b / (2.0 - beta)
    return (-_sat(_sig(phi, beta / (2.0 - beta)), eb) - _sat(sb, eb)) / (eps * eps)


@njit(cache=True, error_model="numpy")
def _implicit_residual(p: np.ndarray, v: float, x1: float, x2: float, r1: float, h: float) -> float:
    # F(v) = ε² (v − x2) / h + sat(sig(φ(v))^(β/(2−β))) + sat(sig(εv)^β), φ(v) = x1 + h v − r1 + ...
    # strictly increasing in v; its root is x2 at the end of the implicit step.
    beta = p[P_BETA]
    eps = p[P_EPS]
    eb = p[P_EPS_B]
    sb, s2b = _sig_pair(eps * v, beta)
    phi = x1 + h * v - r1 + s2b / (2.0 - beta)
    return eps * eps * (v - x2) / h + _sat(_sig(phi, beta / (2.0 - beta)), eb) + _sat(sb, eb)


# implicit_euler_step and its residual are calls, not inlined (numba's IR inlining of the
# root finder into ftcd_step was 5 s of the autopilot's 30 s first compile; LLVM still
# inlines what pays: the flights are bit-identical and the step no slower, measured)
@njit(cache=True, error_model="numpy")
def implicit_euler_step(p: np.ndarray, x1: float, x2: float, r1: float, h: float,
                        guess: float) -> tuple[float, float]:
    """Backward-Euler step: x1⁺ = x1 + h x2⁺, x2⁺ = x2 + h ẋ2(x1⁺, x2⁺, r1).

    F(v) is strictly increasing with slope ≥ ε²/h, so from any guess v0 the root lies within
    |F(v0)| h/ε² of v0 on the side F points to: a rigorous bracket, usually tiny when v0 is
    extrapolated from the last two sub-steps. The root is then found by the Illinois
    variant of regula falsi (bisection whenever an iterate leaves the bracket) to a bracket
    below 1e-12 (1 + |v|).
    """
    k = h / (p[P_EPS] * p[P_EPS])
    v0 = guess
    f0 = _implicit_residual(p, v0, x1, x2, r1, h)
    if f0 == 0.0:
        return x1 + h * v0, v0
    w = abs(f0) * k
    if f0 > 0.0:
        a = v0 - w
        b = v0
        fa = _implicit_residual(p, a, x1, x2, r1, h)
        fb = f0
    else:
        a = v0
        b = v0 + w
        fa = f0
        fb = _implicit_residual(p, b, x1, x2, r1, h)
    side = 0
    v = v0
    for _ in range(200):
        if fb != fa:
            v = b - fb * (b - a) / (fb - fa)
        if not (a < v < b):
            v = 0.5 * (a + b)
        fv = _implicit_residual(p, v, x1, x2, r1, h)
        if fv == 0.0:
            a = v
            b = v
            break
        if fv > 0.0:
            b = v
            fb = fv
            if side == 1:
                fa *= 0.5
            side = 1
        else:
            a = v
            fa = fv
            if side == -1:
                fb *= 0.5
            side = -1
        if b - a <= 1e-12 * (1.0 + abs(v)):
            break
    v = 0.5 * (a + b)
    return x1 + h * v, v


@njit(cache=True, error_model="numpy")
def ftcd_step(p: np.ndarray, s: np.ndarray, r: float, period_s: float) -> np.ndarray:
    """Advance one differentiator over one control period to the new sample ``r``.

    On the first call the state is set to x1 = r, x2 = 0 (Remark 2: no peaking). Returns the
    new state; the derivative estimate is ``state[X2]``.
    """
    out = s.copy()
    if s[INIT] == 0.0:
        out[X1] = r
        out[X2] = 0.0
        out[R_PREV] = r
        out[INIT] = 1.0
        out[X2_PREV] = 0.0
        return out
    n = int(p[P_SUBSTEPS])
    h = period_s / n
    x1 = s[X1]
    x2 = s[X2]
    x2_prev = s[X2_PREV]
    r0 = s[R_PREV]
    implicit = p[P_SCHEME] >= 0.5
    for i in range(n):
        if implicit:
            r1 = r0 + (r - r0) * (i + 1) / n
            guess = 2.0 * x2 - x2_prev
            x2_prev = x2
            x1, x2 = implicit_euler_step(p, x1, x2, r1, h, guess)
        else:
            ri = r0 + (r - r0) * i / n
            a = acceleration(p, x1, x2, ri)
            x2_prev = x2
            x1 = x1 + h * x2
            x2 = x2 + h * a
    out[X1] = x1
    out[X2] = x2
    out[R_PREV] = r
    out[X2_PREV] = x2_prev
    return out
