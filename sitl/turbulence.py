"""Atmospheric turbulence, steady wind and discrete gusts, as data the compiled plant reads.

The model is the Dryden form of MIL-F-8785C (§3.7 "Atmospheric disturbances", Table IV
"Dryden form", Figures 10-11; restated in MIL-HDBK-1797 Appendix A §4.9.2 / MIL-HDBK-1797B
§3.7) for the longitudinal components a wings-level, 3-DOF plant feels:

    u_g  along-track horizontal gust velocity [m/s]   (+ = blowing forward: a tailwind)
    w_g  vertical gust velocity [m/s]                 (+ = down, body/NED z; a downdraft)
    q_g  pitch-rate gust [rad/s], q_g = −∂w_g/∂x      (frozen field: x = V t)

Spectra of MIL-F-8785C Table IV (Ω spatial frequency [rad/m], one-sided; ω = Ω V):

    Φ_u(Ω) = σ_u² (2 L_u/π) / (1 + (L_u Ω)²)
    Φ_w(Ω) = σ_w² (L_w/π) (1 + 3 (L_w Ω)²) / (1 + (L_w Ω)²)²
    Φ_q(ω) = (ω/V)² / (1 + (4 b ω/(π V))²) · Φ_w(ω)

and the shaping filters that give them from unit white noise (Table IV's transfer functions):

    H_u(s) = σ_u √(2 L_u/(π V)) / (1 + (L_u/V) s)
    H_w(s) = σ_w √(L_w/(π V)) (1 + √3 (L_w/V) s) / (1 + (L_w/V) s)²
    H_q(s) = −(s/V) / (1 + (4 b/(π V)) s) · H_w(s)

Scale lengths and intensities (MIL-F-8785C §3.7.2.1, §3.7.2.2, §3.7.3.4; h in ft):
  * low altitude (h ≤ 1000 ft): L_w = h, L_u = h/(0.177 + 0.000823 h)^1.2,
    σ_w = 0.1 W20, σ_u = σ_w/(0.177 + 0.000823 h)^0.4, with the wind at 20 ft W20 = 15 kt
    (light), 30 kt (moderate), 45 kt (severe) (MIL-F-8785C Fig. 11, MIL-HDBK-1797 Fig. 266);
  * medium/high altitude (h ≥ 2000 ft): L_u = 2 L_w = 1750 ft, σ_u = σ_w from the
    probability-of-exceedance curves of MIL-F-8785C Fig. 7 (MIL-HDBK-1797 Fig. 267), light =
    10⁻², moderate = 10⁻³, severe = 10⁻⁵ (:data:`POE_ALTITUDE_FT`, :data:`POE_SIGMA_FT_S`);
  * 1000-2000 ft: linear in h between the two (MIL-HDBK-1797 App. A §4.9.2, as MATLAB's
    Aerospace Blockset and JSBSim do).
The filters are constant-coefficient, so h is one altitude per flight (the scenario's
initial altitude unless ``[turbulence] altitude_m`` says otherwise); b, the span of the
rotary gust, is that of the disc of area S (the paper gives no span).

Discretisation is exact (not Euler): the continuous state-space (A, B) of the three filters
driven by unit-intensity white noise is sampled at the plant's control period T by Van
Loan's method, x_{k+1} = e^{AT} x_k + ν_k with ν_k ~ N(0, ∫₀ᵀ e^{Aτ} B Bᵀ e^{Aᵀτ} dτ), so
the samples have exactly the Dryden autocovariance at the sampling instants; x_0 is drawn
from the stationary covariance, so the process is stationary from t = 0. The noise is drawn
from a numpy Generator seeded by ``SeedSequence(seed)`` (as :mod:`sitl.sensors`).

Steady wind (along-track and vertical) and the discrete gust of MIL-F-8785C §3.7.5,
v = 0 (x < 0), (v_m/2)(1 − cos(π x/d_m)) (0 ≤ x ≤ d_m), v_m (x > d_m), x the distance flown
into the gust, are added to the same samples. With ``hold_s`` finite the gust is released
by the mirrored ramp after ``hold_s`` at v_m (a 1 − cos bump; the standard's is a step).

The plant reads the samples linearly interpolated in time (continuous across RK4 stages);
:func:`evaluate` returns the earth-axis components, :mod:`sitl.aircraft` rotates them into
path axes. The table appended to the disturbance array ``w`` (:mod:`sitl.disturbances`) is

    [n, T, (u_g, w_g, q_g) × n]

and with no wind at all nothing is appended, so a calm flight runs the plant of before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
from numba import njit

FT = 0.3048             # m per ft
KT = 1852.0 / 3600.0    # m/s per knot
INTENSITIES = ("off", "light", "moderate", "severe")
#: W20 [kt] of the low-altitude model (MIL-F-8785C Fig. 11) per intensity.
W20_KT = {"light": 15.0, "moderate": 30.0, "severe": 45.0}
#: Probability of exceedance of each intensity at medium/high altitude (MIL-F-8785C Fig. 7).
POE = {"light": 1e-2, "moderate": 1e-3, "severe": 1e-5}
#: MIL-F-8785C Fig. 7 (MIL-HDBK-1797 Fig. 267) as tabulated by MATLAB's Aerospace Blockset
#: and JSBSim: altitude [ft] and σ [ft/s] for the three exceedance curves used here.
POE_ALTITUDE_FT = (500.0, 1750.0, 3750.0, 7500.0, 15000.0, 25000.0, 35000.0, 45000.0, 55000.0,
                   65000.0, 75000.0, 80000.0)
POE_SIGMA_FT_S = {
    "light": (6.6, 6.9, 7.4, 6.7, 4.6, 2.7, 0.4, 0.0, 0.0, 0.0, 0.0, 0.0),
    "moderate": (8.6, 9.6, 10.6, 10.1, 8.0, 6.6, 5.0, 4.2, 2.7, 0.0, 0.0, 0.0),
    "severe": (15.6, 17.6, 23.0, 23.6, 22.1, 20.0, 16.0, 15.1, 12.1, 7.9, 6.2, 5.1),
}
LOW_ALT_FT = 1000.0
HIGH_ALT_FT = 2000.0
HIGH_ALT_LU_FT = 1750.0   # L_u = 2 L_w above 2000 ft (Dryden form)
U_G, W_G, Q_G = range(3)


@dataclass(frozen=True)
class DrydenParams:
    """σ_u, σ_w [m/s] and L_u, L_w [m] of the Dryden filters."""

    sigma_u_m_s: float
    sigma_w_m_s: float
    L_u_m: float
    L_w_m: float


def _low_altitude(w20_m_s: float, h_ft: float) -> tuple[float, float, float, float]:
    """(σ_u, σ_w [m/s], L_u, L_w [ft]) of MIL-F-8785C §3.7.3.4 at h (clamped to 10..1000 ft)."""
    h = min(max(h_ft, 10.0), LOW_ALT_FT)
    k = 0.177 + 0.000823 * h
    sigma_w = 0.1 * w20_m_s
    return sigma_w / k**0.4, sigma_w, h / k**1.2, h


def _high_altitude(intensity: str, h_ft: float) -> tuple[float, float, float, float]:
    """(σ_u, σ_w [m/s], L_u, L_w [ft]) of MIL-F-8785C §3.7.2 at h (Fig. 7 interpolated)."""
    sigma = float(np.interp(h_ft, POE_ALTITUDE_FT, POE_SIGMA_FT_S[intensity])) * FT
    return sigma, sigma, HIGH_ALT_LU_FT, HIGH_ALT_LU_FT / 2.0


def dryden_params(intensity: str, altitude_m: float) -> DrydenParams:
    """Intensities and scale lengths of ``intensity`` at ``altitude_m`` (module docstring)."""
    if intensity not in W20_KT:
        raise ValueError(f"turbulence intensity must be one of {', '.join(W20_KT)}, got {intensity!r}")
    h_ft = altitude_m / FT
    w20 = W20_KT[intensity] * KT
    if h_ft <= LOW_ALT_FT:
        su, sw, lu, lw = _low_altitude(w20, h_ft)
    elif h_ft >= HIGH_ALT_FT:
        su, sw, lu, lw = _high_altitude(intensity, h_ft)
    else:
        lo = _low_altitude(w20, LOW_ALT_FT)
        hi = _high_altitude(intensity, HIGH_ALT_FT)
        f = (h_ft - LOW_ALT_FT) / (HIGH_ALT_FT - LOW_ALT_FT)
        su, sw, lu, lw = (a + f * (b - a) for a, b in zip(lo, hi, strict=True))
    return DrydenParams(su, sw, lu * FT, lw * FT)


def state_space(d: DrydenParams, v_m_s: float, span_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C) of the shaping filters H_u, H_w, H_q (module docstring) for unit-intensity
    white noise (E[η(t)η(s)] = δ(t − s); ×√π of the standard's one-sided normalisation).

    States [x_u, x_w1, x_w2, x_q]: H_u = k_u/(1 + τ_u s), k_u = σ_u √(2 L_u/V);
    H_w = k_w (√3 a s + a²)/(s + a)² in controllable form, a = V/L_w, k_w = σ_w √(L_w/V);
    x_q = w_g/(1 + τ_q s), τ_q = 4b/(πV), so q_g = −(w_g − x_q)/(V τ_q) = H_q w_g.
    Outputs [u_g, w_g, q_g] = C x."""
    tau_u = d.L_u_m / v_m_s
    a = v_m_s / d.L_w_m
    k_u = d.sigma_u_m_s * math.sqrt(2.0 * d.L_u_m / v_m_s)
    k_w = d.sigma_w_m_s * math.sqrt(d.L_w_m / v_m_s)
    tau_q = 4.0 * span_m / (math.pi * v_m_s)
    cw = np.array([k_w * a * a, k_w * math.sqrt(3.0) * a])
    A = np.zeros((4, 4))
    A[0, 0] = -1.0 / tau_u
    A[1, 2] = 1.0
    A[2, 1], A[2, 2] = -a * a, -2.0 * a
    A[3, 1:3] = cw / tau_q
    A[3, 3] = -1.0 / tau_q
    B = np.zeros((4, 2))
    B[0, 0] = k_u / tau_u
    B[2, 1] = 1.0
    C = np.zeros((3, 4))
    C[U_G, 0] = 1.0
    C[W_G, 1:3] = cw
    C[Q_G, 1:3] = -cw / (v_m_s * tau_q)
    C[Q_G, 3] = 1.0 / (v_m_s * tau_q)
    return A, B, C


