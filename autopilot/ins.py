"""Longitudinal strapdown INS: raw IMU, barometer and GPS → the 8-vector measurement the
complementary filter (:mod:`autopilot.estimator`) and the law take in state mode.

Wings-level flight on a fixed track (the model of Section 2: p = r = β = 0) leaves a
vertical-plane navigation problem. Extended Kalman filter over

    x = [h, v_h, v_d, θ, b_q, b_ax, b_az, b_baro]
        h altitude [m, up], v_h along-track and v_d down ground velocity [m/s], θ pitch [rad],
        b_q gyro-y bias [rad/s], b_ax, b_az accelerometer biases [m/s², body x, z],
        b_baro barometric altitude bias [m] (weather, calibration),

propagated every IMU sample (period T) by the bias-corrected gyro and specific force
f = (f_x, f_z) [m/s², body FRD] rotated by θ (gravity g = EST_G):

    θ̇ = q_m − b_q,  v̇_h = f_x cos θ + f_z sin θ,  v̇_d = −f_x sin θ + f_z cos θ + g,  ḣ = −v_d

(forward Euler on θ and v, trapezoid on h; Φ = I + F T, P ← Φ P Φᵀ + Q T, Q from the
noise densities below), and corrected by scalar updates:

* barometer, every sample that has a new one (``fields_updated``):
  z = alt_baro − τ_b v_d ≈ h + b_baro (first-order lag τ_b compensated with the estimated
  climb rate, exact for a lag at constant ḣ: 5 cm at 5 m/s and the MS5611's 10 ms), R = σ_baro²;
* GPS (5-10 Hz), each fix against the state ``INS_GPS_DELAY`` earlier, kept in a ring of
  [h, v_h, v_d] per sample (with every later correction added: :func:`delayed`): alt
  (R = max(epv, σ_gps,alt)²), horizontal speed √(v_n² + v_e²) and v_d (R = σ_gps,vel²).
  The gain is the current P's (the cross covariances change little over 0.1 s: a 1 mrad
  pitch error moves v_h by 1 mm/s in it), and the correction goes to the current state
  and, through the running sum of corrections, to the past the next fix is compared
  with, so nothing is fused twice.

Why a Kalman filter rather than a complementary filter. θ is observable only through the
velocity error it makes (a pitch error δθ tilts gravity into v̇_h: δv̇_h ≈ −g δθ), and b_q
only through θ; the coupling is three integrators deep, the time constants follow from
the noise figures (a 0.3 °/s gyro bias within 0.5 mrad/s in 20 s: tests/test_ins.py),
and a fixed-gain complementary filter would have to hand-tune a 3rd-order loop per sensor set. The
EKF's gains come from the sensor figures (the same table the datasheets give) and it
weights GPS by the receiver's own epv. Horizontal accelerometer bias and pitch are
separable only when θ changes (in steady flight δθ = b_ax / g: 2 mrad for 2 mg).

Height reference: the barometer, as PX4's EKF2 with EKF2_HGT_REF = baro. GPS altitude
(σ 3.2 m for an M8N) corrects the baro bias only slowly (INS_BARO_B_SD0 = 5 cm, walk
1 mm/√s): with 0.5 m the estimate followed the GPS noise and ĥ wandered 0.10 m in the
paper flight, 0.036 m with 5 cm (measured).

What is not fused: the magnetometer (the heading is the GPS course; pitch from it would
need the field model the simulator uses), the differential pressure (the law flies the
nominal airspeed), the GPS horizontal position (nothing longitudinal depends on it).

Output, the :mod:`autopilot.estimator` measurement [h, v_n, v_e, v_d, θ, q, f_x, f_z]:
the filter's h and v (v_h split along the GPS course), θ, the bias-corrected gyro (through
a first-order low-pass at ``INS_Q_LPF``, default none) and the bias-corrected specific
force through a first-order low-pass at ``INS_F_LPF`` = 94 rad/s. The law differentiates
its estimates through the FTCD chain (Eqs. (16), (23), (29)), so unfiltered the
accelerometer's 400 µg/√Hz reaches the elevator through the estimator's μ̇ path: 1016°
of travel over the paper flight (34° from HIL_STATE; accelerometer noise alone 1003°;
INS_Q_LPF does not help, 100 rad/s: 1012°, the gyro's noise reaches the law through
θ̂ = ∫ q). The cutoff is derived, not tuned (:mod:`autopilot.noise_budget`): the noise
carried through the linearised estimator and law predicts the TV (1228° unfiltered at
1 kHz, 406° at 250 Hz; flown 1003°, 405°), and 94 rad/s is the highest cutoff that leaves
2/3 of the paper's 300° to the noise; with the estimator's 200 rad/s pair it lags
28.1° at the μ loop's 24 rad/s crossover (27.4° held all 64 corners, 43.9° lost 40).
Flown: TV 242°, max |e| and after 20 s unchanged (docs/results.md). State mode never runs
the INS, so HIL_STATE flights are untouched.

Initial alignment (first IMU sample): h from the barometer, θ = atan2(f_x, −f_z) (the
specific force taken as gravity: an error of a_n / g under a normal acceleration a_n),
level flight at the nominal airspeed, biases 0, with the ``*_SD0`` uncertainties; the
velocity is reset to the first GPS fix (joining a climb: otherwise the initial velocity error
is absorbed into the weakly observable pitch / accelerometer-bias combination, measured:
5 mrad of pitch after 60 s at μ = 0.2 rad).

State array: [x (8), P (8×8 row-major), q filtered, course ψ, f_x, f_z, samples,
initialised, velocity aligned, corrections [h, v_h, v_d], ring (RING × 3)].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from sitl.link.hil import (
    GPS_ALT_M,
    GPS_EPV_M,
    GPS_FIX,
    GPS_FIX_3D,
    GPS_VD,
    GPS_VE,
    GPS_VN,
    IMU_ALT_M,
    IMU_AX,
    IMU_AZ,
    IMU_FIELDS,
    IMU_GY,
    M_FX,
    M_FZ,
    M_H,
    M_PITCH,
    M_Q,
    M_VD,
    M_VE,
    M_VN,
    N_MEAS,
    UPDATED_BARO,
)
from sitl.parameters import ParamBlock, param

# Filter state.
X_H, X_VH, X_VD, X_TH, X_BQ, X_BAX, X_BAZ, X_BB = range(8)
N_X = 8
S_P = N_X                     # covariance, row-major
S_QF = S_P + N_X * N_X        # low-passed corrected gyro [rad/s]
S_PSI = S_QF + 1              # course [rad]
S_FX = S_PSI + 1              # corrected specific force [m/s²]
S_FZ = S_FX + 1
S_K = S_FZ + 1                # IMU samples propagated
S_INIT = S_K + 1
S_VEL_ALIGNED = S_INIT + 1    # velocity reset to the first fix
S_CORR = S_VEL_ALIGNED + 1    # sum of the corrections to [h, v_h, v_d] so far
S_RING = S_CORR + 3
#: Samples of [h, v_h, v_d] kept for delayed GPS fixes (0.256 s at 1 kHz).
RING = 256
R_H, R_VH, R_VD = range(3)
N_STATE = S_RING + 3 * RING


@dataclass(frozen=True)
class INSParams(ParamBlock):
    """Sensor figures the filter believes and its initial uncertainties. Defaults: the
    classes :mod:`sitl.sensors` simulates (InvenSense MPU-6000: 0.005 °/s/√Hz, 400 µg/√Hz;
    MS5611 at OSR 4096: 10 cm, 10 ms conversion; u-blox NEO-M8N: 10 Hz, 0.1 s latency,
    0.05-0.1 m/s), with turn-on biases taken 3-6 times their residual after calibration."""

    gyro_noise: float = param(1.5e-4, 1e-7, 1.0, "rad/s/sqrt(Hz)", "gyro noise density", "INS_GYR_NSD")
    accel_noise: float = param(4e-3, 1e-6, 10.0, "m/s^2/sqrt(Hz)", "accelerometer noise density", "INS_ACC_NSD")
    gyro_bias_walk: float = param(1e-5, 1e-9, 1.0, "rad/s^2/sqrt(Hz)", "gyro bias random walk", "INS_GYR_BRW")
    accel_bias_walk: float = param(1e-4, 1e-9, 1.0, "m/s^3/sqrt(Hz)", "accel bias random walk", "INS_ACC_BRW")
    gyro_bias_sd0: float = param(0.005, 1e-6, 1.0, "rad/s", "initial gyro bias uncertainty", "INS_GYR_B_SD0")
    accel_bias_sd0: float = param(0.05, 1e-6, 10.0, "m/s^2", "initial accel bias uncertainty", "INS_ACC_B_SD0")
    theta_sd0: float = param(0.1, 1e-4, 1.0, "rad", "initial pitch uncertainty", "INS_TH_SD0")
    vel_sd0: float = param(2.0, 1e-3, 50.0, "m/s", "initial velocity uncertainty", "INS_VEL_SD0")
    baro_noise: float = param(0.1, 1e-4, 10.0, "m", "barometric altitude noise (per sample)", "INS_BARO_NSE")
    baro_tau_s: float = param(0.01, 0.0, 1.0, "s", "barometer lag compensated", "INS_BARO_TAU")
    baro_bias_sd0: float = param(0.05, 1e-4, 100.0, "m", "initial baro bias uncertainty", "INS_BARO_B_SD0")
    baro_bias_walk: float = param(1e-3, 1e-9, 1.0, "m/sqrt(s)", "baro bias random walk", "INS_BARO_BRW")
    gps_alt_noise: float = param(1.5, 0.01, 100.0, "m", "GPS altitude noise (floor of epv)", "INS_GPS_ALT_NSE")
    gps_vel_noise: float = param(0.1, 1e-3, 10.0, "m/s", "GPS velocity noise", "INS_GPS_VEL_NSE")
    gps_delay_s: float = param(0.1, 0.0, 0.25, "s", "GPS fix age at arrival", "INS_GPS_DELAY")
    q_lpf_rad_s: float = param(0.0, 0.0, 1e4, "rad/s", "pitch-rate output low-pass (0: none)", "INS_Q_LPF")
    f_lpf_rad_s: float = param(94.0, 0.0, 1e4, "rad/s", "specific-force low-pass (0: none; noise_budget)", "INS_F_LPF")


(P_GYR_NSD, P_ACC_NSD, P_GYR_BRW, P_ACC_BRW, P_GYR_B_SD0, P_ACC_B_SD0, P_TH_SD0, P_VEL_SD0,
 P_BARO_NSE, P_BARO_TAU, P_BARO_B_SD0, P_BARO_BRW, P_GPS_ALT_NSE, P_GPS_VEL_NSE, P_GPS_DELAY,
 P_Q_LPF, P_F_LPF) = range(17)
N_PARAMS = 17


@njit(cache=True, error_model="numpy")
def _initialise(p: np.ndarray, imu: np.ndarray, v_m_s: float) -> np.ndarray:
    """State at the first IMU sample (module docstring: initial alignment)."""
    s = np.zeros(N_STATE)
    fx, fz = imu[IMU_AX], imu[IMU_AZ]
    theta = math.atan2(fx, -fz)
    s[X_H] = imu[IMU_ALT_M]
    s[X_VH] = v_m_s
    s[X_TH] = theta
    sd = (p[P_BARO_NSE], p[P_VEL_SD0], p[P_VEL_SD0], p[P_TH_SD0], p[P_GYR_B_SD0], p[P_ACC_B_SD0],
          p[P_ACC_B_SD0], p[P_BARO_B_SD0])
    for i in range(N_X):
        s[S_P + i * N_X + i] = sd[i] * sd[i]
    s[S_QF] = imu[IMU_GY]
    s[S_FX] = fx
    s[S_FZ] = fz
    for j in range(RING):
        s[S_RING + 3 * j + R_H] = s[X_H]
        s[S_RING + 3 * j + R_VH] = s[X_VH]
    s[S_INIT] = 1.0
    return s


@njit(cache=True, error_model="numpy")
def _scalar_update(s: np.ndarray, hrow: np.ndarray, innovation: float, r: float) -> np.ndarray:
    """Kalman update of x and P in ``s`` (in place) by one scalar measurement with row
    ``hrow`` (length N_X), innovation z − H x and variance r; returns the correction K y."""
    pm = s[S_P:S_P + N_X * N_X].reshape((N_X, N_X))
    ph = pm @ hrow
    sv = hrow @ ph + r
    k = ph / sv
    dx = k * innovation
    for i in range(N_X):
        s[i] += dx[i]
    pm -= np.outer(k, ph)
    pm[:, :] = 0.5 * (pm + pm.T)
    return dx


@njit(cache=True, error_model="numpy")
def ins_imu(p: np.ndarray, s: np.ndarray, imu: np.ndarray, g: float, v_m_s: float,
            period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(new state, measurement [h, v_n, v_e, v_d, θ, q, f_x, f_z]) after one HIL_SENSOR
    sample ``imu`` (IMU_* layout, SI, body FRD) held over ``period_s`` [s]; ``g`` [m/s²]
    gravity, ``v_m_s`` the airspeed assumed at alignment."""
    if s[S_INIT] == 0.0:
        out = _initialise(p, imu, v_m_s)
    else:
        out = s.copy()
        T = period_s
        th = s[X_TH]
        c, sn = math.cos(th), math.sin(th)
        fx = imu[IMU_AX] - s[X_BAX]
        fz = imu[IMU_AZ] - s[X_BAZ]
        a_h = fx * c + fz * sn
        a_d = -fx * sn + fz * c + g
        vd0 = s[X_VD]
        out[X_TH] = th + T * (imu[IMU_GY] - s[X_BQ])
        out[X_VH] = s[X_VH] + T * a_h
        out[X_VD] = vd0 + T * a_d
        out[X_H] = s[X_H] - 0.5 * T * (vd0 + out[X_VD])
        if p[P_F_LPF] > 0.0:
            af = 1.0 - math.exp(-p[P_F_LPF] * T)
            out[S_FX] = s[S_FX] + af * (fx - s[S_FX])
            out[S_FZ] = s[S_FZ] + af * (fz - s[S_FZ])
        else:
            out[S_FX] = fx
            out[S_FZ] = fz
        # covariance: Φ = I + F T
        f = np.zeros((N_X, N_X))
        f[X_H, X_VD] = -1.0
        f[X_VH, X_TH] = a_d - g
        f[X_VH, X_BAX] = -c
        f[X_VH, X_BAZ] = -sn
        f[X_VD, X_TH] = -a_h
        f[X_VD, X_BAX] = sn
        f[X_VD, X_BAZ] = -c
        f[X_TH, X_BQ] = -1.0
        phi = np.eye(N_X) + T * f
        pm = s[S_P:S_P + N_X * N_X].reshape((N_X, N_X))
        pn = phi @ pm @ phi.T
        qa = p[P_ACC_NSD] ** 2 * T
        pn[X_VH, X_VH] += qa
        pn[X_VD, X_VD] += qa
        pn[X_TH, X_TH] += p[P_GYR_NSD] ** 2 * T
        pn[X_BQ, X_BQ] += p[P_GYR_BRW] ** 2 * T
        pn[X_BAX, X_BAX] += p[P_ACC_BRW] ** 2 * T
        pn[X_BAZ, X_BAZ] += p[P_ACC_BRW] ** 2 * T
        pn[X_BB, X_BB] += p[P_BARO_BRW] ** 2 * T
        out[S_P:S_P + N_X * N_X] = pn.ravel()
        # barometer, lag compensated
        hrow = np.zeros(N_X)
        hrow[X_H] = 1.0
        hrow[X_BB] = 1.0
        if int(imu[IMU_FIELDS]) & UPDATED_BARO:
            z = imu[IMU_ALT_M] - p[P_BARO_TAU] * out[X_VD]
            dx = _scalar_update(out, hrow, z - out[X_H] - out[X_BB], p[P_BARO_NSE] ** 2)
            _book_correction(out, dx)
        out[S_K] = s[S_K] + 1.0
    q = imu[IMU_GY] - out[X_BQ]
    if p[P_Q_LPF] > 0.0 and s[S_INIT] != 0.0:
        a = 1.0 - math.exp(-p[P_Q_LPF] * period_s)
        out[S_QF] = s[S_QF] + a * (q - s[S_QF])
    else:
        out[S_QF] = q
    j = S_RING + 3 * (int(out[S_K]) % RING)
    out[j + R_H] = out[X_H] - out[S_CORR + R_H]
    out[j + R_VH] = out[X_VH] - out[S_CORR + R_VH]
    out[j + R_VD] = out[X_VD] - out[S_CORR + R_VD]
    return out, measurement(out)


