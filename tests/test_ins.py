"""The INS (autopilot/ins.py) on known trajectories: exact kinematics turned into sensor
samples (IMU every period, barometer, delayed 10 Hz GPS) with seeded noise and biases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot import ins, noise_budget
from sitl.aircraft import V_TRIM_M_S
from sitl.link import hil
from sitl.link.hil import M_FX, M_FZ, M_H, M_PITCH, M_Q, M_VD, M_VE, M_VN

G = 9.8
V = V_TRIM_M_S
T = 1e-3


def trajectory(duration_s: float, mu_of_t, theta_of_t, h0: float = 350.0, sub: int = 10):
    """Exact kinematics at t_k = k T: (t, h, μ, θ, q, f_x, f_z) for wings-level flight at
    constant airspeed V with path angle μ(t) and pitch θ(t) (derivatives by central
    differences on a fine grid, h by the trapezoid on it)."""
    n = int(round(duration_s / T))
    tf = np.arange(n * sub + 1) * (T / sub)
    mu = mu_of_t(tf)
    th = theta_of_t(tf)
    dh = V * np.sin(mu)
    h = h0 + np.concatenate(([0.0], np.cumsum(0.5 * (dh[1:] + dh[:-1]) * (T / sub))))
    eps = 1e-6
    mu_dot = (mu_of_t(tf + eps) - mu_of_t(tf - eps)) / (2 * eps)
    q = (theta_of_t(tf + eps) - theta_of_t(tf - eps)) / (2 * eps)
    alpha = th - mu
    fx = V * mu_dot * np.sin(alpha) + G * np.sin(th)      # sitl.aircraft.specific_force_body
    fz = -V * mu_dot * np.cos(alpha) - G * np.cos(th)
    k = slice(0, n * sub, sub)
    return tf[k], h[k], mu[k], th[k], q[k], fx[k], fz[k]


def sensors(traj, seed: int = 0, gyro_sd: float = 0.0, accel_sd: float = 0.0, baro_sd: float = 0.0,
            gyro_bias: float = 0.0, accel_bias=(0.0, 0.0), baro_bias: float = 0.0,
            gps_alt_sd: float = 0.0, gps_vel_sd: float = 0.0, gps_period_s: float = 0.1,
            gps_delay_s: float = 0.1, heading_rad: float = 0.3):
    """(IMU rows [n, IMU_FIELDS], {arrival sample: GPS row}) for a trajectory: white noise
    of the given per-sample standard deviations, constant biases, GPS sampled every
    ``gps_period_s`` and arriving ``gps_delay_s`` later (before that sample's IMU)."""
    t, h, mu, th, q, fx, fz = traj
    n = t.size
    rng = np.random.default_rng(seed)
    imu = np.zeros((n, hil.N_IMU))
    imu[:, hil.IMU_FIELDS] = hil.UPDATED_ALL
    imu[:, hil.IMU_AX] = fx + accel_bias[0] + accel_sd * rng.standard_normal(n)
    imu[:, hil.IMU_AZ] = fz + accel_bias[1] + accel_sd * rng.standard_normal(n)
    imu[:, hil.IMU_GY] = q + gyro_bias + gyro_sd * rng.standard_normal(n)
    imu[:, hil.IMU_ALT_M] = h + baro_bias + baro_sd * rng.standard_normal(n)
    every = int(round(gps_period_s / T))
    delay = int(round(gps_delay_s / T))
    gps = {}
    for k in range(0, n, every):
        g = np.zeros(hil.N_GPS)
        vh = V * math.cos(mu[k])
        g[hil.GPS_ALT_M] = h[k] + gps_alt_sd * rng.standard_normal()
        g[hil.GPS_VN] = vh * math.cos(heading_rad) + gps_vel_sd * rng.standard_normal()
        g[hil.GPS_VE] = vh * math.sin(heading_rad) + gps_vel_sd * rng.standard_normal()
        g[hil.GPS_VD] = -V * math.sin(mu[k]) + gps_vel_sd * rng.standard_normal()
        g[hil.GPS_EPV_M] = 0.0
        g[hil.GPS_FIX] = 3
        g[hil.GPS_SATS] = 12
        if k + delay < n:
            gps[k + delay] = g
    return imu, gps


#: The fixture's barometer has no lag unless a test adds one; noiseless, the INS needs no
#: specific-force low-pass (autopilot.noise_budget.derived_f_lpf of zero noise is 0).
NO_LAG = ins.INSParams(baro_tau_s=0.0, f_lpf_rad_s=0.0)


def run(imu, gps, p: ins.INSParams = NO_LAG):
    """Fly the INS over the samples: measurement rows [n, 8] and the states."""
    pa = p.to_array()
    s = np.zeros(ins.N_STATE)
    ms = np.zeros((imu.shape[0], 8))
    states = np.zeros((imu.shape[0], ins.N_X))
    for k in range(imu.shape[0]):
        if k in gps:
            s = ins.ins_gps(pa, s, gps[k], T)
        s, m = ins.ins_imu(pa, s, imu[k], G, V, T)
        ms[k] = m
        states[k] = s[:ins.N_X]
    return ms, states


def level(t):
    return np.zeros_like(t)


def alpha0(t):
    return np.full_like(t, 0.06)


def test_zero_noise_level_flight_estimates_the_truth():
    traj = sensors_traj = trajectory(10.0, level, alpha0)
    ms, _ = run(*sensors(sensors_traj))
    t, h, mu, th, q, fx, fz = traj
    assert np.max(np.abs(ms[:, M_H] - h)) < 1e-6
    assert np.max(np.abs(ms[:, M_PITCH] - th)) < 1e-9
    assert np.max(np.abs(ms[:, M_Q] - q)) < 1e-9
    assert np.max(np.abs(ms[:, M_VD])) < 1e-6
    vh = np.hypot(ms[:, M_VN], ms[:, M_VE])
    assert np.max(np.abs(vh - V)) < 1e-6
    assert np.max(np.abs(ms[:, M_FX] - fx)) < 1e-9 and np.max(np.abs(ms[:, M_FZ] - fz)) < 1e-9
    # the course comes from the first fix
    assert math.atan2(ms[-1, M_VE], ms[-1, M_VN]) == pytest.approx(0.3, abs=1e-9)


def test_constant_climb_zero_noise():
    """μ = 0.2 rad from the start: aligned level at the nominal speed, the filter must
    find the climb from the barometer and GPS; after 3 s it is exact to mm and mrad."""
    mu1 = 0.2
    traj = trajectory(10.0, lambda t: np.full_like(t, mu1), lambda t: np.full_like(t, mu1 + 0.06))
    ms, _ = run(*sensors(traj))
    t, h, mu, th, q, *_ = traj
    after = t > 3.0
    mu_est = np.arctan2(-ms[:, M_VD], np.hypot(ms[:, M_VN], ms[:, M_VE]))
    assert np.max(np.abs(mu_est[after] - mu[after])) < 2e-3
    assert np.max(np.abs(ms[after, M_H] - h[after])) < 0.01
    assert np.max(np.abs(ms[after, M_PITCH] - th[after])) < 2e-3


def smoothstep(t, t0, t1):
    x = np.clip((t - t0) / (t1 - t0), 0.0, 1.0)
    return x * x * (3 - 2 * x)


def test_pitch_step_tracked_by_the_gyro():
    """θ steps by 0.1 rad over 0.5 s at constant μ: the estimate follows within 1 mrad
    (zero noise, the gyro integrated)."""
    traj = trajectory(6.0, level, lambda t: 0.06 + 0.1 * smoothstep(t, 2.0, 2.5))
    ms, _ = run(*sensors(traj))
    th = traj[3]
    assert np.max(np.abs(ms[:, M_PITCH] - th)) < 1e-3
    assert np.max(np.abs(ms[:, M_Q] - traj[4])) < 1e-4


def test_gyro_bias_converges():
    """A 0.005 rad/s (0.29 °/s, 6 times the MPU-6000's residual after calibration) gyro
    bias with MPU-class noise: b̂_q within 0.5 mrad/s of it after 20 s, pitch within 3 mrad;
    a climb manoeuvre makes it observable."""
    bias = 0.005
    traj = trajectory(30.0, lambda t: 0.15 * smoothstep(t, 5.0, 8.0) - 0.15 * smoothstep(t, 15.0, 18.0),
                      lambda t: 0.06 + 0.15 * smoothstep(t, 5.0, 8.0) - 0.15 * smoothstep(t, 15.0, 18.0))
    p = NO_LAG
    fs = 1.0 / T
    imu, gps = sensors(traj, seed=1, gyro_bias=bias, gyro_sd=p.gyro_noise * math.sqrt(fs),
                       accel_sd=p.accel_noise * math.sqrt(fs), baro_sd=0.1, gps_alt_sd=1.5, gps_vel_sd=0.1)
    ms, states = run(imu, gps, p)
    t = traj[0]
    after = t > 20.0
    assert np.max(np.abs(states[after, ins.X_BQ] - bias)) < 5e-4
    assert np.max(np.abs(ms[after, M_PITCH] - traj[3][after])) < 3e-3
    # before it converged, it had not (the test can fail): at 1 s the bias is still unknown
    assert abs(states[int(1.0 / T), ins.X_BQ] - bias) > 2e-3


def test_gps_latency_compensated_after_climb_rate_step():
    """A climb-rate step (μ 0 → 0.2 rad in 1 s, 10 cm baro noise): with the fixes 0.1 s
    old, fused against the delayed state, ĥ stays within 5 cm and the ground speed (GPS
    alone observes it) within 4 cm/s; taking the fixes as current lags (9 cm/s, measured)."""
    traj = trajectory(8.0, lambda t: 0.2 * smoothstep(t, 3.0, 4.0), lambda t: 0.06 + 0.2 * smoothstep(t, 3.0, 4.0))
    imu, gps = sensors(traj, seed=2, baro_sd=0.1)
    vh = V * np.cos(traj[2])
    win = traj[0] > 2.0

    def errors(p):
        ms, _ = run(imu, gps, p)
        return (np.max(np.abs(ms[win, M_H] - traj[1][win])),
                np.max(np.abs(np.hypot(ms[win, M_VN], ms[win, M_VE]) - vh[win])))

    e_h, e_vh = errors(NO_LAG)
    assert e_h < 0.05 and e_vh < 0.04
    _, e_vh_lag = errors(NO_LAG.replace(gps_delay_s=0.0))
    assert e_vh_lag > 0.06


def test_baro_lag_compensated():
    """A 50 ms first-order baro lag in a 4.4 m/s climb: compensated, ĥ within 5 cm."""
    traj = trajectory(10.0, lambda t: 0.2 * smoothstep(t, 2.0, 3.0), lambda t: 0.06 + 0.2 * smoothstep(t, 2.0, 3.0))
    imu, gps = sensors(traj)
    tau = 0.05
    a = 1.0 - math.exp(-T / tau)
    lagged = imu[:, hil.IMU_ALT_M].copy()
    for k in range(1, lagged.size):
        lagged[k] = lagged[k - 1] + a * (imu[k, hil.IMU_ALT_M] - lagged[k - 1])
    imu[:, hil.IMU_ALT_M] = lagged
    h = traj[1]
    ms, _ = run(imu, gps, ins.INSParams(baro_tau_s=tau))
    ms_raw, _ = run(imu, gps)
    win = traj[0] > 4.0
    assert np.max(np.abs(ms[win, M_H] - h[win])) < 0.05
    assert np.max(np.abs(ms_raw[win, M_H] - h[win])) > 0.1


# ----------------------------------------------------------------------------- the paper flight

def paper_flight(quiet: bool = False, params=None):
    import dataclasses

    from sitl import scenario
    from sitl.flight import in_process

    sc = scenario.load()
    if quiet:
        sc = dataclasses.replace(sc, sensors=sc.sensors.noiseless())
    return in_process.fly(sc, params, protocol="sensors").metrics


def test_paper_flight_from_sensors_with_default_noise_is_in_the_band():
    """Section 5 flown from MPU-6000 / MS5611 / NEO-M8N-class sensors (sitl.sensors
    defaults), in process, lockstep at 1 kHz: the paper's band, and an elevator travel
    within the paper's 300° (1016° without the INS's specific-force low-pass)."""
    m = paper_flight()
    assert not m["diverged"]
    assert m["max_abs_error_m"] < 0.5 and m["max_abs_error_after_20s_m"] < 0.2
    # the derived INS_F_LPF keeps the elevator within the paper's own travel (issue 21 item 4)
    assert m["elevator_total_variation_deg"] <= noise_budget.PAPER_TV_DEG
    assert m["est_h_rms_error_after_2s_m"] < 0.1 and m["est_theta_rms_error_after_2s_rad"] < 0.01


def test_paper_flight_from_noiseless_sensors_estimates_the_truth():
    """All noise, biases and the baro lag zero (the INS told so): the estimates the law flew
    on equal the truth within 5 mm, 0.5 mrad, 1 mrad and 1 mrad/s after 2 s, and the flight
    is within 2 cm of the truth-fed one (state mode: max |e| 0.015 m, 0.0026 m after 20 s)."""
    from autopilot.controller import ControllerParams

    m = paper_flight(quiet=True, params=ControllerParams(ins=NO_LAG))
    assert m["est_h_max_abs_error_after_2s_m"] < 5e-3
    assert m["est_mu_max_abs_error_after_2s_rad"] < 5e-4
    assert m["est_theta_max_abs_error_after_2s_rad"] < 1e-3
    assert m["est_q_max_abs_error_after_2s_rad_s"] < 1e-3
    assert m["max_abs_error_m"] < 0.035 and m["max_abs_error_after_20s_m"] < 0.01


# ----------------------------------------------------------------------------- the derived filter

def test_default_specific_force_low_pass_is_the_derived_one():
    """INS_F_LPF's default is autopilot.noise_budget's cutoff for the simulated sensors at the
    default 1 kHz (change the noise figures, the law or the estimator and this says so)."""
    assert ins.INSParams().f_lpf_rad_s == pytest.approx(noise_budget.derived_f_lpf(), abs=1.0)
    from sitl.sensors import ImuParams

    nd = ImuParams().accel_noise_density_m_s2_sqrt_hz   # the simulated sensor is the designed-for one
    assert noise_budget.ACCEL_NOISE_M_S2_SQRT_HZ == pytest.approx(nd, rel=1e-6)


def test_noise_budget_prediction_behaves():
    """The predicted TV is linear in the noise density, falls as the cutoff falls while the
    lag grows; no noise needs no filter; a slower rate passes less noise (needs less filter)."""
    tv = noise_budget.elevator_tv_deg
    assert tv(100.0, accel_noise=2e-3) == pytest.approx(0.5 * tv(100.0, accel_noise=4e-3), rel=1e-9)
    assert tv(0.0) > tv(300.0) > tv(100.0) > tv(50.0)
    assert noise_budget.lag_deg(50.0) > noise_budget.lag_deg(100.0) > noise_budget.lag_deg(0.0)
    assert noise_budget.derived_f_lpf(accel_noise=0.0) == 0.0
    assert noise_budget.derived_f_lpf(250.0) > noise_budget.derived_f_lpf(1000.0)
    budget = noise_budget.NOISE_SHARE * noise_budget.PAPER_TV_DEG
    assert tv(noise_budget.derived_f_lpf()) == pytest.approx(budget, rel=0.02)
