"""Second-order linear command filter ω²/(s² + 2ζωs + ω²), exact for a held input (ZOH).

Used by the adaptive command-filtered backstepping comparator to produce a virtual control
and its derivative without differentiating analytically. State [x_c, ẋ_c].
"""

from __future__ import annotations

import numpy as np
from numba import njit
from scipy.linalg import expm


def discretise(omega_rad_s: float, zeta: float, period_s: float) -> np.ndarray:
    """[Φ (2×2), Γ (2)] flattened (6 floats)."""
    a = np.array([[0.0, 1.0], [-omega_rad_s**2, -2.0 * zeta * omega_rad_s]])
    b = np.array([[0.0], [omega_rad_s**2]])
    m = np.zeros((3, 3))
    m[:2, :2] = a * period_s
    m[:2, 2:] = b * period_s
    e = expm(m)
    return np.concatenate([e[:2, :2].ravel(), e[:2, 2]])


@njit(cache=True, error_model="numpy", inline="always")
def filter_step(zoh: np.ndarray, s: np.ndarray, u: float) -> np.ndarray:
    out = np.empty(2)
    out[0] = zoh[0] * s[0] + zoh[1] * s[1] + zoh[4] * u
    out[1] = zoh[2] * s[0] + zoh[3] * s[1] + zoh[5] * u
    return out
