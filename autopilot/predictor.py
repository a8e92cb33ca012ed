"""Loop-delay predictor and the delay margin of the law (issue 10, item 4).

Over a real link the elevator computed from the state sampled at t_k takes effect only at
t_k + D (D = n periods: uplink, computation, downlink, and the wait for the simulator's
next tick). The law of Section 3 is designed for D = 0; with its high-gain observers and
finite-time differentiators it diverges from D ≈ 5 ms (measured, docs/real-time.md).

**Predictor.** Every controller flies on the state predicted over D instead of the
measured one (one block for all of them). The prediction integrates the nominal
control-oriented model of Eq. (2),

    ḣ = V sin μ,   μ̇ = f_μ + φ2 θ + d̂_μ,   θ̇ = q,   q̇ = f_θ,μ,q + φ4 δ + d̂_q,

from the estimate at t_k over the n periods to come, with the elevator the simulator will
hold in each of them: the last n commands already sent (zero-order hold, one RK4 step per
period). This is the Smith predictor (O. J. M. Smith, *Chem. Eng. Prog.* 53, 1957) in its
state-prediction form (finite spectrum assignment: Manitius & Olbrot, *IEEE TAC* 24(4),
1979; Artstein's reduction, *IEEE TAC* 27(4), 1982), with the observer's disturbance
estimate held over the horizon as in the predictive ESO of Zheng & Gao (*ISA Trans.* 53,
2014). In predicted coordinates the law sees a delay-free plant plus the prediction error;
the ESOs of Eqs. (15), (27) are driven with the same predicted states and the elevator that
is applied between them, so they estimate the mismatch as disturbance, as designed.

**How much delay.** In predicted coordinates only the prediction error reaches the loop
late. With the nominal model wrong by a relative ε, the loop stays stable while
ε |T₀(jω)| |e^(−jωD) − 1| < 1 (robust stability of a Smith predictor under model error:
Morari & Zafiriou, *Robust Process Control*, 1989, ch. 4; Palmor, *The Control Handbook*,
1996), and with |e^(−jωD) − 1| ≤ ωD up to the loop's fastest mode ω_max that is

    D < D_max = 1 / (ε ω_max).

ω_max is the larger ESO linear-region bandwidth w1/ς2 of Eq. (7) (80 rad/s for μ, 75 for
q at Section 5's gains), ε the uncertainty the law is designed for (Section 5: ±15 %), so
D_max ≈ 83 ms. Inside it the law needs no retuning, and slowing it hurts: at D = 39 ms
(20 ms each way) halving k3, k4 and the ESO bandwidths raised max |h − h_d| from 0.05 m to
0.31 m, since a slower ESO's held d̂ predicts worse (measured, docs/real-time.md). The paper's gains
therefore fly unchanged at every delay; past D_max the autopilot says so (an event, and
``beyond_delay_margin`` in its report): no retuning tried there (k3, k4, ESO ς or w, FTCD
ε, outer gains, each ×0.5 or ×0.25) kept D = 79 ms from diverging. The bound takes
|T₀| ≤ 1; the loop's resonance makes the real limit lower (in band at 59 ms, not at 79 ms).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from sitl.aircraft import P_V, control_model
from sitl.parameters import ParamBlock, param

#: Longest horizon the predictor keeps controls for [periods] (0.5 s at 1 kHz).
RING = 512


@dataclass(frozen=True)
class LinkParams(ParamBlock):
    """How the autopilot treats the loop delay of its HIL link."""

    delay_ms: float = param(-1.0, -1.0, 400.0, "ms",
                            "loop delay predicted over; -1: measured (TIMESYNC round trip)", "LINK_DELAY_MS")
    use_dhat: float = param(1.0, 0.0, 1.0, "-", "1: hold the ESO disturbance estimates over the horizon",
                            "PRED_USE_DHAT")
    uncertainty: float = param(0.15, 0.01, 1.0, "-", "relative model error the delay margin allows for",
                               "PRED_UNCERT")


P_DELAY_MS, P_USE_DHAT, P_UNCERT = range(3)

# Estimate vector layout (autopilot.estimator): [h, μ, θ, q]
_H, _MU, _TH, _Q = range(4)


@njit(cache=True, error_model="numpy")
def _rhs(nominal: np.ndarray, x: np.ndarray, delta: float, d_mu: float, d_q: float) -> np.ndarray:
    """Eq. (2) with the disturbances held: d/dt [h, μ, θ, q]."""
    f_mu, phi2, f_q, phi4 = control_model(nominal, x[_MU], x[_TH], x[_Q])
    dx = np.empty(4)
    dx[_H] = nominal[P_V] * math.sin(x[_MU])
    dx[_MU] = f_mu + phi2 * x[_TH] + d_mu
    dx[_TH] = x[_Q]
    dx[_Q] = f_q + phi4 * delta + d_q
    return dx


@njit(cache=True, error_model="numpy")
def predict(nominal: np.ndarray, est: np.ndarray, ring: np.ndarray, pos: int, n: int, period_s: float,
            d_mu: float, d_q: float) -> np.ndarray:
    """Estimate [h, μ, θ, q] at t_k → prediction at t_k + n T.

    ``ring[(pos − n + j) % RING]`` is the elevator [rad] held over period j = 0 … n − 1 of
    the horizon (the last n commands sent, oldest first); ``d_mu`` [rad/s], ``d_q``
    [rad/s²] are held. One RK4 step per period. n = 0 returns the estimate unchanged.
    """
    x = est.copy()
    h = period_s
    for j in range(n):
        u = ring[(pos - n + j) % RING]
        k1 = _rhs(nominal, x, u, d_mu, d_q)
        k2 = _rhs(nominal, x + 0.5 * h * k1, u, d_mu, d_q)
        k3 = _rhs(nominal, x + 0.5 * h * k2, u, d_mu, d_q)
        k4 = _rhs(nominal, x + h * k3, u, d_mu, d_q)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def fastest_rate_rad_s(params) -> float:
    """ω_max [rad/s] of a :class:`autopilot.controller.ControllerParams`: the larger ESO
    linear-region bandwidth w1/ς2 (Eq. (7)), the fastest mode of the loop."""
    return max(params.eso_q.w1 / params.eso_q.s2, params.eso_mu.w1 / params.eso_mu.s2)


def delay_margin_s(params) -> float:
    """D_max = 1 / (ε ω_max) [s] (module docstring)."""
    return 1.0 / (params.link.uncertainty * fastest_rate_rad_s(params))


def delay_periods(delay_s: float, period_s: float) -> int:
    """Horizon n [periods] for a loop delay [s] (rounded; at most RING − 1)."""
    return int(min(max(round(delay_s / period_s), 0), RING - 1))