@njit(cache=True, error_model="numpy")
def _book_correction(s: np.ndarray, dx: np.ndarray) -> None:
    """Add correction ``dx`` of [h, v_h, v_d] to the running sum (in place): the ring keeps
    each sample minus the sum at that time, so ring + sum now is the past as the current
    estimate sees it, corrected as the present was (:func:`delayed`)."""
    s[S_CORR + R_H] += dx[X_H]
    s[S_CORR + R_VH] += dx[X_VH]
    s[S_CORR + R_VD] += dx[X_VD]


@njit(cache=True, error_model="numpy")
def delayed(s: np.ndarray, back: int) -> np.ndarray:
    """[h, v_h, v_d] ``back`` samples ago (≤ RING − 1), with every correction made since."""
    j = S_RING + 3 * ((int(s[S_K]) - back) % RING)
    out = np.empty(3)
    for i in range(3):
        out[i] = s[j + i] + s[S_CORR + i]
    return out


@njit(cache=True, error_model="numpy")
def measurement(s: np.ndarray) -> np.ndarray:
    """The estimator's measurement vector [h, v_n, v_e, v_d, θ, q, f_x, f_z] of INS state ``s``."""
    m = np.empty(N_MEAS)
    m[M_H] = s[X_H]
    m[M_VN] = s[X_VH] * math.cos(s[S_PSI])
    m[M_VE] = s[X_VH] * math.sin(s[S_PSI])
    m[M_VD] = s[X_VD]
    m[M_PITCH] = s[X_TH]
    m[M_Q] = s[S_QF]
    m[M_FX] = s[S_FX]
    m[M_FZ] = s[S_FZ]
    return m


