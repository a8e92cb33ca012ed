"""Sensors at their own rates (issue 21, item 3): the barometer, magnetometer and airspeed
sensor sampled at their datasheet rates on simulated time with ``fields_updated`` marking
what is new, the IMU every step, GPS at its rate; the INS fuses only new samples, the
health monitor counts only new samples, and the readings are recorded in sensors.parquet."""

from __future__ import annotations

import dataclasses
import json
import subprocess

import numpy as np
import pytest
from conftest import cli

from autopilot import ins
from autopilot.sensor_health import SensorHealth
from sitl import scenario
from sitl.history import SENSOR_COLUMNS, SENSOR_UNITS
from sitl.link import hil
from sitl.parameters import ParameterError
from sitl.sensor_failures import Failure, FailureType, FailureUnit, SensorFailures
from sitl.sensors import UPDATED_IMU, SensorParams, SensorSuite, due_us
from telemetry import rundir

GEO = scenario.load().geodesy.to_array()
FX, FZ, V = 0.5, -9.7, 22.0


def _x() -> np.ndarray:
    return np.array([350.0, 0.0, 0.06, 0.0, 0.0, 0.0])


def _samples(sp: SensorParams, period_us: int, n: int):
    su = SensorSuite(sp, period_us, GEO, _x())
    imus, fixes = [], []
    for k in range(n):
        x = _x()
        x[0] += 0.001 * k  # climbing: every sensor's truth moves
        imu, gps = su.sample(k * period_us, x, FX, FZ, V)
        imus.append(imu)
        fixes.append(gps)
    return np.array(imus), fixes


UNITS = {  # fields_updated bits, the fields they cover
    "baro": (hil.UPDATED_BARO, [hil.IMU_P_ABS_PA, hil.IMU_ALT_M, hil.IMU_TEMP_DEGC]),
    "mag": (hil.UPDATED_MAG, [hil.IMU_MX, hil.IMU_MY, hil.IMU_MZ]),
    "airspeed": (hil.UPDATED_DIFF_PRESSURE, [hil.IMU_P_DIFF_PA]),
}


def test_defaults_follow_the_datasheets_and_each_sensor_is_new_at_its_rate():
    sp = SensorParams()
    assert (sp.baro.rate_hz, sp.mag.rate_hz, sp.airspeed.rate_hz, sp.gps.rate_hz) == (50.0, 75.0, 100.0, 10.0)
    imu, fixes = _samples(sp, 1000, 2001)  # 0 to 2 s at 1 kHz
    fields = imu[:, hil.IMU_FIELDS].astype(np.int64)
    assert fields[0] == hil.UPDATED_ALL | hil.UPDATED_RESET and not (fields[1:] & hil.UPDATED_RESET).any()
    assert ((fields & UPDATED_IMU) == UPDATED_IMU).all()  # the IMU every step
    for name, rate in (("baro", 50.0), ("mag", 75.0), ("airspeed", 100.0)):
        bits, cols = UNITS[name]
        new = (fields & bits) == bits
        assert not ((fields & bits) & ~np.where(new, bits, 0)).any()  # all of a unit's bits or none
        k_new = np.flatnonzero(new)
        assert len(k_new) == int(2 * rate) + 1, name  # samples 0 .. 2 s inclusive
        want = [next(k for k in range(2001) if k * 1000 >= due_us(n, rate)) for n in range(len(k_new))]
        assert k_new.tolist() == want, name
        # held: a sample not new repeats the last new one exactly; a new one differs (noise)
        for k in range(1, 2001):
            same = np.array_equal(imu[k, cols], imu[k - 1, cols])
            assert same != bool(new[k]), (name, k)
    gaps = np.diff(np.flatnonzero((fields & hil.UPDATED_MAG) == hil.UPDATED_MAG))
    assert set(gaps.tolist()) == {13, 14} and abs(gaps.mean() - 1000 / 75) < 0.01  # 75 Hz on 1 ms steps
    assert [k for k, g in enumerate(fixes) if g is not None] == list(range(0, 2001, 100))


