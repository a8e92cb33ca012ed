"""Longitudinal model of the saucer-shaped UAV (Deng et al. 2020, Eqs. (1)-(2), Table 2).

Reading of Table 2 (stated once, used everywhere): C_Lα, C_mα and C_mδe are **per degree**
of α and δ1LR; C_L0, C_m0 are dimensionless and C_mq multiplies the non-dimensional rate
c_A q / (2V). Internally everything is SI and radians, so the per-degree derivatives are
converted to per-radian here (``*_per_rad``). The per-radian reading makes the law diverge.

Airspeed V is constant (Section 2); by default it is the trim speed of the nominal model at
α0 = 3.41° (lift = weight), about 21.9 m/s.

Plant state vector ``x`` (SI, radians):
    0 h       altitude [m]
    1 mu      flight-path angle μ [rad]
    2 theta   pitch angle θ [rad]  (α = θ − μ)
    3 q       pitch rate [rad/s]
    4 delta1  applied elevator δ1LR [rad] (servo state; equals the command with no lag)
    5 track   along-track ground distance [m] (for lat/lon only; ẋ = V cos μ)
Input vector ``u``: [δ1LR command, δ2LR, δ3, throttle] in rad (throttle 0..1).

The effector coupling terms of Section 2, ΔC_Lδ(δ1LR, |δ2LR|, |δ3|) and ΔC_mδ(|δ2LR|, |δ3|),
are not given in the paper. Default smooth form (|δ| replaced by the smooth √(δ² + δ0²) − δ0,
δ0 = 1°, so the terms are C∞ and vanish at zero deflection):

    ΔC_Lδ = c_L1 δ1 + c_L2 a(δ2) + c_L3 a(δ3) + c_L13 δ1 a(δ3)
    ΔC_mδ = c_m2 a(δ2) + c_m3 a(δ3)

with δ in degrees and a(δ) = √(δ² + δ0²) − δ0; each scaled by ``coupling_scale``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from sitl.parameters import ParamBlock, param

DEG = math.pi / 180.0

# State and input indices (the wire contract in sitl.link.hil uses these too).
H, MU, THETA, Q, DELTA1, TRACK = range(6)
N_STATE = 6
U_DELTA1, U_DELTA2, U_DELTA3, U_THROTTLE = range(4)
N_INPUT = 4

#: Table 2 nominal coefficients, in the paper's own units (per degree where noted).
TABLE2 = {
    "C_L0": 0.0752,
    "C_Lalpha_per_deg": 0.03865,
    "C_m0": -0.0181,
    "C_malpha_per_deg": -0.0261,
    "C_mq": -0.04,
    "C_mdelta_e_per_deg": -0.18,
}
#: Order of the six uncertain aerodynamic coefficients (the "64 sign corners").
COEFFICIENTS = tuple(TABLE2)

MASS_KG = 13.0
S_M2 = 2.097
CHORD_M = 0.97991
RHO_KG_M3 = 1.225064
IY_KG_M2 = 1.79715
G_M_S2 = 9.8
ALPHA0_RAD = 3.41 * DEG
#: Effector travel of the airframe [rad], defined once: the plant saturates at it
#: (AircraftParams), the HIL channel map normalises to it (sitl.link.hil.ChannelMap) and each
#: controller commands within it (BS_DE_LIM, CF_DE_LIM, PID_DE_LIM); every block keeps its
#: own parameter and MAVLink name, only the default is this one fact.
ELEVATOR_LIMIT_RAD = 25 * DEG
TAILERON_LIMIT_RAD = 25 * DEG
RUDDER_LIMIT_RAD = 45 * DEG


def trim_airspeed_m_s(alpha_rad: float = ALPHA0_RAD, c_l0: float = TABLE2["C_L0"],
                      c_lalpha_per_deg: float = TABLE2["C_Lalpha_per_deg"]) -> float:
    """Airspeed at which lift equals weight at angle of attack ``alpha_rad`` (μ = 0). [m/s]"""
    c_l = c_l0 + c_lalpha_per_deg * (alpha_rad / DEG)
    return math.sqrt(2.0 * MASS_KG * G_M_S2 / (RHO_KG_M3 * S_M2 * c_l))


V_TRIM_M_S = trim_airspeed_m_s()


@dataclass(frozen=True)
class AircraftParams(ParamBlock):
    """True plant parameters (Table 2 with per-coefficient uncertainty applied by the scenario)."""

    mass_kg: float = param(MASS_KG, 0.1, 1000.0, "kg", "mass m", "AC_MASS")
    S_m2: float = param(S_M2, 0.01, 100.0, "m^2", "reference area S", "AC_S")
    c_A_m: float = param(CHORD_M, 0.01, 20.0, "m", "chord c_A", "AC_CHORD")
    rho_kg_m3: float = param(RHO_KG_M3, 0.1, 2.0, "kg/m^3", "air density ρ_h", "AC_RHO")
    Iy_kg_m2: float = param(IY_KG_M2, 0.01, 1000.0, "kg m^2", "pitch inertia I_y", "AC_IY")
    g_m_s2: float = param(G_M_S2, 0.0, 20.0, "m/s^2", "gravity g", "AC_G")
    V_m_s: float = param(V_TRIM_M_S, 1.0, 200.0, "m/s", "constant airspeed V", "AC_V")
    C_L0: float = param(TABLE2["C_L0"], -2.0, 2.0, "-", "lift at zero α", "AC_CL0")
    C_Lalpha_per_deg: float = param(TABLE2["C_Lalpha_per_deg"], -1.0, 1.0, "1/deg", "lift slope", "AC_CLA")
    C_m0: float = param(TABLE2["C_m0"], -1.0, 1.0, "-", "pitch moment at zero α", "AC_CM0")
    C_malpha_per_deg: float = param(TABLE2["C_malpha_per_deg"], -1.0, 1.0, "1/deg", "static stability", "AC_CMA")
    C_mq: float = param(TABLE2["C_mq"], -100.0, 100.0, "-", "pitch damping (per c_A q/2V)", "AC_CMQ")
    C_mdelta_e_per_deg: float = param(TABLE2["C_mdelta_e_per_deg"], -5.0, 5.0, "1/deg", "elevator power", "AC_CMDE")
    elevator_limit_rad: float = param(ELEVATOR_LIMIT_RAD, 0.01, 1.5, "rad", "elevator saturation |δ1LR|", "AC_DE_LIM")
    taileron_limit_rad: float = param(TAILERON_LIMIT_RAD, 0.01, 1.5, "rad", "outboard taileron limit |δ2LR|",
                                      "AC_D2_LIM")
    rudder_limit_rad: float = param(RUDDER_LIMIT_RAD, 0.01, 1.5, "rad", "split drag rudder limit |δ3|", "AC_D3_LIM")
    servo_tau_s: float = param(0.0, 0.0, 1.0, "s", "first-order elevator lag (0 = none)", "AC_SERVO_TAU")
    coupling_scale: float = param(0.0, 0.0, 10.0, "-", "scale of ΔC_Lδ, ΔC_mδ", "AC_CPL_SCALE")
    c_L1_per_deg: float = param(0.004, -1.0, 1.0, "1/deg", "ΔC_Lδ elevator lift", "AC_CPL_L1")
    c_L2_per_deg: float = param(-0.002, -1.0, 1.0, "1/deg", "ΔC_Lδ taileron lift loss", "AC_CPL_L2")
    c_L3_per_deg: float = param(-0.003, -1.0, 1.0, "1/deg", "ΔC_Lδ drag-rudder lift loss", "AC_CPL_L3")
    c_L13_per_deg2: float = param(-0.0001, -1.0, 1.0, "1/deg^2", "ΔC_Lδ rudder-elevator", "AC_CPL_L13")
    c_m2_per_deg: float = param(0.001, -1.0, 1.0, "1/deg", "ΔC_mδ taileron moment", "AC_CPL_M2")
    c_m3_per_deg: float = param(0.002, -1.0, 1.0, "1/deg", "ΔC_mδ drag-rudder moment", "AC_CPL_M3")

    @classmethod
    def with_uncertainty(cls, factors: dict[str, float] | None = None, **kw: float) -> AircraftParams:
        """Table 2 with each aerodynamic coefficient multiplied by ``factors[name]`` (default 1)."""
        unknown = set(factors or {}) - set(COEFFICIENTS)
        if unknown:
            raise ValueError(f"unknown aerodynamic coefficient(s) {sorted(unknown)}; known: {COEFFICIENTS}")
        values = {name: TABLE2[name] * (factors or {}).get(name, 1.0) for name in COEFFICIENTS}
        values.update(kw)
        return cls(**values)


# Kernel-side parameter indices (field order of AircraftParams).
(P_M, P_S, P_C, P_RHO, P_IY, P_G, P_V, P_CL0, P_CLA, P_CM0, P_CMA, P_CMQ, P_CMDE, P_DE_LIM,
 P_D2_LIM, P_D3_LIM, P_TAU, P_CPL, P_L1, P_L2, P_L3, P_L13, P_M2, P_M3) = range(24)

#: Degrees per radian (the inverse of DEG).
R2D = 180.0 / math.pi
_D0_DEG = 1.0


@njit(cache=True, error_model="numpy")
def _abs_smooth_deg(delta_rad: float) -> float:
    d = delta_rad * R2D
    return math.sqrt(d * d + _D0_DEG * _D0_DEG) - _D0_DEG


@njit(cache=True, error_model="numpy")
def coupling_coefficients(p: np.ndarray, d1: float, d2: float, d3: float) -> tuple[float, float]:
    """(ΔC_Lδ, ΔC_mδ) of Section 2 in the default smooth form (module docstring)."""
    a2 = _abs_smooth_deg(d2)
    a3 = _abs_smooth_deg(d3)
    d1_deg = d1 * R2D
    dcl = p[P_L1] * d1_deg + p[P_L2] * a2 + p[P_L3] * a3 + p[P_L13] * d1_deg * a3
    dcm = p[P_M2] * a2 + p[P_M3] * a3
    return p[P_CPL] * dcl, p[P_CPL] * dcm


@njit(cache=True, error_model="numpy")
def air_loads(p: np.ndarray, v_air: float, alpha: float, q_air: float, d1: float, d2: float,
              d3: float) -> tuple[float, float]:
    """L [N] and M [N m] of Section 2 at airspeed ``v_air`` [m/s], angle of attack ``alpha``
    and aerodynamic pitch rate ``q_air`` (derivatives per degree, see module doc)."""
    qs = 0.5 * p[P_RHO] * v_air * v_air * p[P_S]
    alpha_deg = alpha * R2D
    dcl, dcm = coupling_coefficients(p, d1, d2, d3)
    lift = qs * (p[P_CL0] + p[P_CLA] * alpha_deg + dcl)
    c = p[P_C]
    cm = (p[P_CM0] + p[P_CMA] * alpha_deg + p[P_CMQ] * c * q_air / (2.0 * v_air)
          + p[P_CMDE] * d1 * R2D + dcm)
    return lift, qs * c * cm


@njit(cache=True, error_model="numpy")
def lift_and_moment(p: np.ndarray, mu: float, theta: float, q: float, d1: float, d2: float,
                    d3: float) -> tuple[float, float]:
    """L [N] and M [N m] of Section 2 in still air (airspeed V, α = θ − μ, rate q)."""
    return air_loads(p, p[P_V], theta - mu, q, d1, d2, d3)


@njit(cache=True, error_model="numpy")
def _rates(xdot: np.ndarray, x: np.ndarray, u: np.ndarray, p: np.ndarray, lift_normal: float, moment: float,
           d_mu_ext: float, d_q_ext: float) -> np.ndarray:
    """ẋ of Eq. (1) from the lift normal to the path [N] and the pitching moment [N m], written
    into ``xdot`` (an output argument: RK4 reuses one buffer, :func:`sitl.integrators.rk4_integrator_exo`)."""
    mu, d1 = x[MU], x[DELTA1]
    m = p[P_M]
    v = p[P_V]
    xdot[H] = v * math.sin(mu)
    xdot[MU] = (lift_normal - m * p[P_G] * math.cos(mu)) / (m * v) + d_mu_ext
    xdot[THETA] = x[Q]
    xdot[TRACK] = v * math.cos(mu)
    xdot[Q] = moment / p[P_IY] + d_q_ext
    lim = p[P_DE_LIM]
    cmd = min(max(u[U_DELTA1], -lim), lim)
    if p[P_TAU] > 0.0:
        xdot[DELTA1] = (cmd - d1) / p[P_TAU]
    else:
        xdot[DELTA1] = 0.0  # no lag: the applied deflection is set to the command (see apply_input)
    return xdot


@njit(cache=True, error_model="numpy")
def derivatives(t: float, x: np.ndarray, u: np.ndarray, p: np.ndarray,
                d_mu_ext: float, d_q_ext: float) -> np.ndarray:
    """ẋ = f(t, x, u, p): Eq. (1) with p = r = β = γ = 0 and thrust folded into d_μ, d_q.

    ``d_mu_ext`` [rad/s] is added to μ̇ and ``d_q_ext`` [rad/s²] to q̇ (Section 5).
    """
    return derivatives_into(np.empty(N_STATE), t, x, u, p, d_mu_ext, d_q_ext)


@njit(cache=True, error_model="numpy")
def derivatives_into(xdot: np.ndarray, t: float, x: np.ndarray, u: np.ndarray, p: np.ndarray,
                     d_mu_ext: float, d_q_ext: float) -> np.ndarray:
    """:func:`derivatives` written into ``xdot`` (returned)."""
    lift, moment = lift_and_moment(p, x[MU], x[THETA], x[Q], x[DELTA1], u[U_DELTA2], u[U_DELTA3])
    return _rates(xdot, x, u, p, lift, moment, d_mu_ext, d_q_ext)


@njit(cache=True, error_model="numpy")
def air_data(p: np.ndarray, x: np.ndarray, u_g: float, w_g: float) -> tuple[float, float]:
    """(airspeed V_a [m/s], Δα = α − α_a [rad]) in a wind of along-track ``u_g`` (+ forward)
    and vertical ``w_g`` (+ down) [m/s] (earth axes, :mod:`sitl.turbulence`).

    V, the paper's constant speed, is the speed along the inertial path (the kinematics of
    Eq. (1) keep it); the air moves at (u_g, w_g), so in path axes (along, normal-down) the
    wind is (u_p, w_p) = (u_g cos μ − w_g sin μ, u_g sin μ + w_g cos μ), the air-relative
    velocity (V − u_p, −w_p), V_a = |·| and the relative wind is turned by
    Δα = atan2(w_p, V − u_p): a downdraft lowers α, a headwind raises V_a (q̄ = ρ V_a²/2)."""
    cm = math.cos(x[MU])
    sm = math.sin(x[MU])
    u_p = u_g * cm - w_g * sm
    w_p = u_g * sm + w_g * cm
    vr = p[P_V] - u_p
    return math.sqrt(vr * vr + w_p * w_p), math.atan2(w_p, vr)


@njit(cache=True, error_model="numpy")
def derivatives_in_wind(t: float, x: np.ndarray, u: np.ndarray, p: np.ndarray, d_mu_ext: float,
                        d_q_ext: float, u_g: float, w_g: float, q_g: float) -> np.ndarray:
    """:func:`derivatives_in_wind_into` into a new array."""
    return derivatives_in_wind_into(np.empty(N_STATE), t, x, u, p, d_mu_ext, d_q_ext, u_g, w_g, q_g)


@njit(cache=True, error_model="numpy")
def derivatives_in_wind_into(xdot: np.ndarray, t: float, x: np.ndarray, u: np.ndarray, p: np.ndarray,
                             d_mu_ext: float, d_q_ext: float, u_g: float, w_g: float, q_g: float) -> np.ndarray:
    """:func:`derivatives` in moving air: the loads at airspeed V_a, α_a = α − Δα and
    aerodynamic rate q − q_g (:func:`air_data`; q_g = −∂w_g/∂x, MIL-F-8785C §3.7.2.1 sign as
    Etkin's). Lift is normal to the air-relative velocity: its component normal to the
    inertial path, L cos Δα, turns the path; the along-path part L sin Δα is taken up by
    whatever holds V constant (Section 2's assumption), as the thrust is."""
    v_air, dalpha = air_data(p, x, u_g, w_g)
    lift, moment = air_loads(p, v_air, x[THETA] - x[MU] - dalpha, x[Q] - q_g, x[DELTA1],
                             u[U_DELTA2], u[U_DELTA3])
    return _rates(xdot, x, u, p, lift * math.cos(dalpha), moment, d_mu_ext, d_q_ext)


@njit(cache=True, error_model="numpy")
def apply_input(x: np.ndarray, u: np.ndarray, p: np.ndarray) -> np.ndarray:
    """State at the start of a hold period: with no servo lag the elevator jumps to the
    (saturated) command; with a lag it keeps its state and is driven by ``derivatives``."""
    y = x.copy()
    if p[P_TAU] <= 0.0:
        lim = p[P_DE_LIM]
        y[DELTA1] = min(max(u[U_DELTA1], -lim), lim)
    return y


@njit(cache=True, error_model="numpy")
def specific_force_body(p: np.ndarray, x: np.ndarray, mu_dot: float) -> tuple[float, float]:
    """Accelerometer reading (specific force) in body x, z [m/s²] for wings-level flight.

    Kinematic acceleration is V μ̇ normal to the path (V constant); specific force is that
    minus gravity, rotated into the body axes (pitch θ, α = θ − μ).
    """
    v = p[P_V]
    theta = x[THETA]
    alpha = theta - x[MU]
    g = p[P_G]
    fx = v * mu_dot * math.sin(alpha) + g * math.sin(theta)
    fz = -v * mu_dot * math.cos(alpha) - g * math.cos(theta)
    return fx, fz


@njit(cache=True, error_model="numpy")
def control_model(p: np.ndarray, mu: float, theta: float, q: float) -> tuple[float, float, float, float]:
    """Terms of the control-oriented model, Eq. (2): (f_μ, φ2, f_θ,μ,q, φ4).

    μ̇ = f_μ + φ2 θ + d_μ,   q̇ = f_θ,μ,q + φ4 δ1LR + d_q, with
    f_μ = (QS(C_L0 − C_Lα μ) − m g cos μ)/(mV), φ2 = QS C_Lα/(mV),
    f_θ,μ,q = QS c_A (C_m0 + C_mα(θ − μ) + C_mq c_A q/(2V))/I_y, φ4 = QS c_A C_mδe/I_y,
    all derivatives per radian. ``p`` is the model the caller believes (nominal for the law).
    """
    v = p[P_V]
    m = p[P_M]
    qs = 0.5 * p[P_RHO] * v * v * p[P_S]
    cla = p[P_CLA] * R2D
    cma = p[P_CMA] * R2D
    cmde = p[P_CMDE] * R2D
    c = p[P_C]
    f_mu = (qs * (p[P_CL0] - cla * mu) - m * p[P_G] * math.cos(mu)) / (m * v)
    phi2 = qs * cla / (m * v)
    f_q = qs * c * (p[P_CM0] + cma * (theta - mu) + p[P_CMQ] * c * q / (2.0 * v)) / p[P_IY]
    phi4 = qs * c * cmde / p[P_IY]
    return f_mu, phi2, f_q, phi4
