"""State estimator: what arrives in HIL_STATE → the states the law needs (h, μ, θ, q).

θ and q come straight from ``pitch`` and ``pitchspeed`` (float32 on the wire, smooth). μ and
h are fused, because the wire quantises them (altitude to 1 mm, velocity to 1 cm/s, so
μ = atan2(−v_d, |v_h|) moves in ~0.5 mrad steps; the accelerometer to 1 mG) and the law
differentiates them through the FTCD chain up to three times: at small amplitude the
implicit FTCD is a dead-beat differentiator, so any step in an estimate becomes an elevator
spike. The estimates must therefore be smooth to high order, without lag.

Complementary filters, lag-free on the inertial path, with the measurement residual passed
through cascaded first-order low-passes (each a = 1 − e^(−ω T)) before it corrects:

    μ̇_acc = (a_up cos μ̂ − a_h sin μ̂) / V       path-normal acceleration from the specific
                                                  force (body x, z) and θ, wings level
    r = LP²_ωa(μ̇_acc)                            accelerometer staircase smoothed (2nd order)
    μ̂̇ = r + k_μ · LP²_ωc(μ_meas − μ̂)            correction rolls off at 1/s³
    ĥ̇ = V sin μ̂ + (k_h + k_hi/s) · LP³_ωc(h_meas − ĥ)   correction rolls off at 1/s⁴

Each residual is taken against the prediction for the current sample. The integral term
removes the altitude bias that the 1 cm/s velocity rounding leaves in steady climbs.
Loop stability: k/(s (1 + s/ω_c)^n) has ~80° phase margin for k ≪ ω_c (defaults k = 2,
ω_c = 20 rad/s). ω_a trades lag for smoothness: at 60 rad/s the accelerometer lag lets
the start-up transient diverge on 40 of the 64 uncertainty corners; at 200 rad/s none
does, with elevator total variation 34° (400 rad/s: 80°). ``use_accel`` = 0 drops the
accelerometer (μ̂ then follows μ_meas alone).

State: [ĥ, μ̂, r1, r2, cμ1, cμ2, ch1, ch2, ch3, climb bias, initialised]. Measurement vector (SI, from
sitl.link.hil.wire_to_measurement): [h, v_n, v_e, v_d, pitch, pitch rate, f_x, f_z].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from sitl.link.hil import M_FX, M_FZ, M_H, M_PITCH, M_Q, M_VD, M_VE, M_VN  # the measurement, the link's layout
from sitl.parameters import ParamBlock, param

S_H, S_MU, S_R1, S_R2, S_CM1, S_CM2, S_CH1, S_CH2, S_CH3, S_BIAS, S_INIT = range(11)
N_STATE = 11
# Estimate vector handed to the controllers:
E_H, E_MU, E_THETA, E_Q = range(4)
N_EST = 4


@dataclass(frozen=True)
class EstimatorParams(ParamBlock):
    """Complementary-filter gains and bandwidths."""

    k_h: float = param(2.0, 0.0, 100.0, "1/s", "altitude correction gain", "EST_K_H")
    k_hi: float = param(1.0, 0.0, 100.0, "1/s^2", "climb-rate bias (integral) gain", "EST_K_HI")
    k_mu: float = param(2.0, 0.0, 100.0, "1/s", "path-angle correction gain", "EST_K_MU")
    omega_c: float = param(20.0, 0.1, 1000.0, "rad/s", "residual low-pass bandwidth", "EST_W_C")
    omega_a: float = param(200.0, 0.1, 5000.0, "rad/s", "accelerometer low-pass bandwidth", "EST_W_A")
    use_accel: float = param(1.0, 0.0, 1.0, "-", "1: propagate μ with the accelerometer", "EST_USE_ACC")
    g_m_s2: float = param(9.8, 0.0, 20.0, "m/s^2", "gravity removed from the specific force", "EST_G")


P_KH, P_KHI, P_KMU, P_WC, P_WA, P_USE_ACC, P_G = range(7)


@njit(cache=True, error_model="numpy", inline="always")
def path_angle(vn: float, ve: float, vd: float) -> float:
    """Flight-path angle μ = atan2(−v_d, |v_h|) [rad] from NED velocity."""
    return math.atan2(-vd, math.sqrt(vn * vn + ve * ve))


@njit(cache=True, error_model="numpy", inline="always")
def path_angle_rate(g: float, v: float, theta: float, mu: float, fx: float, fz: float) -> float:
    """μ̇ [rad/s] from body specific force (fx, fz) [m/s²], pitch θ and current μ (wings level)."""
    c = math.cos(theta)
    s = math.sin(theta)
    a_h = fx * c + fz * s
    a_up = fx * s - fz * c - g
    return (a_up * math.cos(mu) - a_h * math.sin(mu)) / v


@njit(cache=True, error_model="numpy")
def estimator_step(p: np.ndarray, s: np.ndarray, m: np.ndarray, v: float,
                   period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(new state, estimate [h, μ, θ, q]) after measurement ``m``; V [m/s] known airspeed."""
    out = s.copy()
    mu_meas = path_angle(m[M_VN], m[M_VE], m[M_VD])
    theta = m[M_PITCH]
    use_acc = p[P_USE_ACC] >= 0.5
    if s[S_INIT] == 0.0:
        out[:] = 0.0
        out[S_H] = m[M_H]
        out[S_MU] = mu_meas
        if use_acc:
            r = path_angle_rate(p[P_G], v, theta, mu_meas, m[M_FX], m[M_FZ])
            out[S_R1] = r
            out[S_R2] = r
        out[S_INIT] = 1.0
    else:
        T = period_s
        a_c = 1.0 - math.exp(-p[P_WC] * T)
        mu0 = s[S_MU]
        if use_acc:
            a_a = 1.0 - math.exp(-p[P_WA] * T)
            r_new = path_angle_rate(p[P_G], v, theta, mu0, m[M_FX], m[M_FZ])
            out[S_R1] = s[S_R1] + a_a * (r_new - s[S_R1])
            out[S_R2] = s[S_R2] + a_a * (out[S_R1] - s[S_R2])
        else:
            out[S_R1] = 0.0
            out[S_R2] = 0.0
        # predict with the inertial rates, then correct with the residual of the prediction
        mu_pred = mu0 + 0.5 * T * (s[S_R2] + out[S_R2])
        out[S_CM1] = s[S_CM1] + a_c * ((mu_meas - mu_pred) - s[S_CM1])
        out[S_CM2] = s[S_CM2] + a_c * (out[S_CM1] - s[S_CM2])
        mu = mu_pred + T * p[P_KMU] * out[S_CM2]
        h_pred = s[S_H] + 0.5 * T * v * (math.sin(mu0) + math.sin(mu))
        out[S_CH1] = s[S_CH1] + a_c * ((m[M_H] - h_pred) - s[S_CH1])
        out[S_CH2] = s[S_CH2] + a_c * (out[S_CH1] - s[S_CH2])
        out[S_CH3] = s[S_CH3] + a_c * (out[S_CH2] - s[S_CH3])
        out[S_BIAS] = s[S_BIAS] + T * p[P_KHI] * out[S_CH3]
        out[S_H] = h_pred + T * (p[P_KH] * out[S_CH3] + out[S_BIAS])
        out[S_MU] = mu
    est = np.empty(N_EST)
    est[E_H] = out[S_H]
    est[E_MU] = out[S_MU]
    est[E_THETA] = theta
    est[E_Q] = m[M_Q]
    return out, est
