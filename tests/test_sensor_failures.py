"""Sensor failures (issue 21, item 2): the failure model of sitl.sensor_failures (each
FAILURE_TYPE does what it says, seeded), the [[failures]] timeline and its errors, the INS's
health monitor (autopilot.sensor_health), MAV_CMD_INJECT_FAILURE through the ground-station
link, a flight with GPS off for 10 s, and the live path over real sockets."""

import dataclasses
import json
import math
import queue
import subprocess
import threading
import time

import numpy as np
import pytest
from conftest import cli
from gcs_rig import Rig
from pymavlink.dialects.v20 import common as mav

from autopilot.sensor_health import ALL_BITS, SENSOR_BIT, SensorHealth
from sitl import scenario
from sitl import sensor_failures as sf
from sitl.flight import launcher
from sitl.flight.in_process import fly
from sitl.link import hil
from sitl.sensor_failures import Failure, FailureType, FailureUnit, SensorFailures

T_US = 1000  # 1 kHz


def _imu(k: int) -> np.ndarray:
    """A HIL_SENSOR vector that changes every sample (k-dependent), every field new."""
    v = (
        0.1 * np.arange(hil.N_IMU, dtype=np.float64)
        + 0.001 * k
        + 1e-2 * np.random.default_rng(k).standard_normal(hil.N_IMU)
    )
    v[hil.IMU_P_ABS_PA] = 97000.0 + 0.01 * k
    v[hil.IMU_FIELDS] = hil.UPDATED_ALL
    return v


def _gps(k: int) -> np.ndarray:
    g = np.array([47.0 + 1e-7 * k, 8.5, 350.0 + 0.01 * k, 22.0, 0.0, -0.1 * k, 2.1, 3.2, 3.0, 12.0])
    return g


def _run(f: Failure, n: int = 3000, seed: int = 0, gps_every: int = 100):
    """Readings of n steps with ``f`` in force from t_s: (imu rows, gps rows or None)."""
    m = SensorFailures((f,), seed)
    imus, gpss = [], []
    for k in range(n):
        t = k * T_US
        g = _gps(k) if k % gps_every == 0 else None
        if m.engaged(t):
            i2, g2 = m.apply(t, _imu(k), g)
        else:
            i2, g2 = _imu(k), g
        imus.append(i2)
        gpss.append(g2)
    return np.array(imus), gpss, m


def test_off_clears_the_fields_updated_bits_and_gps_off_sends_no_fix():
    imu, gps, m = _run(Failure(1.0, FailureUnit.BARO, FailureType.OFF, duration_s=1.0))
    bits = imu[:, hil.IMU_FIELDS].astype(int)
    assert all(b & hil.UPDATED_BARO for b in bits[:1000]) and all(b & hil.UPDATED_BARO for b in bits[2000:])
    assert not any(b & hil.UPDATED_BARO for b in bits[1000:2000])
    assert all(b & hil.UPDATED_GYRO for b in bits)  # the other sensors are untouched
    assert np.all(imu[1000:2000, hil.IMU_P_ABS_PA] == imu[1000, hil.IMU_P_ABS_PA])
    assert [e["event"] for e in m.log] == ["start", "end"] and m.log[1]["t_s"] == 2.0
    _, gps, _ = _run(Failure(1.0, FailureUnit.GPS, FailureType.OFF, duration_s=0.5))
    sent = [k for k, g in enumerate(gps) if g is not None]
    assert sent == [k for k in range(0, 3000, 100) if not 1000 <= k < 1500]


def test_stuck_repeats_the_onset_value_as_new():
    imu, _, _ = _run(Failure(1.0, FailureUnit.GYRO, FailureType.STUCK))
    assert np.all(imu[1000:, hil.IMU_GX : hil.IMU_GX + 3] == _imu(1000)[hil.IMU_GX : hil.IMU_GX + 3])
    assert all(int(b) & hil.UPDATED_GYRO for b in imu[:, hil.IMU_FIELDS])
    assert np.all(imu[:1000, hil.IMU_GX] == [_imu(k)[hil.IMU_GX] for k in range(1000)])
    _, gps, _ = _run(Failure(1.0, FailureUnit.GPS, FailureType.STUCK))
    assert all(np.array_equal(g, _gps(1000)) for g in gps[1000::100])


