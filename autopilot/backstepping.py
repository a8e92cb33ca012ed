"""Composite backstepping law of Section 3.3: Eqs. (9), (16), (23), (29).

    μ_r = −(k1/V + 1/2) z_h + ḣ_d / V                                           (9)
    θ_r = [ −z_μ (k2 + V/2 + 1/2 + φ2²/(4 λ1²)) − f_μ − d̂_μ + x_μr ] / φ2         (16)
    q_r = −z_θ (k3 + λ1² + 1) + x_θr                                             (23)
    δ1LR = [ −z_q (k4 + 1) − f_θ,μ,q − d̂_q + x_qr ] / φ4                         (29)

with z_h = h − h_d, z_μ = μ − μ_r, z_θ = θ − θ_r, z_q = q − q_r; x_μr, x_θr, x_qr are the
FTCD derivatives of μ_r, θ_r, q_r (Lemma 1) and d̂_μ, d̂_q the ESO estimates (Eqs. (15), (27)).

λ1 is the Young's-inequality weight of Eq. (13) (φ2 z_μ z_θ ≤ φ2² z_μ²/(4λ1²) + λ1² z_θ²).
The paper does not give it; the default λ1 = 1 keeps both added gains moderate
(φ2²/(4λ1²) ≈ 5.7 in Eq. (16) and λ1² = 1 in Eq. (23)). It is exposed as BS_LAMBDA1.
"""

from __future__ import annotations

from dataclasses import dataclass

from numba import njit

from sitl.aircraft import ELEVATOR_LIMIT_RAD
from sitl.parameters import ParamBlock, param


@dataclass(frozen=True)
class LawParams(ParamBlock):
    """Backstepping gains of Section 5 and the commanded-deflection limit."""

    k1: float = param(5.0, 1e-3, 100.0, "-", "altitude gain k1 (Eq. 9)", "BS_K1")
    k2: float = param(7.0, 0.5, 100.0, "-", "path-angle gain k2 > 1/2 (Eq. 16)", "BS_K2")
    k3: float = param(8.0, 1e-3, 100.0, "-", "pitch gain k3 (Eq. 23)", "BS_K3")
    k4: float = param(10.0, 0.5, 100.0, "-", "pitch-rate gain k4 > 1/2 (Eq. 29)", "BS_K4")
    lambda1: float = param(1.0, 0.05, 20.0, "-", "Young's weight λ1 (Eq. 13)", "BS_LAMBDA1")
    elevator_limit_rad: float = param(ELEVATOR_LIMIT_RAD, 0.01, 1.5, "rad", "commanded |δ1LR| limit", "BS_DE_LIM")


@njit(cache=True, error_model="numpy", inline="always")
def mu_r(k1: float, v: float, z_h: float, h_d_dot: float) -> float:
    """Eq. (9): flight-path-angle virtual control [rad]."""
    return -(k1 / v + 0.5) * z_h + h_d_dot / v


@njit(cache=True, error_model="numpy", inline="always")
def theta_r(k2: float, lambda1: float, v: float, phi2: float, z_mu: float, f_mu: float,
            d_mu_hat: float, x_mu_r: float) -> float:
    """Eq. (16): pitch-angle virtual control [rad]."""
    gain = k2 + 0.5 * v + 0.5 + phi2 * phi2 / (4.0 * lambda1 * lambda1)
    return (-z_mu * gain - f_mu - d_mu_hat + x_mu_r) / phi2


@njit(cache=True, error_model="numpy", inline="always")
def q_r(k3: float, lambda1: float, z_theta: float, x_theta_r: float) -> float:
    """Eq. (23): pitch-rate virtual control [rad/s]."""
    return -z_theta * (k3 + lambda1 * lambda1 + 1.0) + x_theta_r


@njit(cache=True, error_model="numpy", inline="always")
def elevator(k4: float, phi4: float, z_q: float, f_q: float, d_q_hat: float, x_q_r: float) -> float:
    """Eq. (29): elevator δ1LR [rad] before saturation."""
    return (-z_q * (k4 + 1.0) - f_q - d_q_hat + x_q_r) / phi4