@njit(cache=True, error_model="numpy")
def ins_gps(p: np.ndarray, s: np.ndarray, gps: np.ndarray, period_s: float) -> np.ndarray:
    """State after one HIL_GPS fix ``gps`` (GPS_* layout, SI) arriving now, taken as
    measured ``INS_GPS_DELAY`` earlier (rounded to samples of ``period_s``). No fix, or
    no IMU sample yet: unchanged."""
    if s[S_INIT] == 0.0 or gps[GPS_FIX] < GPS_FIX_3D:
        return s
    out = s.copy()
    back = min(int(round(p[P_GPS_DELAY] / period_s)), RING - 1, int(s[S_K]))
    past = delayed(s, back)
    vn, ve = gps[GPS_VN], gps[GPS_VE]
    vh = math.sqrt(vn * vn + ve * ve)
    if vh > 1.0:
        out[S_PSI] = math.atan2(ve, vn)
    r_v = p[P_GPS_VEL_NSE] ** 2
    dx = np.zeros(N_X)
    if s[S_VEL_ALIGNED] == 0.0:
        # first fix: velocity reset to it, carried over the delay by the inertial change
        dx[X_VH] = vh - past[R_VH]
        dx[X_VD] = gps[GPS_VD] - past[R_VD]
        out[X_VH] += dx[X_VH]
        out[X_VD] += dx[X_VD]
        pm = out[S_P:S_P + N_X * N_X].reshape((N_X, N_X))
        for i in (X_VH, X_VD):
            pm[i, :] = 0.0
            pm[:, i] = 0.0
            pm[i, i] = r_v
        out[S_VEL_ALIGNED] = 1.0
    hrow = np.zeros(N_X)
    hrow[X_H] = 1.0
    r_alt = max(gps[GPS_EPV_M], p[P_GPS_ALT_NSE])
    dx += _scalar_update(out, hrow, gps[GPS_ALT_M] - (past[R_H] + dx[X_H]), r_alt * r_alt)
    hrow[X_H] = 0.0
    hrow[X_VH] = 1.0
    dx += _scalar_update(out, hrow, vh - (past[R_VH] + dx[X_VH]), r_v)
    hrow[X_VH] = 0.0
    hrow[X_VD] = 1.0
    dx += _scalar_update(out, hrow, gps[GPS_VD] - (past[R_VD] + dx[X_VD]), r_v)
    _book_correction(out, dx)
    return out
