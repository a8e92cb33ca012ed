"""sitl.sensors and the simulator in sensors mode: known answers, statistics against the
parameters over long runs, zero noise = exact, determinism given the seed."""

from __future__ import annotations

import dataclasses
import math
import struct
from importlib import resources

import numpy as np
import pytest
from conftest import took

from sitl import geodesy, scenario
from sitl.aircraft import DEG, MU, N_STATE, P_V, THETA, TRACK, Q
from sitl.geodesy import Geodesy
from sitl.link import hil
from sitl.link.hil import Protocol
from sitl.parameters import ParameterError
from sitl.plant import TRUTH_FX, TRUTH_FZ, truth
from sitl.sensors import (
    UPDATED_IMU,
    BaroParams,
    GpsParams,
    ImuParams,
    SensorParams,
    SensorSuite,
    field_body,
    isa_altitude_m,
    isa_density_kg_m3,
    isa_pressure_pa,
    isa_temperature_k,
    sensor_sample,
)
from sitl.simulator import SimulatorCore
from telemetry import rundir

GEO = Geodesy().to_array()
V = 21.9
FX, FZ = 0.6, -9.75


def _f32(v: float) -> float:
    return struct.unpack("<f", struct.pack("<f", v))[0]


def _x(h=350.0, mu=0.0, theta=0.06, q=0.0, track=0.0) -> np.ndarray:
    x = np.zeros(N_STATE)
    x[0], x[MU], x[THETA], x[Q], x[TRACK] = h, mu, theta, q, track
    return x


def _quiet(**blocks) -> SensorParams:
    """Noiseless, then the given blocks' fields set (e.g. imu={"gyro_...": 1e-3})."""
    sp = SensorParams().noiseless()
    return dataclasses.replace(sp, **{k: getattr(sp, k).replace(**v) for k, v in blocks.items()})


def _run(sp: SensorParams, n: int, rate_hz: float = 1000.0, x=None):
    """n samples of a suite at a constant true state → (imu (n, N_IMU), gps fixes (m, N_GPS))."""
    period = int(round(1e6 / rate_hz))
    x = _x() if x is None else x
    su = SensorSuite(sp, period, GEO, x)
    imu, gps = np.empty((n, hil.N_IMU)), []
    for k in range(n):
        v, g = su.sample(k * period, x, FX, FZ, V)
        imu[k] = v
        if g is not None:
            gps.append(g)
    return imu, np.array(gps)


# ---------------------------------------------------------------- atmosphere, field: known answers

def test_isa_known_values_and_inverse():
    assert isa_pressure_pa(0.0) == 101325.0
    assert isa_pressure_pa(1000.0) == pytest.approx(89874.6, abs=0.05)      # ICAO table
    assert isa_pressure_pa(11000.0) == pytest.approx(22632.0, abs=1.0)      # tropopause
    assert isa_temperature_k(1000.0) == pytest.approx(281.65, abs=1e-12)
    assert isa_density_kg_m3(0.0) == pytest.approx(1.2250, abs=1e-4)
    assert isa_density_kg_m3(1000.0) == pytest.approx(1.1117, abs=1e-4)
    for h in (-300.0, 0.0, 350.0, 450.0, 5000.0, 10999.0):
        assert isa_altitude_m(isa_pressure_pa(h)) == pytest.approx(h, abs=1e-8)


def test_magnetometer_rotation_known_answers():
    n, e, d = 0.2, 0.03, 0.43
    assert field_body(n, e, d, 0.0, 0.0) == pytest.approx((n, e, d), abs=1e-15)
    assert field_body(n, e, d, math.pi / 2, 0.0) == pytest.approx((-d, e, n), abs=1e-15)   # nose up
    assert field_body(n, e, d, 0.0, math.pi / 2) == pytest.approx((e, -n, d), abs=1e-15)   # heading east
    assert field_body(n, e, d, 0.0, math.pi) == pytest.approx((-n, -e, d), abs=1e-15)
    th = 10 * DEG
    bx, by, bz = field_body(n, e, d, th, 0.0)
    assert (bx, bz) == pytest.approx((n * math.cos(th) - d * math.sin(th), n * math.sin(th) + d * math.cos(th)))
    assert math.hypot(math.hypot(bx, by), bz) == pytest.approx(math.hypot(math.hypot(n, e), d), rel=1e-15)


# ---------------------------------------------------------------- zero noise: exact functions

