"""External disturbances of Section 5, as data the compiled plant evaluates.

Each loop's disturbance is a sum of damped sines a·e^(−b t)·sin(ω t + φ); the table ``w``
handed to the plant kernel is a flat float64 array:

    [n_mu, n_q, (a, b, ω, φ) × n_mu, (a, b, ω, φ) × n_q, t_pulse, duration, moment_Nm]

followed, when the scenario has any wind, by the wind table of :mod:`sitl.turbulence`
(from :func:`table_end`; absent in calm air).

Section 5: d_μ = 0.5 sin(0.3t) + 2.5 e^(−0.2t) sin(1.2t) [rad/s] on μ̇,
d_q = 2 sin(0.4t) + 12 e^(−0.09t) sin(0.8t) [rad/s²] on q̇, and a 10 N·m pitch moment for
0.5 s from t = 60 s (10 / I_y added to q̇).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit


@dataclass(frozen=True)
class DampedSine:
    """a·e^(−b t)·sin(ω t + φ). Units: a in the loop's unit, b and ω in 1/s and rad/s."""

    amplitude: float
    decay_per_s: float = 0.0
    omega_rad_s: float = 0.0
    phase_rad: float = 0.0


@dataclass(frozen=True)
class Disturbances:
    """Additive disturbances on μ̇ [rad/s] and q̇ [rad/s²] plus a pitch-moment pulse."""

    d_mu: tuple[DampedSine, ...] = field(default_factory=tuple)
    d_q: tuple[DampedSine, ...] = field(default_factory=tuple)
    pulse_start_s: float = 0.0
    pulse_duration_s: float = 0.0
    pulse_moment_Nm: float = 0.0

    def __post_init__(self) -> None:
        for s in (*self.d_mu, *self.d_q):
            vals = (s.amplitude, s.decay_per_s, s.omega_rad_s, s.phase_rad)
            if not all(math.isfinite(v) for v in vals):
                raise ValueError(f"disturbance term has a non-finite value: {s}")
        if self.pulse_duration_s < 0:
            raise ValueError("pulse duration must be >= 0 s")

    def to_array(self) -> np.ndarray:
        rows = [len(self.d_mu), len(self.d_q)]
        for s in (*self.d_mu, *self.d_q):
            rows += [s.amplitude, s.decay_per_s, s.omega_rad_s, s.phase_rad]
        rows += [self.pulse_start_s, self.pulse_duration_s, self.pulse_moment_Nm]
        return np.array(rows, dtype=np.float64)


PAPER_SECTION5 = Disturbances(
    d_mu=(DampedSine(0.5, 0.0, 0.3), DampedSine(2.5, 0.2, 1.2)),
    d_q=(DampedSine(2.0, 0.0, 0.4), DampedSine(12.0, 0.09, 0.8)),
    pulse_start_s=60.0, pulse_duration_s=0.5, pulse_moment_Nm=10.0,
)


@njit(cache=True, error_model="numpy")
def _sum_sines(w: np.ndarray, start: int, n: int, t: float) -> float:
    s = 0.0
    for i in range(n):
        j = start + 4 * i
        if w[j + 1] == 0.0:     # e^(−0·t) is exactly 1 (t finite): the same float without the exp
            s += w[j] * math.sin(w[j + 2] * t + w[j + 3])
        else:
            s += w[j] * math.exp(-w[j + 1] * t) * math.sin(w[j + 2] * t + w[j + 3])
    return s


@njit(cache=True, error_model="numpy")
def evaluate(w: np.ndarray, t: float, iy_kg_m2: float) -> tuple[float, float]:
    """(d_μ_ext [rad/s], d_q_ext [rad/s²]) at time t, pulse included (active on [t0, t0+Δ))."""
    n_mu = int(w[0])
    n_q = int(w[1])
    d_mu = _sum_sines(w, 2, n_mu, t)
    d_q = _sum_sines(w, 2 + 4 * n_mu, n_q, t)
    j = 2 + 4 * (n_mu + n_q)
    if w[j] <= t < w[j] + w[j + 1]:
        d_q += w[j + 2] / iy_kg_m2
    return d_mu, d_q


@njit(cache=True, error_model="numpy")
def table_end(w: np.ndarray) -> int:
    """Index just past this module's table in ``w`` (where a wind table would start)."""
    return 2 + 4 * (int(w[0]) + int(w[1])) + 3