def test_garbage_is_uniform_over_the_range_seeded():
    a, _, _ = _run(Failure(0.0, FailureUnit.ACCEL, FailureType.GARBAGE), seed=3)
    b, _, _ = _run(Failure(0.0, FailureUnit.ACCEL, FailureType.GARBAGE), seed=3)
    c, _, _ = _run(Failure(0.0, FailureUnit.ACCEL, FailureType.GARBAGE), seed=4)
    x = a[:, hil.IMU_AX : hil.IMU_AX + 3]
    lo, hi = sf.GARBAGE_RANGE[FailureUnit.ACCEL]
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert x.min() >= lo and x.max() <= hi and abs(x.mean()) < 0.05 * hi and x.std() > 0.5 * hi
    baro, _, _ = _run(Failure(0.0, FailureUnit.BARO, FailureType.GARBAGE))
    p = baro[:, hil.IMU_P_ABS_PA]  # the pressure altitude is that of the garbage pressure
    assert np.allclose(baro[:, hil.IMU_ALT_M], [float(sf.isa_altitude_m(v)) for v in p])
    assert hil.check_sensor(baro[-1]) is None and hil.check_sensor(a[-1]) is None  # still a valid frame
    _, gps, _ = _run(Failure(0.0, FailureUnit.GPS, FailureType.GARBAGE))
    assert all(hil.check_gps(g) is None for g in gps if g is not None)


def test_wrong_is_scaled_and_offset():
    imu, _, _ = _run(Failure(0.0, FailureUnit.AIRSPEED, FailureType.WRONG), n=10)
    assert imu[5, hil.IMU_P_DIFF_PA] == 0.5 * _imu(5)[hil.IMU_P_DIFF_PA]
    imu, _, _ = _run(Failure(0.0, FailureUnit.GYRO, FailureType.WRONG, scale=2.0, offset=-1.0), n=10)
    assert np.array_equal(imu[5, hil.IMU_GX : hil.IMU_GX + 3], 2.0 * _imu(5)[hil.IMU_GX : hil.IMU_GX + 3] - 1.0)


def test_slow_publishes_one_sample_in_n_and_delayed_the_samples_of_delay_ago():
    imu, _, _ = _run(Failure(1.0, FailureUnit.MAG, FailureType.SLOW, slow_factor=4), n=1100)
    new = [k for k in range(1000, 1100) if int(imu[k, hil.IMU_FIELDS]) & hil.UPDATED_MAG]
    assert new == list(range(1000, 1100, 4))
    imu, _, _ = _run(Failure(1.0, FailureUnit.ACCEL, FailureType.DELAYED, delay_s=0.2), n=2000)
    ax = imu[:, hil.IMU_AX]
    assert np.all(ax[1000:1200] == _imu(1000)[hil.IMU_AX])  # the onset's, until 0.2 s passed
    assert np.array_equal(ax[1200:], [_imu(k - 200)[hil.IMU_AX] for k in range(1200, 2000)])
    _, gps, _ = _run(Failure(1.0, FailureUnit.GPS, FailureType.DELAYED, delay_s=0.5), n=3000)
    assert np.array_equal(gps[2000], _gps(1500)) and np.array_equal(gps[1200], _gps(1000))


def test_intermittent_drops_a_seeded_fraction():
    a, _, _ = _run(Failure(0.0, FailureUnit.BARO, FailureType.INTERMITTENT, drop_probability=0.3), n=20000, seed=1)
    b, _, _ = _run(Failure(0.0, FailureUnit.BARO, FailureType.INTERMITTENT, drop_probability=0.3), n=20000, seed=1)
    dropped = np.mean([not int(x) & hil.UPDATED_BARO for x in a[:, hil.IMU_FIELDS]])
    assert np.array_equal(a, b) and abs(dropped - 0.3) < 0.02


def test_ok_and_a_command_end_a_failure_and_bad_commands_are_refused():
    m = SensorFailures()
    assert m.inject(FailureUnit.GPS, FailureType.OFF, 0) is None
    assert m.engaged(5000) and FailureUnit.GPS in m.active
    assert m.inject(FailureUnit.GPS, FailureType.OK) is None
    assert not m.engaged(6000)
    assert "instance" in m.inject(FailureUnit.GPS, FailureType.OFF, 2)
    assert m.inject(101, FailureType.OFF) is not None  # FAILURE_UNIT_SYSTEM_BATTERY: not a sensor
    assert m.inject(FailureUnit.GPS, 99) is not None