def test_noiseless_readings_are_exact_functions_of_the_true_state():
    sp = SensorParams().noiseless()
    assert all(v == 0.0 for v in sp.imu.to_array()) and sp.gps.latency_s == GpsParams().latency_s
    x = _x(h=412.5, mu=0.03, theta=0.09, q=-0.021, track=1234.0)
    su = SensorSuite(sp, 1000, GEO, x)
    v, g = su.sample(0, x, FX, FZ, V)
    assert v[hil.IMU_GY] == x[Q] and v[hil.IMU_GX] == v[hil.IMU_GZ] == 0.0
    assert (v[hil.IMU_AX], v[hil.IMU_AY], v[hil.IMU_AZ]) == (FX, 0.0, FZ)
    assert v[hil.IMU_P_ABS_PA] == isa_pressure_pa(412.5)
    assert v[hil.IMU_ALT_M] == pytest.approx(412.5, abs=1e-9)
    assert v[hil.IMU_TEMP_DEGC] == pytest.approx(15.0 - 0.0065 * 412.5, abs=1e-12)
    assert v[hil.IMU_P_DIFF_PA] == 0.5 * isa_density_kg_m3(412.5) * V * V
    mag = field_body(sp.mag.field_n_gauss, sp.mag.field_e_gauss, sp.mag.field_d_gauss, x[THETA], GEO[2])
    assert tuple(v[hil.IMU_MX:hil.IMU_MZ + 1]) == mag
    assert v[hil.IMU_FIELDS] == hil.UPDATED_ALL | hil.UPDATED_RESET          # the first sample
    assert su.sample(1000, x, FX, FZ, V)[0][hil.IMU_FIELDS] == UPDATED_IMU      # the others at their rates
    lat, lon = geodesy.lat_lon_deg(1234.0, 0.0, GEO)                            # heading north
    assert (g[hil.GPS_LAT_DEG], g[hil.GPS_LON_DEG], g[hil.GPS_ALT_M]) == (lat, lon, 412.5)
    assert (g[hil.GPS_VN], g[hil.GPS_VE], g[hil.GPS_VD]) == geodesy.velocity_ned(V, 0.03, GEO[2])
    assert (g[hil.GPS_FIX], g[hil.GPS_SATS], g[hil.GPS_EPH_M]) == (3.0, 12.0, 0.0)


def test_noiseless_sensors_flight_reads_the_plant_exactly_and_flies_the_same_plant():
    """The simulator in sensors mode, zero noise: every HIL_SENSOR decodes to the plant's q,
    specific force and altitude at its step (to float32), every HIL_GPS to the velocity
    ``latency`` before (to the cm/s quantum); and the truth history is bit-identical to a
    state-mode flight given the same actuators (the sensors never touch the plant)."""
    sc = dataclasses.replace(scenario.load(), duration_s=1.5)
    sp = SensorParams().noiseless()
    sim = SimulatorCore(sc, protocol=Protocol.SENSORS, sensors=sp)
    ref = SimulatorCore(sc)
    lat_steps = round(sp.gps.latency_s * 1e6 / sc.period_us)
    vel = []          # true NED velocity at each step
    fixes = 0
    while not sim.done:
        frames = sim.frames()
        t = sim.t_us
        vel.append(geodesy.velocity_ned(sim.p[P_V], sim.x[MU], sc.geodesy.heading_rad))
        if len(frames) == 2:
            code, tg, g = hil.decode_hil_gps(frames[0], hil.SIM_SYSID, hil.SIM_COMPID)
            assert code == hil.OK and tg == t and sim.k % 100 == 0
            want = vel[max(sim.k - lat_steps, 0)]
            assert np.abs(g[hil.GPS_VN:hil.GPS_VD + 1] - want).max() <= 0.005 + 1e-12
            fixes += 1
        code, ts, v = hil.decode_hil_sensor(frames[-1], hil.SIM_SYSID, hil.SIM_COMPID)
        assert code == hil.OK and ts == t
        tr = truth(t * 1e-6, sim.x, sim.u, sim.p, sim.w, sim.pn)
        assert v[hil.IMU_GY] == _f32(sim.x[Q]) and v[hil.IMU_AX] == _f32(tr[TRUTH_FX])
        assert v[hil.IMU_AZ] == _f32(tr[TRUTH_FZ])
        fields = int(v[hil.IMU_FIELDS])
        assert fields & UPDATED_IMU == UPDATED_IMU and bool(fields & hil.UPDATED_RESET) == (sim.k == 0)
        assert bool(fields & hil.UPDATED_BARO) == (sim.k % 20 == 0)         # 50 Hz at 1 kHz
        if fields & hil.UPDATED_BARO:
            assert abs(v[hil.IMU_ALT_M] - sim.x[0]) <= 4e-5               # float32 at 350 m
        c = np.zeros(16)
        c[0] = 0.1 * math.sin(sim.k * 0.01)                                # some elevator
        reply = hil.encode_hil_actuator_controls(t, c, hil.MODE_ARMED_HIL, hil.FLAG_LOCKSTEP, 0,
                                                 hil.AUTOPILOT_SYSID, hil.AUTOPILOT_COMPID)
        assert ref.state_frame() and took(ref, reply)
        assert took(sim, reply)
    assert fixes == 15
    assert np.array_equal(sim.flown(), ref.flown())


