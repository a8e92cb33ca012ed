"""Nonlinear extended state observer, Eq. (7) (instances: Eq. (15) for μ, Eq. (27) for q).

For ẋ = f(x) + φ u + d:
    x̂̇ = f(x) + φ u + d̂ + w1 [ e/ς1 + w2 (ς1 − ς2)/ς2 · sat(e/(ς1 w2)) ]
    d̂̇ = (w3/ς1) [ e/ς1 + w2 (ς1² − ς2²)/ς2² · sat(e/(ς1 w2)) ],       e = x − x̂

with sat the unit saturation. Inside |e| ≤ ς1 w2 the gains are w1/ς2 and w3/ς2²; outside they
fall to w1/ς1 and w3/ς1², which avoids peaking (Remark 4). Section 5 gains: μ loop
w = (4, 8, 2), ς = (0.5, 0.05); q loop w = (1.5, 10, 0.5), ς = (0.1, 0.02).

Discretisation: forward Euler on sub-steps of the control period; the caller supplies the
drift f(x) + φ u at the start and end of the period and the measured x at both ends, which
are interpolated linearly (the linear-region eigenvalues are at most ~70 rad/s, far from the
Euler limit at 1 kHz). State array: [x̂, d̂, initialised].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from sitl.parameters import ParamBlock, param

XHAT, DHAT, INIT = range(3)
N_STATE = 3


@dataclass(frozen=True)
class ESOParams(ParamBlock):
    """One observer's gains (Eq. (7)); ς2 < ς1 ≤ 1 is checked."""

    w1: float = param(4.0, 1e-3, 1e3, "-", "gain w1", "W1")
    w2: float = param(8.0, 1e-3, 1e3, "-", "saturation width w2", "W2")
    w3: float = param(2.0, 1e-3, 1e3, "-", "gain w3", "W3")
    s1: float = param(0.5, 1e-4, 1.0, "-", "ς1 (outer)", "S1")
    s2: float = param(0.05, 1e-4, 1.0, "-", "ς2 (inner, < ς1)", "S2")

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.s2 < self.s1:
            from sitl.parameters import ParameterError

            raise ParameterError(f"ESO needs ς2 < ς1 ≤ 1 (Eq. (7)); got ς1={self.s1}, ς2={self.s2}")


ESO_MU_SECTION5 = ESOParams(4.0, 8.0, 2.0, 0.5, 0.05)
ESO_Q_SECTION5 = ESOParams(1.5, 10.0, 0.5, 0.1, 0.02)

P_W1, P_W2, P_W3, P_S1, P_S2 = range(5)


@njit(cache=True, error_model="numpy", inline="always")
def correction(p: np.ndarray, e: float) -> tuple[float, float]:
    """Injection terms of Eq. (7): (added to x̂̇, d̂̇) for estimation error e = x − x̂."""
    w1, w2, w3, s1, s2 = p[P_W1], p[P_W2], p[P_W3], p[P_S1], p[P_S2]
    sat = min(max(e / (s1 * w2), -1.0), 1.0)
    cx = w1 * (e / s1 + w2 * (s1 - s2) / s2 * sat)
    cd = (w3 / s1) * (e / s1 + w2 * (s1 * s1 - s2 * s2) / (s2 * s2) * sat)
    return cx, cd


@njit(cache=True, error_model="numpy")
def eso_step(p: np.ndarray, s: np.ndarray, x0: float, x1: float, drift0: float, drift1: float,
             period_s: float, n: int) -> np.ndarray:
    """Advance over one period from measured x0 (drift0 = f + φu) to x1 (drift1).

    First call: x̂ = x1, d̂ = 0.
    """
    out = s.copy()
    if s[INIT] == 0.0:
        out[XHAT] = x1
        out[DHAT] = 0.0
        out[INIT] = 1.0
        return out
    h = period_s / n
    xh = s[XHAT]
    dh = s[DHAT]
    for i in range(n):
        a = i / n
        x = x0 + (x1 - x0) * a
        drift = drift0 + (drift1 - drift0) * a
        cx, cd = correction(p, x - xh)
        xh = xh + h * (drift + dh + cx)
        dh = dh + h * cd
    out[XHAT] = xh
    out[DHAT] = dh
    return out