def test_inject_command_round_trips_and_other_frames_are_not_commands():
    frame = sf.encode_inject(
        FailureUnit.BARO,
        FailureType.STUCK,
        1,
        7,
        hil.AUTOPILOT_SYSID,
        hil.AUTOPILOT_COMPID,
        hil.SIM_SYSID,
        hil.SIM_COMPID,
    )
    parsed = mav.MAVLink(None).parse_char(frame)  # pymavlink reads the same frame
    assert parsed.command == 420 and parsed.param1 == FailureUnit.BARO and parsed.param2 == FailureType.STUCK
    assert sf.decode_inject(frame, hil.AUTOPILOT_SYSID, hil.AUTOPILOT_COMPID) == (
        FailureUnit.BARO,
        FailureType.STUCK,
        1,
    )
    assert sf.decode_inject(frame, 99, hil.AUTOPILOT_COMPID) is None  # not from the autopilot
    bad = bytearray(frame)
    bad[12] ^= 1
    assert sf.decode_inject(bytes(bad), hil.AUTOPILOT_SYSID, hil.AUTOPILOT_COMPID) is None  # CRC


@pytest.mark.parametrize(
    "row, msg",
    [
        ({"t": 1.0, "unit": "motor", "type": "off"}, "unit must be one of gyro, accel, mag, baro, gps, airspeed"),
        ({"t": 1.0, "unit": "gps", "type": "broken"}, "type must be one of ok, off, stuck"),
        ({"unit": "gps", "type": "off"}, "needs t_s (or t)"),
        ({"t": 1.0, "unit": "gps", "type": "off", "instance": 2}, "instance must be 0 (all) or 1"),
        ({"t": 1.0, "unit": "gps", "type": "off", "duration_s": 0}, "duration_s must be > 0"),
        ({"t": 1.0, "unit": "gps", "type": "off", "colour": 1}, "unknown key(s) colour"),
    ],
)
def test_timeline_errors_name_the_entry_and_key(row, msg):
    with pytest.raises(scenario.ScenarioError, match=r"failures\[0\]"):
        scenario.from_dict({"failures": [row]})
    with pytest.raises(ValueError) as exc:
        sf.parse_failures([row])
    assert msg in str(exc.value)


def test_timeline_parses_sorted_with_t_or_t_s():
    sc = scenario.from_dict(
        {
            "failures": [
                {"t": 30.0, "unit": "gps", "type": "off", "duration_s": 10},
                {"t_s": 5.0, "unit": "BARO", "type": "stuck"},
            ]
        }
    )
    assert [(f.t_s, f.unit, f.type, f.duration_s) for f in sc.failures] == [
        (5.0, FailureUnit.BARO, FailureType.STUCK, math.inf),
        (30.0, FailureUnit.GPS, FailureType.OFF, 10.0),
    ]
    assert scenario.load().failures == ()


def test_a_bad_timeline_and_state_mode_are_usage_errors(tmp_path, env):
    bad = tmp_path / "bad.toml"
    bad.write_text('[[failures]]\nt = 1.0\nunit = "gps"\ntype = "broken"\n')
    r = subprocess.run(
        cli("fly", "--in-process", "--scenario", str(bad)), capture_output=True, text=True, env=env, timeout=120
    )
    assert r.returncode == 2 and "failures[0].type must be one of" in r.stderr
    good = tmp_path / "good.toml"
    good.write_text('[[failures]]\nt = 1.0\nunit = "gps"\ntype = "off"\n')
    r = subprocess.run(
        cli("fly", "--in-process", "--scenario", str(good)), capture_output=True, text=True, env=env, timeout=120
    )
    assert r.returncode == 2 and "--protocol sensors" in r.stderr


def test_health_monitor_times_out_detects_stuck_and_recovers():
    h = SensorHealth()
    s = np.zeros(400)  # an INS not yet initialised: no innovation gating
    p = np.zeros(17)
    for k in range(400):
        v = _imu(k)
        v[hil.IMU_FIELDS] = hil.UPDATED_ALL
        if k >= 100:
            v[hil.IMU_FIELDS] = hil.UPDATED_ALL & ~hil.UPDATED_DIFF_PRESSURE  # airspeed off at 0.1 s
        if k >= 200:
            v[hil.IMU_GX : hil.IMU_GX + 3] = 1.0  # gyro stuck at 0.2 s (its noise seen before)
        h.on_sample(k * T_US, v, s, p)
    assert h.reason["airspeed"] == "off" and h.reason["gyro"] == "stuck"
    assert h.health_bits() == ALL_BITS & ~SENSOR_BIT["airspeed"] & ~SENSOR_BIT["gyro"]
    assert [e["unit"] for e in h.events] == ["gyro", "airspeed"]
    assert abs(h.events[0]["t_s"] - 0.300) < 1e-9  # 100 equal samples after the first
    for k in range(400, 1500):
        h.on_sample(k * T_US, _imu(k), s, p)
    assert h.health_bits() == ALL_BITS and [e["healthy"] for e in h.events[2:]] == [True, True]