# ---------------------------------------------------------------- statistics against the parameters

def _sigma(a: np.ndarray) -> float:
    return float(np.std(a, ddof=1))


@pytest.mark.parametrize("rate_hz", [1000.0, 250.0])
def test_white_noise_sigma_is_density_times_root_rate(rate_hz):
    nd_g, nd_a = 0.005 * DEG, 400e-6 * 9.80665
    sp = _quiet(imu={"gyro_noise_density_rad_s_sqrt_hz": nd_g, "accel_noise_density_m_s2_sqrt_hz": nd_a})
    imu, _ = _run(sp, 100_000, rate_hz)
    for i, nd, mean in ((hil.IMU_GX, nd_g, 0.0), (hil.IMU_GY, nd_g, 0.0), (hil.IMU_GZ, nd_g, 0.0),
                        (hil.IMU_AX, nd_a, FX), (hil.IMU_AY, nd_a, 0.0), (hil.IMU_AZ, nd_a, FZ)):
        sigma = nd * math.sqrt(rate_hz)
        assert _sigma(imu[:, i]) == pytest.approx(sigma, rel=0.02), i
        assert abs(np.mean(imu[:, i]) - mean) < 5 * sigma / math.sqrt(len(imu)), i   # zero-mean noise
    # and it is white: no correlation between neighbouring samples
    g = imu[:, hil.IMU_GY]
    assert abs(np.corrcoef(g[1:], g[:-1])[0, 1]) < 0.01


def test_barometer_magnetometer_airspeed_noise_sigma():
    sp = _quiet(baro={"noise_pa": 1.2, "rate_hz": 1000.0}, mag={"noise_gauss": 0.002, "rate_hz": 1000.0},
                airspeed={"noise_pa": 1.0, "rate_hz": 1000.0})                 # every sample new
    imu, _ = _run(sp, 100_000)
    assert _sigma(imu[:, hil.IMU_P_ABS_PA]) == pytest.approx(1.2, rel=0.02)
    assert _sigma(imu[:, hil.IMU_ALT_M]) == pytest.approx(1.2 / (isa_density_kg_m3(350.0) * 9.80665), rel=0.02)
    for i in (hil.IMU_MX, hil.IMU_MY, hil.IMU_MZ):
        assert _sigma(imu[:, i]) == pytest.approx(0.002, rel=0.02)
    assert _sigma(imu[:, hil.IMU_P_DIFF_PA]) == pytest.approx(1.0, rel=0.02)
    assert np.mean(imu[:, hil.IMU_P_DIFF_PA]) == pytest.approx(0.5 * isa_density_kg_m3(350.0) * V * V, abs=0.02)


def test_gps_noise_sigma_and_reported_accuracy():
    gp = GpsParams()
    sp = _quiet(gps={"pos_noise_h_m": gp.pos_noise_h_m, "pos_noise_v_m": gp.pos_noise_v_m,
                     "vel_noise_h_m_s": 0.05, "vel_noise_v_m_s": 0.1},
                baro={"rate_hz": 10.0}, mag={"rate_hz": 10.0}, airspeed={"rate_hz": 10.0})
    _, gps = _run(sp, 100_000, rate_hz=10.0)      # a fix at every step
    assert len(gps) == 100_000
    r = geodesy.EARTH_RADIUS_M
    north = np.radians(gps[:, hil.GPS_LAT_DEG] - GEO[0]) * r
    east = np.radians(gps[:, hil.GPS_LON_DEG] - GEO[1]) * r * math.cos(math.radians(GEO[0]))
    assert _sigma(north) == pytest.approx(2.5 / 1.1774, rel=0.02) and _sigma(east) == pytest.approx(2.123, rel=0.02)
    assert _sigma(gps[:, hil.GPS_ALT_M]) == pytest.approx(gp.pos_noise_v_m, rel=0.02)
    assert _sigma(gps[:, hil.GPS_VE]) == pytest.approx(0.05, rel=0.02)
    assert _sigma(gps[:, hil.GPS_VD]) == pytest.approx(0.1, rel=0.02)
    assert np.all(gps[:, hil.GPS_EPH_M] == gp.pos_noise_h_m) and np.all(gps[:, hil.GPS_EPV_M] == gp.pos_noise_v_m)


