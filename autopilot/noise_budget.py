"""Where the INS's specific-force low-pass (``INS_F_LPF``) comes from: the accelerometer's
noise carried through the linearised estimator and law to the elevator's total variation,
and the phase lag the filter adds at the μ loop's crossover (issue 21, item 4).

Noise path (white accelerometer noise of density N_a [m/s²/√Hz], sampled at f_s: σ = N_a √f_s
per sample, :mod:`sitl.sensors`): the estimator's μ̇_acc = a_n / V (:mod:`autopilot.estimator`)
carries n = N_a √f_s / V per sample (MPU-6000, 400 µg/√Hz, 1 kHz, V = 21.9 m/s: 5.7 mrad/s),
through H(z) = LP_ωf · LP²_ωa (the INS's filter and the estimator's two, each
a / (1 − (1 − a) z⁻¹), a = 1 − e^(−ωT)) and the trapezoid integral into the noise ν of μ̂.
Linearised about the flight, with the FTCD a backward difference (dead-beat at small
amplitude) and the ESO (Eq. 15) in its linear region (gains w1/ς2, w3/ς2²):

    ĥ noise  V ν / s,            μ_r = −(k1/V + ½) ĥ,        x_μr = s μ_r            Eq. (9)
    d̂_μ = (w3/ς2²)(s + φ2) ν / (s² + (w1/ς2) s + w3/ς2²)                          Eq. (15)
    θ_r = [−G2 (ν − μ_r) + φ2 ν − d̂_μ + x_μr] / φ2,   G2 = k2 + V/2 + ½ + φ2²/(4λ1²)    Eq. (16)
    q_r = (s + k3 + λ1² + 1) θ_r                                                    Eq. (23)
    δ   = (s + k4 + 1) q_r / φ4                                                     Eq. (29)

(∂f_μ/∂μ ≈ −φ2; the C_mα term of f_q is 15 % of ν and left out). The per-sample increment
Δδ = (1 − z⁻¹) δ has variance n² (1/π) ∫₀^π |Δδ/n|² dΩ and, Gaussian, mean |Δδ| = σ √(2/π):
the elevator's total variation over a flight of N samples is N σ √(2/π).

Checked against flights without the INS filter (accelerometer noise alone, measured in
docs/results.md): 1 kHz predicted 1226°, flown 1003°; 250 Hz predicted 405°, flown 405°.
With ω_f = 100 rad/s: predicted 211°, flown 260° (all noise sources and the manoeuvre).

Choice: the highest cutoff (least lag) whose predicted noise TV is 2/3 of the paper's own
300° (the third left for the manoeuvre's 23° and the model's −20 … +22 % error above):
:func:`derived_f_lpf` = 94 rad/s at the defaults. Its lag at the μ loop's crossover
ω_x = G2 = 24 rad/s is atan(ω_x/ω_f) + 2 atan(ω_x/ω_a) = 14.3° + 13.8° = 28.1°; the loop held
its band on all 64 corners at 27.4° (ω_f = 100) and lost 40 of them at 43.9° (ω_a = 60, no
INS filter), so the budget is set by the lag, not the noise: a lower cutoff would smooth
more and lag into the failures.
"""

from __future__ import annotations

import math

import numpy as np

from autopilot.backstepping import LawParams
from autopilot.eso import ESOParams
from autopilot.estimator import EstimatorParams
from sitl.aircraft import AircraftParams, control_model

#: The paper's own elevator travel over Section 5 (its 10 µs reference: 305-315°) [deg].
PAPER_TV_DEG = 300.0
#: Share of it the accelerometer noise may take (module docstring).
NOISE_SHARE = 2.0 / 3.0
#: The accelerometer the INS is designed for: MPU-6000, 400 µg/√Hz (InvenSense PS-MPU-6000A,
#: "total noise power spectral density") [m/s²/√Hz]; the simulator's sensor model uses the same
#: datasheet figure (tests/test_ins.py checks they agree; the autopilot does not import it).
ACCEL_NOISE_M_S2_SQRT_HZ = 400e-6 * 9.80665


