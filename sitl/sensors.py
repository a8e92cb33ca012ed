"""Sensor models of the plant simulator for sensor-level HIL (issue 13): sans-IO, seeded.

What a flight controller in HIL reads instead of a perfect state: an IMU, a barometer, a
magnetometer, an airspeed sensor (one HIL_SENSOR per simulation step: the IMU new in every
one, the others at their own rates, ``fields_updated`` marking what is new, the last value
held between: :class:`SensorSuite`, issue 21 item 3) and a GPS (one HIL_GPS at its own rate,
late by its latency). Default rates (docs/sensors.md): barometer 50 Hz (MS5611 at OSR 4096,
two 9.04 ms conversions per sample), magnetometer 75 Hz (HMC5883L's fastest continuous
rate), airspeed 100 Hz (PX4's MS4525DO driver, every 10 ms), GPS 10 Hz. Each model is a pure function of its
parameters, its state, the true state and a row of standard normal draws; the draws come
from numpy Generators seeded by :attr:`SensorParams.seed` (one stream for the turn-on
biases, one for the per-step sensors, one for the GPS, so changing the GPS rate does not
change the IMU's noise), so a flight is deterministic given the seed.

Frames. Body axes FRD (x forward, y right, z down), as MAVLink's HIL_SENSOR; NED for the
GPS velocity. The longitudinal plant is wings level, straight, along ``Geodesy.heading``:
roll φ = 0, yaw ψ = heading, body y specific force 0, p = r = 0.

Defaults, by named sensor class (the figure used, and where from):
    IMU: InvenSense MPU-6000 (datasheet PS-MPU-6000A-00 rev. 3.4): gyro rate noise
        spectral density 0.005 °/s/√Hz, accelerometer noise power spectral density
        400 µg/√Hz. The datasheet gives no in-run bias figures; bias instability from Allan
        analyses of this class (~10 °/h gyro, ~0.1 mg accelerometer over 100 s) sets the bias
        random walk, and a residual turn-on bias after calibration (our choice: 0.05 °/s,
        2 mg, 1 σ) is drawn once per flight.
    Barometer: TE MS5611-01BA03: RMS resolution 0.012 mbar = 1.2 Pa at OSR 4096 (≈ 10 cm),
        first-order lag τ = 10 ms (one OSR-4096 conversion takes 9.04 ms).
    Magnetometer: Honeywell HMC5883L: noise floor 2 mG (1 σ); the field is WMM2025 at the
        default start (47.397742° N, 8.545594° E, 488 m, epoch 2026.96): N 0.21526, E 0.01379,
        D 0.43336 gauss (computed once with pygeomag's WMM2025 and kept here as constants; a
        scenario starting elsewhere overrides them).
    GPS: u-blox NEO-M8N: 10 Hz, horizontal accuracy 2.5 m CEP → σ = 2.5 / 1.1774 = 2.12 m
        per axis, vertical 1.5 × that (VDOP/HDOP ≈ 1.5), velocity 0.05 m/s (datasheet)
        horizontal and 0.1 m/s vertical, latency 0.1 s, 3D fix, 12 satellites.
    Airspeed: TE MS4525DO (±1 psi): σ = 1 Pa (≈ its 14-bit count over the range).

White noise. A noise density N [unit/√Hz] sampled at rate f gives σ = N √f per sample
(the convention of Kalibr and PX4's Gazebo IMU plugin). Bias random walk: b(t + Δt) =
b(t) + σ_rw √Δt z, so Var b(t) − b(0) = σ_rw² t.

Atmosphere: ISA troposphere, p = p0 (1 − L h / T0)^(g0 / (R L)), T = T0 − L h, ρ = p / (R T),
h the plant's altitude [m] taken as geopotential altitude; pressure altitude is the inverse
of the same formula applied to the measured pressure. The plant's aerodynamics use its own
constant ρ (the paper's); the pitot sees ISA air.

Zero noise (:meth:`SensorParams.noiseless`: every noise, bias and the barometer lag zero,
the GPS latency kept) makes every reading an exact function of the true state: gyro y = q,
accelerometer = the plant's specific force, pressure altitude = h to float precision, GPS
velocity = the true velocity ``latency`` ago.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from sitl import geodesy
from sitl.aircraft import DEG, MU, THETA, TRACK, Q
from sitl.history import N_SENSOR_COLUMNS, SENSOR_COLUMNS
from sitl.link import hil
from sitl.parameters import ParamBlock, ParameterError, param

G0_M_S2 = hil.G0_M_S2


@njit(cache=True, error_model="numpy")
def state_to_wire(t_us: int, x: np.ndarray, track_m: float, v_m_s: float, fx: float, fz: float,
                  geo: np.ndarray):
    """Plant state → HIL_STATE field values (wire units, already quantised), in field order:
    the state a HIL_STATE carries (wings level, along the track's heading), converted by the
    link's one SI → wire conversion (:func:`sitl.link.units.state_fields`)."""
    hdg = geo[2]
    vn, ve, vd = geodesy.velocity_ned(v_m_s, x[MU], hdg)
    lat, lon = geodesy.lat_lon_deg(track_m * math.cos(hdg), track_m * math.sin(hdg), geo)
    return hil.state_fields(t_us, 0.0, x[THETA], hdg, 0.0, x[Q], 0.0, lat, lon, x[0], vn, ve, vd, fx, 0.0, fz)

# ISA (ICAO standard atmosphere), troposphere.
ISA_P0_PA = 101325.0           # sea-level pressure
ISA_T0_K = 288.15              # sea-level temperature
ISA_LAPSE_K_M = 0.0065         # temperature lapse rate
ISA_R_J_KG_K = 287.05287       # specific gas constant of dry air
ISA_EXPONENT = G0_M_S2 / (ISA_R_J_KG_K * ISA_LAPSE_K_M)   # ≈ 5.25588
KELVIN_0C = 273.15

#: Bounds of the barometer's, magnetometer's and airspeed sensor's sample rates [Hz]: at
#: least 10 Hz, so a healthy sensor is never silent for the 0.2 s after which the INS's
#: health monitor calls it off (autopilot.sensor_health.TIMEOUT_S). Above the step rate a
#: sensor is new every step (one HIL_SENSOR a step: :func:`capped_rates`).
MIN_RATE_HZ = 10.0
MAX_RATE_HZ = 100_000.0

#: CEP = σ √(2 ln 2) for a circular normal error: σ per axis of a CEP figure.
CEP_TO_SIGMA = 1.0 / math.sqrt(2.0 * math.log(2.0))


@dataclass(frozen=True)
class ImuParams(ParamBlock):
    """Accelerometer and gyro (InvenSense MPU-6000 class; module docstring), body FRD."""

    gyro_noise_density_rad_s_sqrt_hz: float = param(
        0.005 * DEG, 0.0, 0.01, "rad/s/√Hz", "gyro white noise density", "SNS_GYR_ND")
    gyro_bias_sigma_rad_s: float = param(
        0.05 * DEG, 0.0, 0.5, "rad/s", "gyro turn-on bias, 1 σ per axis", "SNS_GYR_B0")
    gyro_bias_walk_rad_s_sqrt_s: float = param(   # 10 °/h reached in 100 s
        10.0 * DEG / 3600.0 / 10.0, 0.0, 0.01, "rad/s/√s", "gyro bias random walk", "SNS_GYR_RW")
    accel_noise_density_m_s2_sqrt_hz: float = param(
        400e-6 * G0_M_S2, 0.0, 0.1, "m/s²/√Hz", "accel white noise density", "SNS_ACC_ND")
    accel_bias_sigma_m_s2: float = param(
        2e-3 * G0_M_S2, 0.0, 2.0, "m/s²", "accel turn-on bias, 1 σ per axis", "SNS_ACC_B0")
    accel_bias_walk_m_s2_sqrt_s: float = param(   # 0.1 mg reached in 100 s
        1e-4 * G0_M_S2 / 10.0, 0.0, 0.1, "m/s²/√s", "accel bias random walk", "SNS_ACC_RW")


@dataclass(frozen=True)
class BaroParams(ParamBlock):
    """Static pressure (TE MS5611 class): ISA pressure of the altitude, lagged, plus noise."""

    noise_pa: float = param(1.2, 0.0, 100.0, "Pa", "white noise, 1 σ", "SNS_BAR_N")
    tau_s: float = param(0.01, 0.0, 2.0, "s", "first-order lag time constant (0 = none)", "SNS_BAR_TAU")
    rate_hz: float = param(50.0, MIN_RATE_HZ, MAX_RATE_HZ, "Hz", "sample rate (≤ the step rate)", "SNS_BAR_RATE")


@dataclass(frozen=True)
class MagParams(ParamBlock):
    """Magnetometer (Honeywell HMC5883L class): a fixed NED field rotated into body axes."""

    field_n_gauss: float = param(0.21526, -1.0, 1.0, "gauss", "earth field, north (WMM2025 default)", "SNS_MAG_N")
    field_e_gauss: float = param(0.01379, -1.0, 1.0, "gauss", "earth field, east", "SNS_MAG_E")
    field_d_gauss: float = param(0.43336, -1.0, 1.0, "gauss", "earth field, down", "SNS_MAG_D")
    noise_gauss: float = param(0.002, 0.0, 0.1, "gauss", "white noise, 1 σ per axis", "SNS_MAG_NSE")
    rate_hz: float = param(75.0, MIN_RATE_HZ, MAX_RATE_HZ, "Hz", "sample rate (≤ the step rate)", "SNS_MAG_RATE")


@dataclass(frozen=True)
class GpsParams(ParamBlock):
    """GNSS receiver (u-blox NEO-M8N class): position and velocity of ``latency_s`` ago."""

    rate_hz: float = param(10.0, 0.5, 100.0, "Hz", "fix rate (HIL_GPS; ≤ the step rate)", "SNS_GPS_RATE")
    latency_s: float = param(0.1, 0.0, 1.0, "s", "age of the state a fix describes", "SNS_GPS_LAT")
    pos_noise_h_m: float = param(2.5 * CEP_TO_SIGMA, 0.0, 100.0, "m", "horizontal position, 1 σ per axis", "SNS_GPS_PH")
    pos_noise_v_m: float = param(1.5 * 2.5 * CEP_TO_SIGMA, 0.0, 100.0, "m", "vertical position, 1 σ", "SNS_GPS_PV")
    vel_noise_h_m_s: float = param(0.05, 0.0, 10.0, "m/s", "horizontal velocity, 1 σ per axis", "SNS_GPS_VH")
    vel_noise_v_m_s: float = param(0.1, 0.0, 10.0, "m/s", "vertical velocity, 1 σ", "SNS_GPS_VV")
    fix_type: float = param(float(hil.GPS_FIX_3D), 0.0, float(hil.GPS_FIX_MAX), "-", "GPS_FIX_TYPE reported",
                            "SNS_GPS_FIX")
    satellites: float = param(12.0, 0.0, 254.0, "-", "satellites visible reported", "SNS_GPS_SATS")


@dataclass(frozen=True)
class AirspeedParams(ParamBlock):
    """Differential pressure (TE MS4525DO class): ½ ρ_ISA(h) V² plus noise."""

    noise_pa: float = param(1.0, 0.0, 100.0, "Pa", "white noise, 1 σ", "SNS_ASP_N")
    rate_hz: float = param(100.0, MIN_RATE_HZ, MAX_RATE_HZ, "Hz", "sample rate (≤ the step rate)", "SNS_ASP_RATE")


_NOISE_FIELDS = {
    "imu": ("gyro_noise_density_rad_s_sqrt_hz", "gyro_bias_sigma_rad_s", "gyro_bias_walk_rad_s_sqrt_s",
            "accel_noise_density_m_s2_sqrt_hz", "accel_bias_sigma_m_s2", "accel_bias_walk_m_s2_sqrt_s"),
    "baro": ("noise_pa", "tau_s"),
    "mag": ("noise_gauss",),
    "gps": ("pos_noise_h_m", "pos_noise_v_m", "vel_noise_h_m_s", "vel_noise_v_m_s"),
    "airspeed": ("noise_pa",),
}


@dataclass(frozen=True)
class SensorParams:
    """The sensor suite of a flight: one block per sensor and the noise seed."""

    imu: ImuParams = field(default_factory=ImuParams)
    baro: BaroParams = field(default_factory=BaroParams)
    mag: MagParams = field(default_factory=MagParams)
    gps: GpsParams = field(default_factory=GpsParams)
    airspeed: AirspeedParams = field(default_factory=AirspeedParams)
    seed: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 2**63:
            raise ParameterError(f"SensorParams.seed must be an integer in [0, 2^63), got {self.seed!r}")

    def noiseless(self) -> SensorParams:
        """The same suite with every noise, bias and the barometer lag zero (GPS latency kept):
        readings are exact functions of the true state."""
        return dataclasses.replace(self, **{
            name: getattr(self, name).replace(**dict.fromkeys(fields, 0.0))
            for name, fields in _NOISE_FIELDS.items()})

    def every_step(self, rate_hz: float) -> SensorParams:
        """The barometer, magnetometer and airspeed sensor sampled every step of ``rate_hz``
        (all 13 field bits in every HIL_SENSOR), as before the sensors had their own rates
        (issue 21 item 3); the GPS keeps its rate. The PX4 paths (SITL, :mod:`sitl.px4.sim_link`;
        HITL, :mod:`sitl.board_process`) fly this: PX4's ``update_sensors`` publishes a sensor
        only when its bits are set, and no PX4 flight has verified the datasheet rates yet."""
        return dataclasses.replace(self, baro=self.baro.replace(rate_hz=rate_hz),
                                   mag=self.mag.replace(rate_hz=rate_hz),
                                   airspeed=self.airspeed.replace(rate_hz=rate_hz))

    def to_array(self) -> np.ndarray:
        """The blocks' values concatenated (imu, baro, mag, gps, airspeed), for the kernels."""
        return np.concatenate([self.imu.to_array(), self.baro.to_array(), self.mag.to_array(),
                               self.gps.to_array(), self.airspeed.to_array()])


# Kernel-side indices into SensorParams.to_array() (checked against the blocks below).
(S_GYR_ND, S_GYR_B0, S_GYR_RW, S_ACC_ND, S_ACC_B0, S_ACC_RW,
 S_BAR_N, S_BAR_TAU, S_BAR_RATE,
 S_MAG_N, S_MAG_E, S_MAG_D, S_MAG_NSE, S_MAG_RATE,
 S_GPS_RATE, S_GPS_LAT, S_GPS_PH, S_GPS_PV, S_GPS_VH, S_GPS_VV, S_GPS_FIX, S_GPS_SATS,
 S_ASP_N, S_ASP_RATE) = range(24)
N_SENSOR_PARAMS = 24
assert [len(dataclasses.fields(c)) for c in (ImuParams, BaroParams, MagParams, GpsParams, AirspeedParams)] == [
    6, 3, 5, 8, 2]
assert ImuParams.index("accel_bias_walk_m_s2_sqrt_s") == S_ACC_RW
assert GpsParams.index("satellites") == S_GPS_SATS - S_GPS_RATE

# Sensor state (what persists between samples): biases [body FRD], the lagged pressure, and
# the last sample of each sensor slower than the step (held in the frames it is not new in).
X_BA, X_BG, X_P_LAG = 0, 3, 6      # accel bias [m/s²] ×3, gyro bias [rad/s] ×3, pressure [Pa]
X_HOLD = 7                         # IMU_MX .. IMU_TEMP_DEGC of the last samples (7 values)
N_SENSOR_STATE = X_HOLD + hil.IMU_FIELDS - hil.IMU_MX
assert hil.IMU_FIELDS - hil.IMU_MX == 7 and hil.IMU_MX == 6

# Standard normal draws per HIL_SENSOR sample, and per GPS fix.
Z_ACC, Z_GYR, Z_ACC_RW, Z_GYR_RW, Z_BARO, Z_MAG, Z_DIFF = 0, 3, 6, 9, 12, 13, 16
N_Z = 17
ZG_POS, ZG_VEL = 0, 3
N_ZG = 6

# Truth a GPS fix is made of (one row per step in the delay line): north, east [m from the
# start], altitude [m], velocity north, east, down [m/s].
GT_N, GT_E, GT_ALT, GT_VN, GT_VE, GT_VD = range(6)
N_GPS_TRUTH = 6


# ---------------------------------------------------------------- atmosphere

@njit(cache=True, error_model="numpy")
def isa_pressure_pa(h_m: float) -> float:
    """ISA static pressure at geopotential altitude ``h_m`` (troposphere) [Pa]."""
    return ISA_P0_PA * (1.0 - ISA_LAPSE_K_M * h_m / ISA_T0_K) ** ISA_EXPONENT


@njit(cache=True, error_model="numpy")
def isa_altitude_m(p_pa: float) -> float:
    """Pressure altitude of static pressure ``p_pa`` [m]: the inverse of :func:`isa_pressure_pa`."""
    return ISA_T0_K / ISA_LAPSE_K_M * (1.0 - (p_pa / ISA_P0_PA) ** (1.0 / ISA_EXPONENT))


@njit(cache=True, error_model="numpy")
def isa_temperature_k(h_m: float) -> float:
    """ISA temperature at ``h_m`` [K]."""
    return ISA_T0_K - ISA_LAPSE_K_M * h_m


@njit(cache=True, error_model="numpy")
def isa_density_kg_m3(h_m: float) -> float:
    """ISA air density at ``h_m`` [kg/m³] (ideal gas, p / (R T))."""
    return isa_pressure_pa(h_m) / (ISA_R_J_KG_K * isa_temperature_k(h_m))


# ---------------------------------------------------------------- models

@njit(cache=True, error_model="numpy")
def field_body(n: float, e: float, d: float, theta: float, psi: float) -> tuple[float, float, float]:
    """A NED vector in body FRD axes at pitch ``theta``, yaw ``psi`` [rad], roll 0:
    b = R_y(θ)ᵀ R_z(ψ)ᵀ v (R_nb = R_z(ψ) R_y(θ) R_x(0))."""
    cp, sp = math.cos(psi), math.sin(psi)
    x1 = cp * n + sp * e
    y1 = -sp * n + cp * e
    ct, st = math.cos(theta), math.sin(theta)
    return ct * x1 - st * d, y1, st * x1 + ct * d


@njit(cache=True, error_model="numpy")
def sensor_sample(ps: np.ndarray, s: np.ndarray, z: np.ndarray, h_m: float, theta: float,
                  q_rad_s: float, fx: float, fz: float, v_air_m_s: float, psi: float, dt_s: float):
    """One HIL_SENSOR sample and the sensor state after it → (float64[N_IMU], state).

    ``ps``: :meth:`SensorParams.to_array`; ``s``: state (biases, lagged pressure); ``z``:
    N_Z standard normals; truth: altitude ``h_m`` [m], pitch ``theta`` [rad], pitch rate
    ``q_rad_s``, body specific force ``fx``, ``fz`` [m/s²] (:func:`sitl.aircraft.
    specific_force_body`), airspeed [m/s], yaw ``psi`` [rad]; ``dt_s``: the sample period.
    The sample uses the biases at its time, then they walk one period. fields_updated: all
    13 field bits (every sensor is sampled at the step rate; :func:`sense_step` adds RESET).
    """
    out = np.empty(hil.N_IMU)
    nxt = s.copy()
    rate = 1.0 / dt_s
    sig_a = ps[S_ACC_ND] * math.sqrt(rate)
    sig_g = ps[S_GYR_ND] * math.sqrt(rate)
    walk_a = ps[S_ACC_RW] * math.sqrt(dt_s)
    walk_g = ps[S_GYR_RW] * math.sqrt(dt_s)
    f_true = (fx, 0.0, fz)
    w_true = (0.0, q_rad_s, 0.0)
    for i in range(3):
        out[hil.IMU_AX + i] = f_true[i] + s[X_BA + i] + sig_a * z[Z_ACC + i]
        out[hil.IMU_GX + i] = w_true[i] + s[X_BG + i] + sig_g * z[Z_GYR + i]
        nxt[X_BA + i] = s[X_BA + i] + walk_a * z[Z_ACC_RW + i]
        nxt[X_BG + i] = s[X_BG + i] + walk_g * z[Z_GYR_RW + i]
    mx, my, mz = field_body(ps[S_MAG_N], ps[S_MAG_E], ps[S_MAG_D], theta, psi)
    out[hil.IMU_MX] = mx + ps[S_MAG_NSE] * z[Z_MAG]
    out[hil.IMU_MY] = my + ps[S_MAG_NSE] * z[Z_MAG + 1]
    out[hil.IMU_MZ] = mz + ps[S_MAG_NSE] * z[Z_MAG + 2]
    p_true = isa_pressure_pa(h_m)
    a = math.exp(-dt_s / ps[S_BAR_TAU]) if ps[S_BAR_TAU] > 0.0 else 0.0
    p_lag = a * s[X_P_LAG] + (1.0 - a) * p_true      # exact for the input held over the period
    nxt[X_P_LAG] = p_lag
    p = p_lag + ps[S_BAR_N] * z[Z_BARO]
    out[hil.IMU_P_ABS_PA] = p
    out[hil.IMU_ALT_M] = isa_altitude_m(p)
    out[hil.IMU_TEMP_DEGC] = isa_temperature_k(h_m) - KELVIN_0C
    out[hil.IMU_P_DIFF_PA] = 0.5 * isa_density_kg_m3(h_m) * v_air_m_s * v_air_m_s + ps[S_ASP_N] * z[Z_DIFF]
    out[hil.IMU_FIELDS] = hil.UPDATED_ALL
    return out, nxt


@njit(cache=True, error_model="numpy")
def gps_truth(x: np.ndarray, v_air_m_s: float, psi: float) -> np.ndarray:
    """The delay line's row of the plant state ``x``: north, east [m from the start along the
    track], altitude [m], velocity NED [m/s] (:func:`sitl.geodesy.velocity_ned`)."""
    row = np.empty(N_GPS_TRUTH)
    row[GT_N] = x[TRACK] * math.cos(psi)
    row[GT_E] = x[TRACK] * math.sin(psi)
    row[GT_ALT] = x[0]
    vn, ve, vd = geodesy.velocity_ned(v_air_m_s, x[MU], psi)
    row[GT_VN] = vn
    row[GT_VE] = ve
    row[GT_VD] = vd
    return row


@njit(cache=True, error_model="numpy")
def gps_fix(ps: np.ndarray, row: np.ndarray, zg: np.ndarray, geo: np.ndarray) -> np.ndarray:
    """A HIL_GPS fix (float64[N_GPS]) of the delayed truth ``row`` plus white noise (``zg``:
    N_ZG standard normals); eph, epv report the noise σ [m]."""
    out = np.empty(hil.N_GPS)
    lat, lon = geodesy.lat_lon_deg(row[GT_N] + ps[S_GPS_PH] * zg[ZG_POS],
                               row[GT_E] + ps[S_GPS_PH] * zg[ZG_POS + 1], geo)
    out[hil.GPS_LAT_DEG] = lat
    out[hil.GPS_LON_DEG] = lon
    out[hil.GPS_ALT_M] = row[GT_ALT] + ps[S_GPS_PV] * zg[ZG_POS + 2]
    out[hil.GPS_VN] = row[GT_VN] + ps[S_GPS_VH] * zg[ZG_VEL]
    out[hil.GPS_VE] = row[GT_VE] + ps[S_GPS_VH] * zg[ZG_VEL + 1]
    out[hil.GPS_VD] = row[GT_VD] + ps[S_GPS_VV] * zg[ZG_VEL + 2]
    out[hil.GPS_EPH_M] = ps[S_GPS_PH]
    out[hil.GPS_EPV_M] = ps[S_GPS_PV]
    out[hil.GPS_FIX] = ps[S_GPS_FIX]
    out[hil.GPS_SATS] = ps[S_GPS_SATS]
    return out


@njit(cache=True, error_model="numpy")
def hold_slow(imu: np.ndarray, s: np.ndarray, fields: int) -> None:
    """The sensors slower than the step (:data:`SLOW_FIELDS`): a sensor new in ``fields``
    (its fields_updated bits set) has its sample kept in ``s`` (X_HOLD…); one not due has the
    kept sample put back in ``imu`` (in place), so a frame holds the last value of a sensor
    that is not new, as a receiver that ignores the bits would see it. fields_updated ←
    ``fields``."""
    for j in range(hil.IMU_MX, hil.IMU_FIELDS):
        bits = SLOW_FIELDS[j - hil.IMU_MX]
        if fields & bits:
            s[X_HOLD + j - hil.IMU_MX] = imu[j]
        else:
            imu[j] = s[X_HOLD + j - hil.IMU_MX]
    imu[hil.IMU_FIELDS] = fields


@njit(cache=True, error_model="numpy")
def sense_step(ps: np.ndarray, s: np.ndarray, ring: np.ndarray, z: np.ndarray, zg: np.ndarray,
               k: int, gps_due: bool, latency_steps: int, x: np.ndarray, fx: float, fz: float,
               v_air_m_s: float, geo: np.ndarray, dt_s: float, fields: int = hil.UPDATED_ALL):
    """Step k of the suite: :func:`sensor_sample`, the sensors not new in ``fields`` held
    (:func:`hold_slow`; the IMU is new every step), the true state pushed into the GPS delay
    line ``ring`` (rows k mod len), and when ``gps_due`` the fix of step max(k − latency, 0).
    ``s`` and ``ring`` are updated in place (the suite's state: kept in the caller's arrays,
    as the plant state is). Returns (HIL_SENSOR vector, HIL_GPS vector: NaN when not due);
    the first sample (k = 0) carries fields_updated's RESET bit (the sensors start). Every
    sample draws the same noise rows whatever is due, so the rates change no sensor's noise
    and the barometer's lag runs at the step rate (a continuous-time lag sampled when due)."""
    psi = geo[2]
    imu, s_next = sensor_sample(ps, s, z, x[0], x[THETA], x[Q], fx, fz, v_air_m_s, psi, dt_s)
    s[:] = s_next
    hold_slow(imu, s, fields)
    if k == 0:
        imu[hil.IMU_FIELDS] += hil.UPDATED_RESET
    n = ring.shape[0]
    ring[k % n] = gps_truth(x, v_air_m_s, psi)
    gps = np.full(hil.N_GPS, np.nan)
    if gps_due:
        gps = gps_fix(ps, ring[max(k - latency_steps, 0) % n], zg, geo)
    return imu, gps


#: fields_updated bits of IMU_MX .. IMU_TEMP_DEGC (the fields :func:`hold_slow` holds).
SLOW_FIELDS = np.array([hil.UPDATED_MAG, hil.UPDATED_MAG, hil.UPDATED_MAG, hil.UPDATED_BARO,
                        hil.UPDATED_DIFF_PRESSURE, hil.UPDATED_BARO, hil.UPDATED_BARO], dtype=np.int64)
assert (hil.IMU_P_ABS_PA, hil.IMU_P_DIFF_PA, hil.IMU_ALT_M, hil.IMU_TEMP_DEGC) == (9, 10, 11, 12)
#: fields_updated of the IMU alone (accelerometer and gyro: new every step).
UPDATED_IMU = hil.UPDATED_ACCEL | hil.UPDATED_GYRO

#: Columns of the run directory's sensors history (one row per HIL_SENSOR sample: what the
#: simulator sent, after failures, SI): time, the HIL_SENSOR fields and fields_updated, whether
#: a HIL_GPS went with it, and the last HIL_GPS sent (held between fixes, NaN before the first).
SENSOR_ROW = hil.N_IMU + 2 + hil.N_GPS
R_T, R_IMU, R_GPS_NEW, R_GPS = 0, 1, 1 + hil.N_IMU, 2 + hil.N_IMU
assert SENSOR_ROW == N_SENSOR_COLUMNS and SENSOR_COLUMNS[R_GPS_NEW] == "gps_new"   # sitl.history's table


@njit(cache=True, error_model="numpy")
def sensor_row_into(row: np.ndarray, t_us: int, imu: np.ndarray, gps: np.ndarray, gps_sent: bool,
                    last_gps: np.ndarray) -> None:
    """One row of the sensors history (:data:`SENSOR_ROW` columns) in place; ``last_gps``
    (float64[N_GPS], NaN before the first fix) is the last fix sent, updated when ``gps_sent``."""
    row[R_T] = t_us * 1e-6
    row[R_IMU:R_IMU + hil.N_IMU] = imu
    row[R_GPS_NEW] = 1.0 if gps_sent else 0.0
    if gps_sent:
        last_gps[:] = gps
    row[R_GPS:R_GPS + hil.N_GPS] = last_gps


# ---------------------------------------------------------------- the suite of one flight

#: Rows of standard normals drawn at once (the draws do not depend on it).
NOISE_BLOCK = 4096


def capped_rates(params: SensorParams, rate_hz: float) -> SensorParams:
    """The suite's parameters with every sensor's rate at most the step rate ``rate_hz``: one
    HIL_SENSOR a step carries at most one new sample of each, so a sensor whose rate is above
    the step rate (the 100 Hz airspeed sensor in a 50 Hz flight) is new every step."""
    over = {name: getattr(params, name).replace(rate_hz=rate_hz) for name in ("baro", "mag", "airspeed", "gps")
            if getattr(params, name).rate_hz > rate_hz}
    return dataclasses.replace(params, **over) if over else params


def due_us(n: int, rate_hz: float) -> int:
    """Simulated time of a sensor's sample n [µs]: round(n · 10⁶ / rate), from n, so a rate
    whose period is not a whole number of steps (75 Hz at 1 kHz: 13.33 steps) keeps its mean
    rate exactly, its samples on the first step at or after their time (13 or 14 steps apart)."""
    return int(round(n * 1e6 / rate_hz))


class SensorSuite:
    """The sensors of one flight: parameters, state, GPS delay line, seeded noise streams and
    each sensor's schedule.

    ``period_us``: the simulation step, the HIL_SENSOR and IMU rate. The barometer,
    magnetometer, airspeed sensor and GPS sample at their own ``rate_hz`` (capped at the
    step rate, :func:`capped_rates`), on simulated time: sample n is due at :func:`due_us`
    (n, rate) and goes out in the first step at or after it; its ``fields_updated`` bits are
    set in that step's HIL_SENSOR only, and the frames between hold its last value
    (:func:`hold_slow`). A GPS fix describes the state ``round(latency / period)`` steps
    before. :meth:`sample` at steps k = 0, 1, 2, ... in order; every sensor is new at k = 0,
    whose sample carries the RESET bit.
    """

    def __init__(self, params: SensorParams, period_us: int, geo: np.ndarray, x0: np.ndarray) -> None:
        self.period_us = int(period_us)
        self.params = params = capped_rates(params, 1e6 / self.period_us)
        self.ps = params.to_array()
        self.latency_steps = int(round(params.gps.latency_s * 1e6 / self.period_us))
        self.geo = np.asarray(geo, dtype=np.float64)
        bias_rng, imu_rng, gps_rng = (np.random.default_rng(s)
                                      for s in np.random.SeedSequence(params.seed).spawn(3))
        b = bias_rng.standard_normal(6)
        self.state = np.zeros(N_SENSOR_STATE)
        self.state[X_BA:X_BA + 3] = params.imu.accel_bias_sigma_m_s2 * b[:3]
        self.state[X_BG:X_BG + 3] = params.imu.gyro_bias_sigma_rad_s * b[3:]
        self.state[X_P_LAG] = float(isa_pressure_pa(float(x0[0])))   # no start-up transient
        self.ring = np.zeros((self.latency_steps + 1, N_GPS_TRUTH))
        self._imu_rng, self._gps_rng = imu_rng, gps_rng
        self._z = imu_rng.standard_normal((NOISE_BLOCK, N_Z))
        self._zg = gps_rng.standard_normal((NOISE_BLOCK, N_ZG))
        self._iz = self._izg = 0
        self.k = 0
        # (fields_updated bits, rate [Hz], samples so far) of the sensors slower than the step
        self.schedule = [[hil.UPDATED_BARO, params.baro.rate_hz, 0], [hil.UPDATED_MAG, params.mag.rate_hz, 0],
                         [hil.UPDATED_DIFF_PRESSURE, params.airspeed.rate_hz, 0]]
        self.gps_fixes = 0
        self.last_gps = np.full(hil.N_GPS, np.nan)   # the last fix sent (the sensors history)

    def sample(self, t_us: int, x: np.ndarray, fx: float, fz: float, v_air_m_s: float):
        """The readings at step k (time ``t_us``) of plant state ``x`` with body specific
        force ``fx``, ``fz`` [m/s²] → (HIL_SENSOR vector, HIL_GPS vector or None)."""
        z, zg, due, fields = self.draws(t_us)
        imu, gps = sense_step(self.ps, self.state, self.ring, z, zg, self.k, due, self.latency_steps,
                              x, fx, fz, v_air_m_s, self.geo, self.period_us * 1e-6, fields)
        self.k += 1
        return imu, (gps if due else None)

    def draws(self, t_us: int) -> tuple[np.ndarray, np.ndarray, bool, int]:
        """The noise rows of the next sample, whether a GPS fix is due at ``t_us`` and the
        sample's fields_updated (the IMU's bits and those of each sensor due: :func:`due_us`).
        Advances the streams and the schedules; the simulator's compiled step calls
        :func:`sense_step` itself with these and then advances ``k``."""
        if self._iz == NOISE_BLOCK:
            self._z = self._imu_rng.standard_normal((NOISE_BLOCK, N_Z))
            self._iz = 0
        z = self._z[self._iz]
        self._iz += 1
        fields = UPDATED_IMU
        for item in self.schedule:
            if t_us >= due_us(item[2], item[1]):
                fields |= item[0]
                item[2] += 1
        due = t_us >= due_us(self.gps_fixes, self.params.gps.rate_hz)
        zg = self._zg[self._izg]
        if due:
            self.gps_fixes += 1
            self._izg += 1
            if self._izg == NOISE_BLOCK:
                self._zg = self._gps_rng.standard_normal((NOISE_BLOCK, N_ZG))
                self._izg = 0
        return z, zg, due, fields


__all__ = ["SensorParams", "ImuParams", "BaroParams", "MagParams", "GpsParams", "AirspeedParams",
           "SensorSuite", "sensor_sample", "capped_rates", "due_us", "hold_slow", "sensor_row_into",
           "gps_fix", "gps_truth", "sense_step", "field_body",
           "isa_pressure_pa", "isa_altitude_m", "isa_temperature_k", "isa_density_kg_m3"]