def test_bias_random_walk_variance_grows_as_sigma_squared_t():
    rw_g, rw_a = 1e-3, 2e-3
    rate, seeds = 100.0, 300
    times = (1.0, 4.0, 16.0)
    at = [int(t * rate) for t in times]
    gyro = np.empty((seeds, len(at), 3))
    acc = np.empty((seeds, len(at), 3))
    for s in range(seeds):
        sp = dataclasses.replace(_quiet(imu={"gyro_bias_walk_rad_s_sqrt_s": rw_g,
                                             "accel_bias_walk_m_s2_sqrt_s": rw_a}), seed=s)
        imu, _ = _run(sp, at[-1] + 1, rate)
        gyro[s] = imu[at, hil.IMU_GX:hil.IMU_GZ + 1]
        acc[s] = imu[at, hil.IMU_AX:hil.IMU_AZ + 1] - (FX, 0.0, FZ)
        assert np.all(imu[0, hil.IMU_GX:hil.IMU_GZ + 1] == 0.0)          # no turn-on bias here
    for j, t in enumerate(times):                                        # 900 walks per point
        assert np.mean(gyro[:, j] ** 2) == pytest.approx(rw_g ** 2 * t, rel=0.15), t
        assert np.mean(acc[:, j] ** 2) == pytest.approx(rw_a ** 2 * t, rel=0.15), t
    # independent increments: the walk from 4 s to 16 s does not remember the first 4 s
    inc = (gyro[:, 2] - gyro[:, 1]).ravel()
    assert abs(np.corrcoef(inc, gyro[:, 1].ravel())[0, 1]) < 0.12


def test_turn_on_bias_is_drawn_once_per_seed():
    b0 = 0.05 * DEG
    first = np.array([_run(dataclasses.replace(_quiet(imu={"gyro_bias_sigma_rad_s": b0}), seed=s), 50)[0]
                      [:, hil.IMU_GX:hil.IMU_GZ + 1] for s in range(400)])
    assert np.all(first == first[:, :1, :])                              # constant within a flight
    assert float(np.sqrt(np.mean(first[:, 0] ** 2))) == pytest.approx(b0, rel=0.1)   # 1200 draws


def test_barometer_lag_is_first_order_with_its_time_constant():
    tau, dt = 0.05, 1e-3
    ps = _quiet(baro={"tau_s": tau}).to_array()
    p0, p1 = isa_pressure_pa(350.0), isa_pressure_pa(360.0)
    s = np.zeros(7)
    s[6] = p0
    z = np.zeros(17)
    out = []
    for _ in range(200):                       # a 10 m step in altitude at t = 0
        v, s = sensor_sample(ps, s, z, 360.0, 0.06, 0.0, FX, FZ, V, 0.0, dt)
        out.append(v[hil.IMU_P_ABS_PA])
    frac = (np.array(out) - p1) / (p0 - p1)
    n = np.arange(1, 201)
    np.testing.assert_allclose(frac, np.exp(-n * dt / tau), rtol=1e-9)
    assert frac[49] == pytest.approx(math.exp(-1.0), rel=1e-9)           # one time constant
    # the lagged pressure is what the pressure altitude reads
    assert isa_altitude_m(out[-1]) == pytest.approx(360.0 - 10.0 * math.exp(-200 * dt / tau), abs=1e-3)


