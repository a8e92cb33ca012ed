"""LQR altitude hold with integral action on the linearised Eq. (2) model.

Design model: Eq. (2) without disturbances, linearised about level trim (μ = 0, q = 0,
θ = θ0, δ1LR = δ0) of the nominal aircraft the autopilot believes, with the altitude error's
integral z appended (so a constant disturbance leaves no altitude offset)::

    x = [z, e_h, μ − μ_d, θ − θ_d, q],   ż = e_h,   ė_h = V (μ − μ_d),
    μ̇ = a_μμ μ + φ2 θ,   θ̇ = q,   q̇ = a_qμ μ + a_qθ θ + a_qq q + φ4 (δ − δ0)

(the partial derivatives of f_μ and f_θ,μ,q by central differences of
:func:`sitl.aircraft.control_model`). The gain K = R⁻¹ Bᵀ P comes from SciPy's continuous
algebraic Riccati solver (:func:`scipy.linalg.solve_continuous_are`) for the weights below,
each a parameter: a ground station that sets one (``param set LQR_Q_H 400``) gets a law
redesigned from the next step on. The law: δ1LR = δ0 − K x, with μ_d = ḣ_d / V and
θ_d = θ0 + μ_d (steady climb), the integral frozen while the elevator saturates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.linalg import solve_continuous_are

from autopilot import law
from autopilot import signals as sig
from autopilot.estimator import E_H, E_MU, E_Q, E_THETA
from autopilot.law import REF_HD, REF_HD_DOT
from sitl.aircraft import ELEVATOR_LIMIT_RAD, P_V, control_model
from sitl.parameters import ParamBlock, param


@dataclass(frozen=True)
class LQRParams(ParamBlock):
    """Diagonal LQR weights (Bryson: 1 / acceptable excursion²) and the limits."""

    q_z: float = param(400.0, 0.0, 1e8, "1/(m^2 s^2)", "weight on ∫(h − h_d)", "LQR_Q_Z")
    q_h: float = param(400.0, 0.0, 1e8, "1/m^2", "weight on h − h_d", "LQR_Q_H")
    q_mu: float = param(100.0, 0.0, 1e8, "1/rad^2", "weight on μ − μ_d", "LQR_Q_MU")
    q_theta: float = param(10.0, 0.0, 1e8, "1/rad^2", "weight on θ − θ_d", "LQR_Q_TH")
    q_q: float = param(1.0, 0.0, 1e8, "s^2/rad^2", "weight on q", "LQR_Q_Q")
    r: float = param(100.0, 1e-6, 1e8, "1/rad^2", "weight on δ1LR − δ0", "LQR_R")
    z_max: float = param(5.0, 0.0, 1e3, "m s", "integrator clamp", "LQR_Z_MAX")
    elevator_limit_rad: float = param(ELEVATOR_LIMIT_RAD, 0.01, 1.5, "rad", "commanded |δ1LR| limit", "LQR_DE_LIM")


#: Flat parameters: the gain K (5), trim δ0 and θ0, the integrator clamp, the elevator limit.
P_K, P_DELTA0, P_THETA0, P_ZMAX, P_DE_LIM, N_P = 0, 5, 6, 7, 8, 9
#: State: the altitude error's integral [m s], initialised flag.
S_Z, S_INIT = 0, 1
N_STATE = 2


def linearised(nominal: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(A, B, θ0, δ0) of the design model (module docstring) at level trim of ``nominal``."""
    f_mu0, phi2, _, phi4 = control_model(nominal, 0.0, 0.0, 0.0)
    theta0 = -f_mu0 / phi2                       # μ̇ = 0 at μ = 0
    f_q0 = control_model(nominal, 0.0, theta0, 0.0)[2]
    delta0 = -f_q0 / phi4                        # q̇ = 0
    eps = 1e-6

    def d(i: int, j: int) -> float:              # ∂(f_μ + φ2 θ, f_q)[i] / ∂(μ, θ, q)[j]
        x = np.array([0.0, theta0, 0.0])
        hi, lo = x.copy(), x.copy()
        hi[j] += eps
        lo[j] -= eps
        fh, fl = control_model(nominal, *hi), control_model(nominal, *lo)
        gh = (fh[0] + fh[1] * hi[1], fh[2])[i]
        gl = (fl[0] + fl[1] * lo[1], fl[2])[i]
        return (gh - gl) / (2 * eps)

    v = nominal[P_V]
    a = np.array([[0, 1, 0, 0, 0],
                  [0, 0, v, 0, 0],
                  [0, 0, d(0, 0), d(0, 1), d(0, 2)],
                  [0, 0, 0, 0, 1],
                  [0, 0, d(1, 0), d(1, 1), d(1, 2)]], dtype=float)
    b = np.array([[0.0], [0.0], [0.0], [0.0], [phi4]])
    return a, b, theta0, delta0


def gain(block: LQRParams, nominal: np.ndarray) -> np.ndarray:
    """K (1×5) of the LQR for ``block``'s weights on the linearised model of ``nominal``."""
    a, b, _, _ = linearised(nominal)
    q = np.diag([block.q_z, block.q_h, block.q_mu, block.q_theta, block.q_q])
    p = solve_continuous_are(a, b, q, np.array([[block.r]]))
    return (b.T @ p / block.r).ravel()


def flatten(cp, period_s: float) -> np.ndarray:
    """The law's flat parameters from the ControllerParams ``cp``: designed here, once per
    parameter change, on the nominal model the autopilot believes (``cp.nominal``)."""
    block: LQRParams = cp.gains
    nominal = cp.nominal.to_array()
    _, _, theta0, delta0 = linearised(nominal)
    return np.concatenate([gain(block, nominal), [delta0, theta0, block.z_max, block.elevator_limit_rad]])


@njit(cache=True)
def step(p: np.ndarray, s: np.ndarray, est: np.ndarray, ref: np.ndarray, nominal: np.ndarray,
         period_s: float):
    """(new state, outputs) of one control period: δ1LR = δ0 − K x (module docstring)."""
    h, mu, theta, q = est[E_H], est[E_MU], est[E_THETA], est[E_Q]
    v = nominal[P_V]
    e_h = h - ref[REF_HD]
    mu_d = ref[REF_HD_DOT] / v
    th_d = p[P_THETA0] + mu_d
    z = s[S_Z]
    raw = p[P_DELTA0] - (p[P_K] * z + p[P_K + 1] * e_h + p[P_K + 2] * (mu - mu_d)
                         + p[P_K + 3] * (theta - th_d) + p[P_K + 4] * q)
    lim = p[P_DE_LIM]
    delta = min(max(raw, -lim), lim)
    ns = s.copy()
    if delta == raw:                               # anti-windup: hold the integral in saturation
        ns[S_Z] = min(max(z + period_s * e_h, -p[P_ZMAX]), p[P_ZMAX])
    ns[S_INIT] = 1.0
    out = np.zeros(sig.N_OUT)
    out[sig.DELTA1] = delta
    out[sig.MU_R] = mu_d
    out[sig.THETA_R] = th_d
    out[sig.Z_H] = e_h
    out[sig.Z_MU] = mu - mu_d
    out[sig.Z_THETA] = theta - th_d
    out[sig.Z_Q] = q
    return ns, out


Law = law.Law(name="examples.lqr:Law", params=LQRParams(), n_state=N_STATE, step=step, flatten=flatten,
          select=lambda cp: cp, doc="LQR with integral action on the linearised Eq. (2) (scipy CARE)")