def test_inject_failure_command_is_acked_forwarded_and_refused_with_reasons():
    """MAV_CMD_INJECT_FAILURE through the ground-station core: ACCEPTED and an event in
    sensors mode; UNSUPPORTED in state mode and for a unit that is not a sensor; DENIED for an
    instance we lack; SYS_STATUS carries the health bits."""
    from autopilot.core import AutopilotCore
    from sitl.simulator import SimulatorCore

    sc = dataclasses.replace(scenario.load(), duration_s=1.0)
    rig = Rig(sc=sc)
    rig.core = AutopilotCore(rig.params, sc, protocol="sensors")
    rig.sim = SimulatorCore(sc, protocol="sensors")
    for _ in range(10):  # a few steps so that the snapshot has a state
        for frame in rig.sim.frames():
            reply = rig.core.receive(frame)
        rig.sim.receive(reply)

    def ask(p1, p2, p3):
        rig.gcs.receive_datagram(
            0,
            rig.clients[0].command_long_encode(1, 1, 420, 0, p1, p2, p3, 0, 0, 0, 0).pack(rig.clients[0]),
            rig.addrs[0],
            rig.now,
            rig.snap(),
        )
        acks = []
        for _, buf, _ in rig.gcs.datagrams_to_send(1000):
            for m in rig.parsers[0].parse_buffer(buf) or []:
                if m.get_type() == "COMMAND_ACK":
                    acks.append(m.result)
        return acks

    assert ask(FailureUnit.GPS, FailureType.OFF, 0) == [mav.MAV_RESULT_ACCEPTED]
    ev = rig.gcs.next_event()
    assert (ev.unit, ev.type, ev.instance) == (FailureUnit.GPS, FailureType.OFF, 0)
    assert ask(101, FailureType.OFF, 0) == [mav.MAV_RESULT_UNSUPPORTED]
    assert ask(FailureUnit.GPS, FailureType.OFF, 3) == [mav.MAV_RESULT_DENIED]
    assert ask(FailureUnit.GPS, FailureType.OFF, 0.5) == [mav.MAV_RESULT_DENIED]  # not a whole number
    # the forwarded frame reaches the simulator core and takes effect
    rig.core.to_simulator(
        sf.encode_inject(
            ev.unit, ev.type, ev.instance, 0, rig.core.sysid, rig.core.compid, rig.core.sim_sysid, rig.core.sim_compid
        )
    )
    for frame in rig.core.datagrams_to_send():
        rig.sim.receive(frame)
    assert rig.sim.failures.engaged(rig.sim.t_us) and sum(rig.sim.rejected.values()) == 0
    rig2 = Rig(sc=sc)  # state mode: nothing to fail
    rig2.gcs.receive_datagram(
        0,
        rig2.clients[0].command_long_encode(1, 1, 420, 0, 5, 1, 0, 0, 0, 0, 0).pack(rig2.clients[0]),
        rig2.addrs[0],
        rig2.now,
        rig2.snap(),
    )
    results = [
        m.result
        for _, buf, _ in rig2.gcs.datagrams_to_send(1000)
        for m in rig2.parsers[0].parse_buffer(buf) or []
        if m.get_type() == "COMMAND_ACK"
    ]
    assert results == [mav.MAV_RESULT_UNSUPPORTED]


def _gps_off_flight():
    sc = dataclasses.replace(
        scenario.load(),
        duration_s=20.0,
        failures=sf.parse_failures([{"t": 5.0, "unit": "gps", "type": "off", "duration_s": 10}]),
    )
    return fly(sc, protocol="sensors")


@pytest.mark.e2e
def test_gps_off_for_10_s_is_reported_and_the_band_holds():
    """The paper's law from raw sensors, GPS off from 5 to 15 s: the INS reports the loss
    within 0.5 s and the return within RECOVER_S + a fix, flies on baro and IMU, and the
    altitude stays in the paper's band (measured: the same as without the failure to 1 mm)."""
    r = _gps_off_flight()
    det = r.failures["detected"]["events"]
    assert [(e["unit"], e["healthy"]) for e in det] == [("gps", False), ("gps", True)]
    assert 5.4 < det[0]["t_s"] <= 5.6 and "height from baro" in det[0]["text"]
    assert 15.0 < det[1]["t_s"] < 16.2
    assert [e["event"] for e in r.failures["injected"]["events"]] == ["start", "end"]
    assert not r.metrics["diverged"] and r.metrics["max_abs_error_m"] < 0.2
    assert r.failures["detected"]["gated"] == {"baro": 0, "gps": 0}