def test_gps_latency_is_a_delay_line_of_latency_steps():
    """A climb starts at step 500 (0.5 s); a 10 Hz GPS with 0.1 s latency shows it first in
    the fix at 0.6 s, and every fix is the true state exactly 100 steps before."""
    sp = SensorParams().noiseless()
    su = SensorSuite(sp, 1000, GEO, _x())
    vd_true, fixes = [], {}
    for k in range(1200):
        mu = 0.0 if k < 500 else 0.05
        x = _x(h=350.0 + max(k - 500, 0) * 1e-3, mu=mu)
        vd_true.append(geodesy.velocity_ned(V, mu, GEO[2])[2])
        _, g = su.sample(k * 1000, x, FX, FZ, V)
        if g is not None:
            fixes[k] = g
    assert sorted(fixes) == list(range(0, 1200, 100))
    for k, g in fixes.items():
        assert g[hil.GPS_VD] == vd_true[max(k - 100, 0)]
    assert fixes[500][hil.GPS_VD] == 0.0 and fixes[600][hil.GPS_VD] < 0.0
    su = SensorSuite(dataclasses.replace(sp, gps=sp.gps.replace(rate_hz=7.0)), 1000, GEO, _x())
    got = [k for k in range(2001) if su.sample(k * 1000, _x(), FX, FZ, V)[1] is not None]
    assert got == [-(-round(n * 1e6 / 7) // 1000) for n in range(15)]   # 7 Hz on simulated time: 142/143 ms


# ---------------------------------------------------------------- determinism and parameters

def test_same_seed_same_frames_other_seed_other_noise_gps_rate_leaves_imu_alone():
    sc = dataclasses.replace(scenario.load(), duration_s=0.5)

    def fly(sp):
        sim = SimulatorCore(sc, protocol=Protocol.SENSORS, sensors=sp)
        out = []
        while not sim.done:
            out += sim.frames()
            c = hil.encode_hil_actuator_controls(sim.t_us, np.zeros(16), hil.MODE_ARMED_HIL, hil.FLAG_LOCKSTEP,
                                                 0, hil.AUTOPILOT_SYSID, hil.AUTOPILOT_COMPID)
            assert sim.frames() == sim.frames() and took(sim, c)
        return out

    a, b = fly(SensorParams(seed=7)), fly(SensorParams(seed=7))
    assert a == b
    c = fly(SensorParams(seed=8))
    assert len(c) == len(a) and c != a
    d = fly(dataclasses.replace(SensorParams(seed=7), gps=GpsParams(rate_hz=5.0)))
    imu = [hil.decode_hil_sensor(f, 1, 200)[2] for f in a if f[7] == hil.HIL_SENSOR.msgid]
    imu_d = [hil.decode_hil_sensor(f, 1, 200)[2] for f in d if f[7] == hil.HIL_SENSOR.msgid]
    assert len(d) == len(a) - 2 and np.array_equal(imu, imu_d)           # 3 fixes in 0.5 s, not 5
    # sequence numbers count every frame sent
    assert [f[4] for f in a[:300]] == [i & 0xFF for i in range(300)]


def test_sensor_params_bounds_noiseless_and_scenario_overrides(tmp_path):
    with pytest.raises(ParameterError):
        ImuParams(gyro_noise_density_rad_s_sqrt_hz=-1.0)
    with pytest.raises(ParameterError):
        BaroParams(tau_s=5.0)
    with pytest.raises(ParameterError):
        SensorParams(seed=-1)
    base = resources.files("sitl.scenarios").joinpath(scenario.DEFAULT_SCENARIO).read_text()
    path = tmp_path / "s.toml"
    path.write_text(base + "\n[sensors]\nseed = 5\n[sensors.imu]\ngyro_noise_density_rad_s_sqrt_hz = 0\n"
                    "[sensors.gps]\nrate_hz = 5.0\n")
    sc = scenario.load(path)
    assert sc.sensors.seed == 5 and sc.sensors.imu.gyro_noise_density_rad_s_sqrt_hz == 0.0
    assert sc.sensors.gps.rate_hz == 5.0 and sc.sensors.imu.accel_noise_density_m_s2_sqrt_hz > 0
    assert scenario.load().sensors == SensorParams()
    path.write_text(base + "\n[sensors]\nnoiseless = true\n[sensors.baro]\nnoise_pa = 2.0\n")
    sp = scenario.load(path).sensors
    assert sp.baro.noise_pa == 2.0 and sp == dataclasses.replace(SensorParams().noiseless(), baro=BaroParams(
        noise_pa=2.0, tau_s=0.0))
    for bad in ("[sensors.imu]\nnope = 1\n", "[sensors]\nseed = -3\n", "[sensors.gps]\nrate_hz = 1e4\n",
                "[sensors]\nwhat = 1\n", "[sensors]\nnoiseless = 1\n"):
        path.write_text(base + "\n" + bad)
        with pytest.raises(scenario.ScenarioError):
            scenario.load(path)
    # the run directory's config records the suite and reads it back
    sc2 = dataclasses.replace(sc, sensors=dataclasses.replace(SensorParams().noiseless(), seed=9))
    back = rundir.from_jsonable(scenario.Scenario, rundir.jsonable(sc2))
    assert back.sensors == sc2.sensors


# ---------------------------------------------------------------- the core's protocol contract

def test_sensors_mode_lockstep_and_real_time_exchange():
    sc = dataclasses.replace(scenario.load(), duration_s=0.4)
    sim = SimulatorCore(sc, protocol=Protocol.SENSORS)
    first = sim.frames()
    assert len(first) == 2 and first[0][7] == hil.HIL_GPS.msgid and first[1] == sim.state_frame()
    ap = (hil.AUTOPILOT_SYSID, hil.AUTOPILOT_COMPID)
    late = hil.encode_hil_actuator_controls(1000, np.zeros(16), hil.MODE_ARMED_HIL, 1, 0, *ap)
    assert not took(sim, late) and sim.last_drop is hil.Drop.STALE_TIME and sim.k == 0
    assert sim.frames() == first                                         # a re-send: same bytes
    ok = hil.encode_hil_actuator_controls(0, np.zeros(16), hil.MODE_ARMED_HIL, 1, 0, *ap)
    assert took(sim, ok) and sim.k == 1 and len(sim.frames()) == 1
    assert hil.decode_hil_sensor(sim.state_frame(), 1, 200)[1] == 1000
    # real time: the period is flown on the tick, a fix every 100 steps
    rt = SimulatorCore(sc, protocol=Protocol.SENSORS, lockstep=False)
    counts = []
    for _ in range(250):
        counts.append(len(rt.frames()))
        rt.advance_holding()
    assert [k for k, n in enumerate(counts) if n == 2] == [0, 100, 200]
    assert SimulatorCore(sc).frames() == [SimulatorCore(sc).state_frame()]   # state mode: one HIL_STATE
    with pytest.raises(ValueError):
        SimulatorCore(sc, protocol="telepathy")


# ---------------------------------------------------------------- the simulator process

@pytest.mark.e2e
def test_sim_process_streams_sensors_over_udp_to_a_stand_in_autopilot(tmp_path, procs, env):
    """``saucer-sitl sim --protocol sensors --gps-rate 5`` over real UDP, lockstep, against a
    stand-in autopilot that answers every HIL_SENSOR: one HIL_SENSOR per step, a HIL_GPS every
    0.2 s, the flight completes and the report says what was sent."""
    import json
    import socket
    import subprocess
    import time

    from conftest import cli

    ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ap.bind(("127.0.0.1", 0))
    ap.settimeout(1.0)
    port = ap.getsockname()[1]
    out = tmp_path / "run"
    sim = subprocess.Popen(cli("sim", "--hil", f"udpout:127.0.0.1:{port}", "--duration", "1", "--protocol",
                               "sensors", "--gps-rate", "5", "--out", str(out)),
                           stderr=subprocess.PIPE, text=True, env=env)
    procs.append(sim)
    sensor_t, gps_t = set(), set()
    deadline = time.monotonic() + 300                  # compile + 1000 steps, bounded
    try:
        while sim.poll() is None and time.monotonic() < deadline:
            try:
                data, addr = ap.recvfrom(2048)
            except TimeoutError:
                continue
            code, msgid, t, v = hil.decode_sensor_frame(data, hil.SIM_SYSID, hil.SIM_COMPID)
            assert code == hil.OK, code
            if msgid == hil.HIL_GPS.msgid:
                gps_t.add(t)
                continue
            sensor_t.add(t)
            reply = hil.encode_hil_actuator_controls(t, np.zeros(16), hil.MODE_ARMED_HIL, hil.FLAG_LOCKSTEP,
                                                     0, hil.AUTOPILOT_SYSID, hil.AUTOPILOT_COMPID)
            ap.sendto(reply, addr)
    finally:
        ap.close()
    _, err = sim.communicate(timeout=60)
    assert sim.returncode == 0, err
    assert "HIL_SENSOR each step (baro 50, mag 75, airspeed 100 Hz) and HIL_GPS at 5 Hz" in err
    assert sensor_t == {k * 1000 for k in range(1000)}
    assert gps_t == {k * 200_000 for k in range(5)}
    report = json.loads((out / "sim_report.json").read_text())
    assert report["protocol"] == "sensors" and report["steps"] == 1000 and report["sensors"]["gps_rate_hz"] == 5.0
