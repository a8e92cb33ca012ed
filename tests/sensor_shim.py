"""A minimal sensor-level simulator for the autopilot's sensors mode, until the sensor models
of sitl.sensors land (branch ``sensors``): the simulator core's truth turned into HIL_SENSOR
every period and HIL_GPS at 10 Hz, ``gps_delay_s`` late, with seeded white noise and
constant biases (MPU-6000-class IMU, MS5611-class barometer, u-blox M8-class GPS)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from autopilot import signals as sig
from autopilot.controller import ControllerParams
from autopilot.core import AutopilotCore
from sitl import hil
from sitl.aircraft import MU, P_V, THETA, TRACK, Q
from sitl.plant import TRUTH_FX, TRUTH_FZ, truth
from sitl.scenario import Scenario
from sitl.simulator import SimulatorCore, diverged
from telemetry import metrics as tm


@dataclass(frozen=True)
class Noise:
    """Per-sample standard deviations at the control rate from densities [unit/√Hz], and biases."""

    gyro_nsd: float = 8.7e-5          # rad/s/√Hz (0.005 °/s/√Hz)
    accel_nsd: float = 3.9e-3         # m/s²/√Hz (400 µg/√Hz)
    baro_m: float = 0.1
    baro_tau_s: float = 0.01
    gps_alt_m: float = 3.18
    gps_vel_m_s: float = 0.1
    gyro_bias: float = 8.7e-4         # rad/s (0.05 °/s)
    accel_bias: tuple = (0.02, -0.02)  # m/s² (x, z; 2 mg)
    baro_bias_m: float = 0.0
    gps_period_s: float = 0.1
    gps_delay_s: float = 0.1
    seed: int = 1

    @classmethod
    def zero(cls) -> Noise:
        return cls(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, (0.0, 0.0), 0.0)


class SensorSim:
    """SimulatorCore in lockstep, speaking HIL_SENSOR / HIL_GPS instead of HIL_STATE."""

    def __init__(self, sc: Scenario, noise: Noise = Noise()) -> None:
        self.sim = SimulatorCore(sc)
        self.noise = noise
        self.rng = np.random.default_rng(noise.seed)
        self.fs = 1e6 / sc.period_us
        self.gps_every = int(round(noise.gps_period_s * 1e6 / sc.period_us))
        self.gps_delay = int(round(noise.gps_delay_s * 1e6 / sc.period_us))
        self.pending: list[tuple[int, bytes]] = []
        self.seq = 0
        self.baro = None        # lagged altitude [m]

    def frames(self) -> list[bytes]:
        """The frames of the current step: GPS fixes due (first), then the HIL_SENSOR."""
        s, n, k = self.sim, self.noise, self.sim.k
        tr = truth(s.t_us * 1e-6, s.x, s.u, s.p, s.w, s.pn)
        x = s.x
        r = self.rng
        if k % self.gps_every == 0:
            v = s.p[P_V]
            g = np.zeros(hil.N_GPS)
            lat0 = s.geo[0]
            g[hil.GPS_LAT_DEG] = lat0 + x[TRACK] / hil.EARTH_RADIUS_M * 180 / math.pi
            g[hil.GPS_LON_DEG] = s.geo[1]
            g[hil.GPS_ALT_M] = x[0] + n.gps_alt_m * r.standard_normal()
            g[hil.GPS_VN] = v * math.cos(x[MU]) + n.gps_vel_m_s * r.standard_normal()
            g[hil.GPS_VE] = n.gps_vel_m_s * r.standard_normal()
            g[hil.GPS_VD] = -v * math.sin(x[MU]) + n.gps_vel_m_s * r.standard_normal()
            g[hil.GPS_EPH_M] = max(n.gps_alt_m, 0.01)
            g[hil.GPS_EPV_M] = max(n.gps_alt_m, 0.01)
            g[hil.GPS_FIX] = hil.GPS_FIX_3D
            g[hil.GPS_SATS] = 12
            self.pending.append((k + self.gps_delay, s.t_us, g))
        out = []
        while self.pending and self.pending[0][0] <= k:
            _, t_meas, g = self.pending.pop(0)
            out.append(hil.encode_hil_gps(t_meas, g, self.seq, s.sysid, s.compid))
            self.seq = (self.seq + 1) & 0xFF
        sq = math.sqrt(self.fs)
        imu = np.zeros(hil.N_IMU)
        imu[hil.IMU_AX] = tr[TRUTH_FX] + n.accel_bias[0] + n.accel_nsd * sq * r.standard_normal()
        imu[hil.IMU_AZ] = tr[TRUTH_FZ] + n.accel_bias[1] + n.accel_nsd * sq * r.standard_normal()
        imu[hil.IMU_GY] = x[Q] + n.gyro_bias + n.gyro_nsd * sq * r.standard_normal()
        imu[hil.IMU_P_ABS_PA] = 101325.0 * (1 - 2.25577e-5 * x[0]) ** 5.25588
        if self.baro is None or n.baro_tau_s == 0.0:
            self.baro = x[0]
        else:
            self.baro += (1.0 - math.exp(-1.0 / (self.fs * n.baro_tau_s))) * (x[0] - self.baro)
        imu[hil.IMU_ALT_M] = self.baro + n.baro_bias_m + n.baro_m * r.standard_normal()
        imu[hil.IMU_TEMP_DEGC] = 15.0
        imu[hil.IMU_FIELDS] = hil.UPDATED_ALL | (hil.UPDATED_RESET if k == 0 else 0)
        _ = THETA
        out.append(hil.encode_hil_sensor(s.t_us, imu, self.seq, s.sysid, s.compid))
        self.seq = (self.seq + 1) & 0xFF
        return out


def fly_sensors(sc: Scenario, params: ControllerParams | None = None, noise: Noise = Noise(),
                protocol: str = "sensors"):
    """(sim history, autopilot history, metrics, core) of one lockstep flight from sensors."""
    params = params or ControllerParams()
    shim = SensorSim(sc, noise)
    ap = AutopilotCore(params, sc, protocol=protocol)
    bad = False
    while not shim.sim.done:
        reply = None
        for f in shim.frames():
            reply = ap.receive(f) or reply
        if reply is None or not shim.sim.receive(reply):
            raise RuntimeError(f"no reply at step {shim.sim.k}: {ap.last_drop}")
        if diverged(shim.sim.x, ap.rows[-1][sig.H_D]):
            bad = True
            break
    hist, aph = shim.sim.flown(), ap.history()
    m = tm.compute(hist, aph, bad or shim.sim.diverged, sc.duration_s, sc.disturbances.pulse_start_s)
    return hist, aph, m, ap