def test_rates_at_the_step_rate_are_the_sensors_of_before():
    """Every sensor at the step rate: every field new in every sample, and the same noise
    (the draws do not depend on the rates), so only the held fields differ."""
    fast = SensorParams()
    fast = dataclasses.replace(
        fast,
        baro=fast.baro.replace(rate_hz=1000.0),
        mag=fast.mag.replace(rate_hz=1000.0),
        airspeed=fast.airspeed.replace(rate_hz=1000.0),
    )
    imu_f, _ = _samples(fast, 1000, 300)
    imu_d, _ = _samples(SensorParams(), 1000, 300)
    assert (imu_f[1:, hil.IMU_FIELDS] == hil.UPDATED_ALL).all()
    np.testing.assert_array_equal(imu_f[:, : hil.IMU_MX], imu_d[:, : hil.IMU_MX])  # IMU: same draws
    baro_new = (imu_d[:, hil.IMU_FIELDS].astype(np.int64) & hil.UPDATED_BARO) == hil.UPDATED_BARO
    np.testing.assert_array_equal(imu_f[baro_new, hil.IMU_P_ABS_PA], imu_d[baro_new, hil.IMU_P_ABS_PA])


def test_a_rate_above_the_step_rate_is_every_step_and_one_below_10_hz_is_refused():
    """At 40 Hz (25 ms steps) the 50 Hz barometer, 75 Hz magnetometer and 100 Hz airspeed
    sensor are new in every HIL_SENSOR (one a step carries at most one sample of each); the
    10 Hz GPS keeps its rate."""
    suite = SensorSuite(SensorParams(), 25000, GEO, _x())
    assert (suite.params.baro.rate_hz, suite.params.mag.rate_hz, suite.params.airspeed.rate_hz) == (40.0,) * 3
    assert suite.params.gps.rate_hz == 10.0
    imu, fixes = _samples(SensorParams(), 25000, 81)
    assert (imu[1:, hil.IMU_FIELDS] == hil.UPDATED_ALL).all()
    assert [k for k, g in enumerate(fixes) if g is not None] == list(range(0, 81, 4))
    with pytest.raises(ParameterError, match="outside"):
        SensorParams().baro.replace(rate_hz=5.0)  # below 10 Hz: the health monitor's 0.2 s timeout