def _lp(omega_rad_s: float, period_s: float, z1: np.ndarray) -> np.ndarray:
    """First-order low-pass y += a (x − y) at z⁻¹ = ``z1``."""
    a = 1.0 - math.exp(-omega_rad_s * period_s)
    return a / (1.0 - (1.0 - a) * z1)


def elevator_tv_deg(
    f_lpf_rad_s: float,
    rate_hz: float = 1000.0,
    duration_s: float = 100.0,
    accel_noise: float | None = None,
    n_grid: int = 100_000,
) -> float:
    """Predicted elevator total variation [deg] from the accelerometer's white noise alone
    over ``duration_s`` at ``rate_hz``, the INS low-pass at ``f_lpf_rad_s`` (0: none),
    the default law, ESO, estimator and nominal aircraft (module docstring).
    ``accel_noise`` [m/s²/√Hz]: default the simulated MPU-6000's."""
    law, eso, est, ac = LawParams(), ESOParams(), EstimatorParams(), AircraftParams()
    nd = ACCEL_NOISE_M_S2_SQRT_HZ if accel_noise is None else accel_noise
    T = 1.0 / rate_hz
    v = ac.V_m_s
    _, phi2, _, phi4 = control_model(ac.to_array(), 0.0, 0.0, 0.0)
    g2 = law.k2 + 0.5 * v + 0.5 + phi2 * phi2 / (4.0 * law.lambda1**2)
    l1, l2 = eso.w1 / eso.s2, eso.w3 / eso.s2**2
    w = np.linspace(math.pi / n_grid, math.pi, n_grid)
    z1 = np.exp(-1j * w)
    s = (1.0 - z1) / T  # backward difference
    integ = T * (1.0 + z1) / (2.0 * (1.0 - z1))  # trapezoid
    h = _lp(est.omega_a, T, z1) ** 2
    if f_lpf_rad_s > 0.0:
        h = h * _lp(f_lpf_rad_s, T, z1)
    nu = h * integ
    mu_r = -(law.k1 / v + 0.5) * v * nu * integ
    d_mu = l2 * (s + phi2) * nu / (s * s + l1 * s + l2)
    th_r = (-g2 * (nu - mu_r) + phi2 * nu - d_mu + s * mu_r) / phi2
    delta = (s + law.k4 + 1.0) * (s + law.k3 + law.lambda1**2 + 1.0) * th_r / phi4
    n = nd * math.sqrt(rate_hz) / v
    var = n * n * np.trapezoid(np.abs((1.0 - z1) * delta) ** 2, w) / math.pi
    return math.degrees(duration_s * rate_hz * math.sqrt(2.0 / math.pi) * math.sqrt(var))


def crossover_rad_s() -> float:
    """The μ loop's gain G2 of Eq. (16) [rad/s], its crossover."""
    law, v = LawParams(), AircraftParams().V_m_s
    _, phi2, _, _ = control_model(AircraftParams().to_array(), 0.0, 0.0, 0.0)
    return law.k2 + 0.5 * v + 0.5 + phi2 * phi2 / (4.0 * law.lambda1**2)


def lag_deg(f_lpf_rad_s: float) -> float:
    """Phase lag [deg] of the INS filter and the estimator's two low-passes at the crossover."""
    wx, wa = crossover_rad_s(), EstimatorParams().omega_a
    lag = 2.0 * math.atan(wx / wa) + (math.atan(wx / f_lpf_rad_s) if f_lpf_rad_s > 0.0 else 0.0)
    return math.degrees(lag)


def derived_f_lpf(
    rate_hz: float = 1000.0, budget_deg: float = NOISE_SHARE * PAPER_TV_DEG, accel_noise: float | None = None
) -> float:
    """The highest cutoff [rad/s] whose predicted noise TV is ``budget_deg`` (bisection on
    the log of ω; 0 when no filter is needed)."""
    if elevator_tv_deg(0.0, rate_hz, accel_noise=accel_noise) <= budget_deg:
        return 0.0
    lo, hi = 1.0, 1e4
    for _ in range(40):
        mid = math.sqrt(lo * hi)
        if elevator_tv_deg(mid, rate_hz, accel_noise=accel_noise, n_grid=20_000) > budget_deg:
            hi = mid
        else:
            lo = mid
    return lo