@pytest.mark.e2e
def test_gps_off_injected_live_from_pymavlink_in_a_real_time_flight(tmp_path, procs, env):
    """Two processes, real time, sensors mode; a pymavlink ground station sends COMMAND_LONG
    420 (GPS off) then (GPS ok) over UDP: ACCEPTED, forwarded on the HIL link, applied by the
    simulator, the INS reports it (STATUSTEXT, SYS_STATUS health), and failures.json says when."""
    from pymavlink import mavutil

    duration = 25.0
    port = launcher.free_udp_port()
    out = tmp_path / "run"
    fly_p = subprocess.Popen(
        cli(
            "fly",
            "--real-time",
            "--protocol",
            "sensors",
            "--duration",
            repr(duration),
            "--out",
            str(out),
            "--json",
            "--gcs",
            f"udpout:127.0.0.1:{port}",
        ),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=tmp_path,
    )
    procs.append(fly_p)
    started: queue.Queue = queue.Queue()
    err: list[str] = []

    def read_err():
        for line in fly_p.stderr:
            err.append(line)
            if line.startswith("sim: HIL link"):
                started.put(time.monotonic())

    threading.Thread(target=read_err, daemon=True).start()
    try:
        t0 = started.get(timeout=300)
    except queue.Empty:
        raise AssertionError("the flight never started:\n" + "".join(err[-30:])) from None
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    try:
        assert gcs.wait_heartbeat(timeout=30) is not None
        time.sleep(max(0.0, t0 + 4.0 - time.monotonic()))

        texts: list[str] = []  # every STATUSTEXT seen

        def recv(types, timeout):
            m = gcs.recv_match(type=[*types, "STATUSTEXT"], blocking=True, timeout=timeout)
            if m is not None and m.get_type() == "STATUSTEXT":
                texts.append(m.text)
            return m

        def command(unit, ftype):
            gcs.mav.command_long_send(1, 1, mav.MAV_CMD_INJECT_FAILURE, 0, unit, ftype, 0, 0, 0, 0, 0)
            end = time.monotonic() + 10
            while time.monotonic() < end:
                m = recv(["COMMAND_ACK"], 1)
                if m is not None and m.get_type() == "COMMAND_ACK" and m.command == 420:
                    assert m.result == mav.MAV_RESULT_ACCEPTED
                    return
            raise AssertionError("no COMMAND_ACK")

        def until_gps_health(healthy: bool, timeout=15.0):
            end = time.monotonic() + timeout
            while time.monotonic() < end:
                m = recv(["SYS_STATUS"], 1)
                if (
                    m is not None
                    and m.get_type() == "SYS_STATUS"
                    and bool(m.onboard_control_sensors_health & mav.MAV_SYS_STATUS_SENSOR_GPS) == healthy
                ):
                    return
            raise AssertionError(f"SYS_STATUS GPS health {healthy} not seen; texts: {texts}")

        command(FailureUnit.GPS, FailureType.OFF)
        until_gps_health(False)
        command(FailureUnit.GPS, FailureType.OK)
        until_gps_health(True)
        assert any("failure injected: gps off" in t for t in texts), texts
        assert any(t.startswith("gps unhealthy at t=") for t in texts), texts
    finally:
        gcs.close()
    stdout, _ = fly_p.communicate(timeout=duration + 120)
    assert fly_p.returncode == 0, "".join(err[-40:])
    summary = json.loads(stdout)
    assert not summary["diverged"] and summary["max_abs_error_after_20s_m"] < 0.2
    failures = json.loads((out / "failures.json").read_text())
    inj = [(e["unit"], e["type"], e["event"], e["source"]) for e in failures["injected"]["events"]]
    assert inj == [("gps", "off", "start", "command"), ("gps", "off", "end", "command"), ("gps", "ok", "ok", "command")]
    det = [(e["unit"], e["healthy"]) for e in failures["detected"]["events"]]
    assert det == [("gps", False), ("gps", True)]
    t_off = failures["injected"]["events"][0]["t_s"]
    assert 0.4 < failures["detected"]["events"][0]["t_s"] - t_off <= 0.6
    events = json.loads((out / "gcs_events.json").read_text())
    assert [e["event"] for e in events] == ["inject_failure", "inject_failure"]