def discretise(A: np.ndarray, B: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(Φ = e^{A T}, Q_d = ∫₀ᵀ e^{Aτ} B Bᵀ e^{Aᵀτ} dτ) by Van Loan's method (C. F. Van Loan,
    "Computing integrals involving the matrix exponential", IEEE TAC 23(3), 1978)."""
    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -A
    M[:n, n:] = B @ B.T
    M[n:, n:] = A.T
    E = scipy.linalg.expm(M * dt_s)
    phi = E[n:, n:].T
    qd = phi @ E[:n, n:]
    return phi, 0.5 * (qd + qd.T)


def stationary_covariance(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """P with A P + P Aᵀ + B Bᵀ = 0 (the filters' steady state)."""
    return scipy.linalg.solve_continuous_lyapunov(A, -B @ B.T)


def _factor(cov: np.ndarray) -> np.ndarray:
    """L with L Lᵀ = cov for a symmetric positive semi-definite ``cov`` (eigen, clipped)."""
    vals, vecs = np.linalg.eigh(cov)
    return vecs * np.sqrt(np.clip(vals, 0.0, None))


@njit(cache=True, error_model="numpy")
def _recur(phi: np.ndarray, lq: np.ndarray, x0: np.ndarray, z: np.ndarray, c: np.ndarray) -> np.ndarray:
    n, m = z.shape
    out = np.empty((n, c.shape[0]))
    x = x0.copy()
    y = np.empty(m)
    for k in range(n):
        for i in range(c.shape[0]):
            acc = 0.0
            for j in range(m):
                acc += c[i, j] * x[j]
            out[k, i] = acc
        for i in range(m):
            acc = 0.0
            for j in range(m):
                acc += phi[i, j] * x[j] + lq[i, j] * z[k, j]
            y[i] = acc
        x[:] = y
    return out


def dryden_series(d: DrydenParams, v_m_s: float, span_m: float, dt_s: float, n: int,
                  seed: int) -> np.ndarray:
    """(n, 3) samples [u_g, w_g, q_g] at t = k dt_s of the Dryden process (exact sampling,
    stationary from k = 0, seeded: the same seed gives the same samples)."""
    A, B, C = state_space(d, v_m_s, span_m)
    phi, qd = discretise(A, B, dt_s)
    rng_x0, rng_z = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    x0 = _factor(stationary_covariance(A, B)) @ rng_x0.standard_normal(A.shape[0])
    z = rng_z.standard_normal((n, A.shape[0]))
    return _recur(phi, _factor(qd), x0, z, C)


@dataclass(frozen=True)
class Gust:
    """A discrete gust of MIL-F-8785C §3.7.5 from ``t_s``: along-track ``u_m_s`` (+ = tailwind)
    and vertical ``up_m_s`` (+ = updraft) amplitudes v_m, build-up length d_m ``length_m``
    (flown at V), held ``hold_s`` at v_m, then released by the mirrored ramp (inf: kept)."""

    t_s: float
    length_m: float
    u_m_s: float = 0.0
    up_m_s: float = 0.0
    hold_s: float = math.inf

    def __post_init__(self) -> None:
        if not (self.length_m > 0 and math.isfinite(self.length_m)):
            raise ValueError(f"gust length_m must be > 0, got {self.length_m}")
        if not self.hold_s >= 0:
            raise ValueError(f"gust hold_s must be >= 0, got {self.hold_s}")

    def shape(self, t_s: np.ndarray, v_m_s: float) -> np.ndarray:
        """The 1 − cos profile (0 → 1) at times ``t_s``: (1 − cos(π x/d_m))/2, x = V (t − t0)."""
        def ramp(x: np.ndarray) -> np.ndarray:
            x = np.clip(x, 0.0, self.length_m)
            return 0.5 * (1.0 - np.cos(math.pi * x / self.length_m))
        x = v_m_s * (np.asarray(t_s, dtype=np.float64) - self.t_s)
        up = ramp(x)
        if math.isfinite(self.hold_s):
            up = up - ramp(x - self.length_m - v_m_s * self.hold_s)
        return up


@dataclass(frozen=True)
class Wind:
    """Everything the air does in a flight: steady wind, Dryden turbulence, discrete gusts.

    ``intensity``: off | light | moderate | severe; ``seed`` of the turbulence noise;
    overrides of σ_u, σ_w [m/s], L_u, L_w [m] (None: the standard's at ``altitude_m``, None:
    the scenario's initial altitude); ``span_m`` of the rotary gust; steady along-track
    (+ = tailwind) and vertical (+ = updraft) wind [m/s]; the discrete ``gusts``."""

    intensity: str = "off"
    seed: int = 0
    altitude_m: float | None = None
    sigma_u_m_s: float | None = None
    sigma_w_m_s: float | None = None
    L_u_m: float | None = None
    L_w_m: float | None = None
    span_m: float | None = None
    along_track_m_s: float = 0.0
    up_m_s: float = 0.0
    gusts: tuple[Gust, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        if self.intensity not in INTENSITIES:
            raise ValueError(f"turbulence intensity must be one of {', '.join(INTENSITIES)}, "
                             f"got {self.intensity!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 2**63:
            raise ValueError(f"turbulence seed must be an integer in [0, 2^63), got {self.seed!r}")
        for name in ("sigma_u_m_s", "sigma_w_m_s"):
            v = getattr(self, name)
            if v is not None and not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"turbulence {name} must be >= 0, got {v}")
        for name in ("L_u_m", "L_w_m", "span_m", "altitude_m"):
            v = getattr(self, name)
            if v is not None and not (v > 0 and math.isfinite(v)):
                raise ValueError(f"turbulence {name} must be > 0, got {v}")

    @property
    def calm(self) -> bool:
        """No wind of any kind (the plant then runs exactly as without this module)."""
        return (self.intensity == "off" and self.along_track_m_s == 0.0 and self.up_m_s == 0.0
                and not self.gusts)

    def dryden(self, altitude_m: float) -> DrydenParams | None:
        """The filters' parameters (standard's values with the overrides), None when off."""
        if self.intensity == "off":
            return None
        d = dryden_params(self.intensity, self.altitude_m or altitude_m)
        return DrydenParams(*(d_v if o is None else o for d_v, o in zip(
            (d.sigma_u_m_s, d.sigma_w_m_s, d.L_u_m, d.L_w_m),
            (self.sigma_u_m_s, self.sigma_w_m_s, self.L_u_m, self.L_w_m), strict=True)))

    def samples(self, v_m_s: float, s_m2: float, altitude_m: float, dt_s: float, n: int) -> np.ndarray:
        """(n, 3) [u_g (+ forward), w_g (+ down), q_g] at t = k dt_s: turbulence + steady + gusts."""
        out = np.zeros((n, 3))
        d = self.dryden(altitude_m)
        if d is not None:
            span = self.span_m or 2.0 * math.sqrt(s_m2 / math.pi)
            out += dryden_series(d, v_m_s, span, dt_s, n, self.seed)
        out[:, U_G] += self.along_track_m_s
        out[:, W_G] -= self.up_m_s
        t = np.arange(n) * dt_s
        for g in self.gusts:
            s = g.shape(t, v_m_s)
            out[:, U_G] += g.u_m_s * s
            out[:, W_G] -= g.up_m_s * s
        return out

    def to_array(self, v_m_s: float, s_m2: float, altitude_m: float, dt_s: float, n: int) -> np.ndarray:
        """The table appended to ``w``: [n, dt, samples...] (empty when calm)."""
        if self.calm:
            return np.zeros(0)
        s = self.samples(v_m_s, s_m2, altitude_m, dt_s, n)
        return np.concatenate([[float(n), dt_s], s.ravel()])


@njit(cache=True, error_model="numpy")
def evaluate(w: np.ndarray, start: int, t: float) -> tuple[float, float, float]:
    """(u_g, w_g, q_g) at t from the table at ``w[start:]``, linear between samples (held
    beyond the last)."""
    n = int(w[start])
    dt = w[start + 1]
    x = t / dt
    k = int(math.floor(x))
    if k < 0:
        k, f = 0, 0.0
    elif k >= n - 1:
        k, f = n - 1, 0.0
    else:
        f = x - k
    j = start + 2 + 3 * k
    if f == 0.0:
        return w[j], w[j + 1], w[j + 2]
    g = 1.0 - f
    return (g * w[j] + f * w[j + 3], g * w[j + 1] + f * w[j + 4], g * w[j + 2] + f * w[j + 5])