def test_a_flight_slower_than_its_sensors_flies(tmp_path, env):
    """``fly --rate 80`` in sensors mode: below the airspeed sensor's 100 Hz, not an error (the
    airspeed sensor is new every step; 50 Hz is too slow for the paper's law even from HIL_STATE)."""
    r = subprocess.run(cli("fly", "--in-process", "--protocol", "sensors", "--rate", "80", "--duration", "5",
                           "--json", "--quiet", "--out", str(tmp_path / "run")),
                       capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert not json.loads(r.stdout)["diverged"]


@pytest.mark.parametrize(
    "text, msg",
    [
        ("[sensors]\nmag_rate_hz = 5\n", "sensors.mag"),
        ("[sensors]\nairspeed_rate_hz = 50\n[sensors.airspeed]\nrate_hz = 60\n", "give the rate once"),
        ("[sensors.gps]\nrate_hz = 1001\n", "sensors.gps"),
        ('[sensors]\nbaro_rate_hz = "fast"\n', "must be a finite number"),
    ],
)
def test_a_bad_rate_in_the_scenario_exits_2(tmp_path, env, text, msg):
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    r = subprocess.run(
        cli("fly", "--in-process", "--protocol", "sensors", "--scenario", str(bad)),
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert r.returncode == 2 and msg in r.stderr, r.stderr


def test_scenario_rate_keys_set_the_blocks():
    sc = scenario.from_dict({"sensors": {"baro_rate_hz": 25, "gps_rate_hz": 5, "mag": {"rate_hz": 100}}})
    assert (sc.sensors.baro.rate_hz, sc.sensors.gps.rate_hz, sc.sensors.mag.rate_hz) == (25.0, 5.0, 100.0)


def _aligned_ins():
    p = ins.INSParams().to_array()
    imu = np.zeros(hil.N_IMU)
    imu[hil.IMU_AX], imu[hil.IMU_AZ] = FX, FZ
    imu[hil.IMU_ALT_M] = 350.0
    imu[hil.IMU_FIELDS] = hil.UPDATED_ALL
    s, _ = ins.ins_imu(p, np.zeros(ins.N_STATE), imu, 9.80665, V, 1e-3)
    return p, s, imu


def test_the_ins_fuses_the_barometer_only_when_its_bits_say_new():
    p, s, imu = _aligned_ins()
    held = imu.copy()
    held[hil.IMU_ALT_M] = 360.0  # 10 m off: fused, it would pull the estimate up
    held[hil.IMU_FIELDS] = UPDATED_IMU
    imu_only = imu.copy()
    imu_only[hil.IMU_FIELDS] = UPDATED_IMU
    a, _ = ins.ins_imu(p, s, held, 9.80665, V, 1e-3)
    b, _ = ins.ins_imu(p, s, imu_only, 9.80665, V, 1e-3)
    np.testing.assert_array_equal(a[: ins.S_K + 1], b[: ins.S_K + 1])  # the held altitude is not read
    held[hil.IMU_FIELDS] = hil.UPDATED_ALL
    c, _ = ins.ins_imu(p, s, held, 9.80665, V, 1e-3)
    assert c[ins.X_H] + c[ins.X_BB] > b[ins.X_H] + b[ins.X_BB] + 0.1  # new: fused


def test_held_samples_are_not_counted_as_stuck():
    """A 50 Hz barometer held in 19 frames of 20 for 5 s: never stuck (only new samples are
    compared); the same value sent as new 100 times is."""
    h = SensorHealth()
    s, p = np.zeros(ins.N_STATE), np.zeros(17)  # INS not initialised: no innovation gate
    imu, _ = _samples(SensorParams(), 1000, 5000)
    for k, v in enumerate(imu):
        h.on_sample(k * 1000, v, s, p)
    assert h.noisy["baro"] and h.reason["baro"] is None and h.events == []
    for k in range(5000, 5000 + 100 * 20 + 1):
        v = imu[-1].copy()
        v[hil.IMU_FIELDS] = hil.UPDATED_ALL if k % 20 == 0 else UPDATED_IMU
        h.on_sample(k * 1000, v, s, p)
    assert h.reason["baro"] == "stuck" and h.reason["mag"] == "stuck"


def test_a_failure_holds_what_it_reported_between_samples():
    """WRONG on a 50 Hz barometer: the frames between two samples carry the wrong value held
    (bits clear), not the healthy one."""
    m = SensorFailures((Failure(0.0, FailureUnit.BARO, FailureType.WRONG),))
    imu, _ = _samples(SensorParams(), 1000, 60)
    out = []
    for k, v in enumerate(imu):
        m.engaged(k * 1000)
        out.append(m.apply(k * 1000, v, None)[0])
    out = np.array(out)
    np.testing.assert_array_equal(out[:, hil.IMU_FIELDS], imu[:, hil.IMU_FIELDS])
    assert np.allclose(out[:, hil.IMU_P_ABS_PA], imu[:, hil.IMU_P_ABS_PA] - 240.0)


def test_the_run_directory_records_the_sensors_with_units(tmp_path, env):
    out = tmp_path / "run"
    r = subprocess.run(
        cli("fly", "--in-process", "--protocol", "sensors", "--duration", "1", "--json", "--quiet", "--out", str(out)),
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    cols, rows, units = rundir.read_sensors(out)
    assert tuple(cols) == SENSOR_COLUMNS and units == SENSOR_UNITS
    assert units["abs_pressure_pa"] == "Pa" and units["xgyro_rad_s"] == "rad/s" and units["xmag_gauss"] == "gauss"
    assert len(rows) == 1001  # steps 0 .. 1000 of 1 s at 1 kHz
    c = {n: rows[:, i] for i, n in enumerate(cols)}
    np.testing.assert_allclose(c["t_s"], np.arange(1001) * 1e-3)
    f = c["fields_updated"].astype(np.int64)
    assert np.count_nonzero((f & hil.UPDATED_BARO) == hil.UPDATED_BARO) == 51
    assert np.count_nonzero((f & hil.UPDATED_MAG) == hil.UPDATED_MAG) == 76
    assert np.count_nonzero(f & hil.UPDATED_DIFF_PRESSURE) == 101
    assert np.count_nonzero(c["gps_new"]) == 11 and np.isfinite(c["gps_alt_m"]).all()
    assert abs(np.median(c["pressure_alt_m"]) - 350.0) < 2.0 and -13.0 < np.median(c["zacc_m_s2"]) < -8.0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["protocol"] == "sensors"
    state = tmp_path / "state"
    r = subprocess.run(
        cli("fly", "--in-process", "--duration", "1", "--json", "--quiet", "--out", str(state)),
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert r.returncode == 0 and rundir.read_sensors(state) is None and not (state / "sensors.parquet").exists()


@pytest.mark.e2e
def test_two_process_flight_streams_the_sensors_history(tmp_path, env):
    out = tmp_path / "run"
    r = subprocess.run(
        cli("fly", "--protocol", "sensors", "--duration", "2", "--json", "--quiet", "--no-gcs", "--out", str(out)),
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert not (out / "sensors.arrows").exists()  # consolidated at the clean end
    cols, rows, _ = rundir.read_sensors(out)
    assert len(rows) == 2001 and rows[-1, 0] == pytest.approx(2.0)
    f = rows[:, cols.index("fields_updated")].astype(np.int64)
    assert np.count_nonzero((f & hil.UPDATED_BARO) == hil.UPDATED_BARO) == 101
