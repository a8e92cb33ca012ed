"""Our simulator as PX4 v1.14 SITL's simulator (sitl/px4/sim_link.py, sitl/link/tcp_link.py,
sitl/px4/airframe.py, sitl/px4/sim_process.py): the link core with literal frames, the channel
map read from the real airframe files, and (e2e) the real PX4 binary flying our ``sim``.

The PX4 package: ``$SAUCER_PX4_DIR``, else ``<repo>/../shared/px4-sitl-v1.14.0``; the tests
that need it skip, saying so, only when it is absent.
"""

from __future__ import annotations

import json
import math
import os
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sitl import geodesy, scenario
from sitl.link import endpoints, hil
from sitl.px4 import airframe
from sitl.px4.airframe import Px4ChannelMap, channel_map, px4_channel_map
from sitl.px4.paths import bin_dir, gcs_port, px4_dir, sim_port
from sitl.px4.sim_link import MODE_ARMED, Px4SimLink, restamp
from sitl.px4.ulog import read_estimates
from sitl.sensors import SensorSuite, isa_density_kg_m3

PX4 = px4_dir()
needs_px4 = pytest.mark.skipif(not (PX4 / "bin" / "px4").exists(),
                               reason=f"PX4 SITL package not found at {PX4} (set SAUCER_PX4_DIR)")
PX4_SYSID, PX4_COMPID = 11, 1          # PX4 instance 10: MAV_SYS_ID = instance + 1 (rcS)
_dec = mavlink2.MAVLink(None)


def px4_frame(msg, sysid=PX4_SYSID, compid=PX4_COMPID) -> bytes:
    """A frame as PX4's simulator_mavlink sends it (pymavlink packs it, not our codec)."""
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return bytes(msg.pack(mav))


def reply(t_us: int, controls=None, armed=False) -> bytes:
    """PX4's HIL_ACTUATOR_CONTROLS (SimulatorMavlink::actuator_controls_from_outputs): mode 1
    (custom) | 128 when armed, flags 1 (lockstep)."""
    c = [0.0] * 16 if controls is None else list(controls)
    return px4_frame(mavlink2.MAVLink_hil_actuator_controls_message(t_us, c, 1 | (MODE_ARMED if armed else 0), 1))


def interval_request(interval_us: float = 5000.0) -> bytes:
    """PX4's request_hil_state_quaternion: COMMAND_LONG 511, param1 115, param2 5000."""
    return px4_frame(mavlink2.MAVLink_command_long_message(0, 0, 511, 0, 115, interval_us, 0, 0, 0, 0, 0))


def decode(frames):
    return [_dec.decode(bytearray(f)) for f in frames]


def fixed_map() -> Px4ChannelMap:
    """Airframe 1030's map, as the hand check found it (the real files are read below)."""
    return Px4ChannelMap(elevator=7, elevator_sign=-1.0, throttle=4)


@pytest.fixture(scope="module")
def sc():
    return scenario.load().with_rate(250.0)


def run_steps(link: Px4SimLink, n: int, answer: bool = True, armed: bool = False, controls=None) -> list:
    """``n`` lockstep steps: each step's frames taken, PX4's reply to its HIL_SENSOR fed back."""
    out = []
    for _ in range(n):
        fr = link.frames()
        out.append(fr)
        if answer:
            assert link.receive(reply(link.wire_us, controls, armed))
            assert link.answered
        link.step()
    return out


# ------------------------------------------------------------------ the link core, literal frames

def test_first_step_frames_and_time(sc):
    link = Px4SimLink(sc, fixed_map())
    msgs = decode(link.frames())
    assert [m.get_type() for m in msgs] == ["HEARTBEAT", "HIL_GPS", "HIL_SENSOR"]
    hb, gps, sens = msgs
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 200)
    assert (hb.type, hb.autopilot) == (mavlink2.MAV_TYPE_GENERIC, mavlink2.MAV_AUTOPILOT_INVALID)
    assert sens.time_usec == gps.time_usec == 4000            # one period: never 0
    assert sens.id == 0 and gps.id == 0                       # id 0 drives PX4's lockstep
    assert link.frames() == link.frames()                     # same bytes when asked again


def test_fields_updated_as_px4_reads_them(sc):
    """SimulatorMavlink.hpp SensorSource masks: every one set every sample; RESET (not read by
    PX4) only on the very first HIL_SENSOR of the connection."""
    masks = {"ACCEL": 0b111, "GYRO": 0b111000, "MAG": 0b111000000, "BARO": 0b1101000000000,
             "DIFF_PRESS": 0b10000000000}
    link = Px4SimLink(sc, fixed_map())
    sensors = [m for fr in run_steps(link, 5) for m in decode(fr) if m.get_type() == "HIL_SENSOR"]
    assert sensors[0].fields_updated == 0x1FFF | 1 << 31
    assert all(s.fields_updated == 0x1FFF for s in sensors[1:])
    for s in sensors:
        assert all(s.fields_updated & m == m for m in masks.values())


def test_the_free_run_step_that_hears_the_first_reply_is_not_a_stall(sc):
    # PX4's first reply answers an earlier step, late (a loaded machine): the step it came in
    # was paced on the wall clock, not waited for, so going on without its reply is no stall
    link = Px4SimLink(sc, fixed_map())
    link.frames()
    link.step()
    link.frames()                                            # 8000, sent in the free run
    assert link.receive(reply(4000)) and link.lockstep_ready and not link.answered
    link.step()
    assert link.report()["reply_stalls"] == 0
    link.frames()                                            # 12000, sent in lockstep: waited for
    link.step()
    assert link.report()["reply_stalls"] == 1


def test_lockstep_waits_for_the_reply_echoing_the_step(sc):
    link = Px4SimLink(sc, fixed_map())
    assert not link.lockstep_ready
    link.frames()
    link.step()                                              # free run: PX4 not answering yet
    link.frames()
    assert link.wire_us == 8000
    # PX4's first reply answers an earlier step of the free run: taken, lockstep from now on
    assert link.receive(reply(4000)) and link.lockstep_ready and not link.answered
    assert not link.receive(reply(12000))                    # from the future: refused
    assert link.receive(reply(8000)) and link.answered
    assert not link.receive(reply(8000))                     # a second answer: refused
    link.step()
    link.frames()
    assert not link.receive(reply(8000)) and not link.answered   # the old step's: refused
    link.step()                                              # gone on without its reply
    rep = link.report()
    assert rep["reply_stalls"] == 1 and rep["replies"] == 2
    assert rep["replies_refused"] == {"future": 1, "duplicate": 1, "not_this_step": 1}
    other = px4_frame(mavlink2.MAVLink_hil_actuator_controls_message(link.wire_us, [0.0] * 16, 1, 1), sysid=42)
    link.frames()
    assert not link.receive(other) and link.report()["replies_refused"]["wrong_source"] == 1


def test_hil_gps_at_10_hz_and_hil_sensor_every_step(sc):
    link = Px4SimLink(sc, fixed_map())
    msgs = [m for fr in run_steps(link, 500) for m in decode(fr)]          # 2 s
    sens = [m for m in msgs if m.get_type() == "HIL_SENSOR"]
    gps = [m for m in msgs if m.get_type() == "HIL_GPS"]
    assert len(sens) == 500 and len(gps) == 21              # t = 0.004 … 2.000 s: 0.004, 0.1, … 2.0
    assert np.all(np.diff([m.time_usec for m in sens]) == 4000)
    assert np.all(np.diff([m.time_usec for m in gps])[1:] == 100_000)
    assert sum(m.get_type() == "HEARTBEAT" for m in msgs) == 2
    assert not any(m.get_type() == "HIL_STATE_QUATERNION" for m in msgs)  # not asked for


@pytest.mark.parametrize("interval_us, per_s", [(5000.0, 200), (20000.0, 50)])
def test_hil_state_quaternion_at_the_interval_px4_asks_for(sc, interval_us, per_s):
    link = Px4SimLink(sc, fixed_map())
    link.frames()
    link.receive(interval_request(interval_us))
    link.step()
    msgs = [m for fr in run_steps(link, 250) for m in decode(fr)]          # 1 s
    hsq = [m for m in msgs if m.get_type() == "HIL_STATE_QUATERNION"]
    assert len(hsq) == pytest.approx(per_s, abs=1)
    gaps = np.diff([m.time_usec for m in hsq])
    assert gaps.min() >= 4000 and abs(np.median(gaps) - interval_us) <= 1000
    m = hsq[-1]
    w, x, y, z = m.attitude_quaternion
    pitch = math.asin(2 * (w * y - z * x))
    assert pitch == pytest.approx(sc.alpha0_rad, abs=1e-6)  # held: θ = α0, level
    assert m.alt == round(sc.h0_m * 1000) and m.true_airspeed == round(link.v * 100)
    assert m.zacc == pytest.approx(-1000 * math.cos(sc.alpha0_rad), abs=1)   # mG, specific force
    link.frames()
    link.receive(interval_request(-1.0))                     # −1: stop
    link.step()
    assert not any(m.get_type() == "HIL_STATE_QUATERNION" for fr in run_steps(link, 10) for m in decode(fr))


def test_held_phase_is_steady_level_flight_with_noise(sc):
    """Before PX4 arms: level trim flight at h0 and V through the sensor models, the GPS
    position advancing with the velocity it reports; no reading perfectly constant (PX4's
    STALE checks), the differential pressure that of V in ISA air, in hPa."""
    link = Px4SimLink(sc, fixed_map())
    msgs = [m for fr in run_steps(link, 2500) for m in decode(fr)]        # 10 s
    sens = [m for m in msgs if m.get_type() == "HIL_SENSOR"]
    gps = [m for m in msgs if m.get_type() == "HIL_GPS"]
    g, th, v = hil.G0_M_S2, sc.alpha0_rad, link.v
    acc = np.array([(m.xacc, m.yacc, m.zacc) for m in sens])
    assert acc.mean(axis=0) == pytest.approx([g * math.sin(th), 0, -g * math.cos(th)], abs=0.05)
    gyro = np.array([(m.xgyro, m.ygyro, m.zgyro) for m in sens])
    assert np.abs(gyro.mean(axis=0)).max() < 0.005
    alt = np.array([m.pressure_alt for m in sens])
    assert alt.mean() == pytest.approx(sc.h0_m, abs=0.5)
    diff = np.array([m.diff_pressure for m in sens])        # hPa
    assert diff.mean() == pytest.approx(0.5 * isa_density_kg_m3(sc.h0_m) * v * v / 100, rel=0.01)
    for field in ("xmag", "ymag", "zmag", "abs_pressure", "diff_pressure", "temperature", "xacc"):
        vals = [getattr(m, field) for m in sens[:200]]
        assert len(set(vals)) > 1 or field == "temperature", field
    assert [m.abs_pressure for m in sens[:100]] != [sens[0].abs_pressure] * 100
    vn = np.array([m.vn for m in gps]) / 100
    assert vn.mean() == pytest.approx(v, abs=0.05) and abs(np.mean([m.ve for m in gps])) < 5
    lat = np.array([m.lat for m in gps]) * 1e-7
    north = (lat - sc.geodesy.lat0_deg) * math.pi / 180 * geodesy.EARTH_RADIUS_M
    t = np.array([m.time_usec for m in gps]) * 1e-6
    slope = np.polyfit(t, north, 1)[0]
    assert slope == pytest.approx(v, rel=0.01)              # position advances at V
    assert {m.fix_type for m in gps} == {3} and {m.satellites_visible for m in gps} == {12}
    assert 0 < gps[0].eph < gps[0].epv                      # cm: the model's σ (PX4 reads cm)


def test_flight_starts_after_the_first_armed_reply_and_flies_the_elevator(sc):
    link = Px4SimLink(sc, fixed_map())
    link.frames()
    link.receive(interval_request())
    link.step()
    run_steps(link, 99)                                      # disarmed: held
    assert not link.flying
    link.frames()
    assert link.receive(reply(link.wire_us, armed=True))     # armed, but the elevator still 0
    link.step()
    assert not link.flying and link.report()["armed_dead_steps"] == 1   # held: no dead outputs flown
    fr = link.frames()
    t_armed = link.wire_us
    last_hsq = [m for m in decode(fr) if m.get_type() == "HIL_STATE_QUATERNION"]
    live = np.zeros(16)
    live[7] = 0.05
    assert link.receive(reply(t_armed, live, armed=True))
    link.step()
    assert link.flying and link.started_us == t_armed + 4000
    assert link.started_after_s == pytest.approx((t_armed + 4000 - 4000) * 1e-6)
    assert link.report()["started_px4_time_us"] == t_armed + 4000      # PX4's clock at t = 0
    msgs = decode(link.frames())
    sens = next(m for m in msgs if m.get_type() == "HIL_SENSOR")
    assert sens.time_usec == t_armed + 4000 and sens.fields_updated == 0x1FFF   # no RESET: PX4 goes on
    hsq = [m for m in msgs if m.get_type() == "HIL_STATE_QUATERNION"]
    if hsq and last_hsq:                                     # truth position continuous
        assert abs(hsq[0].lat - last_hsq[0].lat) < 10        # degE7: < 1.1 m
    assert link.core.k == 0 and link.flight_time_s() == 0.0
    c = np.zeros(16)
    c[7], c[4], c[5] = 0.3, 0.6, 0.5                         # elevator + nose up, throttle, an aileron
    assert link.receive(reply(link.wire_us, c, armed=True))
    link.step()
    lim = hil.ChannelMap().elevator_limit_rad
    assert link.core.u[0] == pytest.approx(-float(np.float32(0.3)) * lim)   # our δ1: + is nose down
    assert link.core.u[3] == pytest.approx(float(np.float32(0.6)))
    assert link.core.u[1] == sc.delta2_rad and link.core.u[2] == sc.delta3_rad   # not PX4's
    assert link.core.k == 1 and link.done is False
    assert link.flight_time_s() == pytest.approx(0.004)


def test_restamp_changes_time_and_sequence_only(sc):
    from sitl.simulator import SimulatorCore

    core = SimulatorCore(sc, lockstep=False, protocol=hil.Protocol.SENSORS)
    for f in core.frames():
        m0 = _dec.decode(bytearray(f))
        m1 = _dec.decode(bytearray(restamp(f, 123_456_789, 77, clear_reset=True)))
        assert m1.time_usec == 123_456_789 and m1.get_seq() == 77
        for name in m0.get_fieldnames():
            if name not in ("time_usec", "fields_updated"):
                assert getattr(m1, name) == getattr(m0, name), name
        if m0.get_type() == "HIL_SENSOR":
            assert m0.fields_updated == 0x1FFF | 1 << 31 and m1.fields_updated == 0x1FFF


# ------------------------------------------------------------------ the TCP endpoint

def test_tcpin_endpoint_parses_and_is_loopback_by_default():
    ep = endpoints.parse("tcpin:127.0.0.1:4570")
    assert (ep.mode, ep.host, ep.port, str(ep)) == ("tcpin", "127.0.0.1", 4570, "tcpin:127.0.0.1:4570")
    endpoints.check_endpoint("sim", ep, allow_remote=False)
    with pytest.raises(endpoints.EndpointError, match="not loopback"):
        endpoints.check_endpoint("sim", endpoints.parse("tcpin:0.0.0.0:4570"), allow_remote=False)
    for bad in ("tcpin:127.0.0.1", "tcpin:127.0.0.1:x", "tcpin::4560", "tcpin:127.0.0.1:70000"):
        with pytest.raises(endpoints.EndpointError):
            endpoints.parse(bad)


def test_tcp_link_cuts_the_stream_into_frames():
    from sitl.link.tcp_link import TcpLink, listen, parse_tcp

    srv = listen(parse_tcp("tcpin:127.0.0.1:0"))
    cli = socket.create_connection(srv.getsockname())
    conn, peer = srv.accept()
    link = TcpLink(conn, peer)
    try:
        frames = [reply(4000 * k) for k in range(1, 4)]
        blob = b"".join(frames)
        cli.sendall(blob[:50])
        time.sleep(0.05)
        with pytest.raises(BlockingIOError):
            link.recvfrom()
        cli.sendall(blob[50:])
        time.sleep(0.05)
        got = [link.recvfrom()[0] for _ in range(3)]
        assert got == frames and not link.pending
        link.sendto(frames[0])
        assert cli.recv(1000) == frames[0]
        cli.close()
        time.sleep(0.05)
        with pytest.raises(ConnectionError):
            link.recvfrom()
        with pytest.raises(ConnectionError):
            link.recvfrom()                                  # and stays closed
    finally:
        link.close()
        srv.close()


# ------------------------------------------------------------------ the channel map from PX4's files

@needs_px4
def test_channel_map_of_airframe_1030_from_the_real_files():
    m = px4_channel_map(PX4, 1030)
    roles = {o.index: o.role for o in m.outputs}
    assert roles == {2: "rudder", 3: "left_flap", 4: "motor1", 5: "left_aileron", 6: "right_aileron",
                     7: "elevator", 8: "right_flap"}
    assert {o.index for o in m.outputs if o.reversed} == {8}          # PWM_MAIN_REV 256
    assert (m.elevator, m.elevator_sign, m.throttle) == (7, -1.0, 4)
    el = next(o for o in m.outputs if o.role == "elevator")
    assert el.function == 203 and el.torque == (0.0, 1.0, 0.0)        # Servo3 = CA_SV_CS2, TRQ_P 1
    params = airframe.airframe_params(PX4 / "etc", 1030)
    assert params["CA_AIRFRAME"] == 1 and params["FW_THR_TRIM"] == 0.25   # the airframe's own
    assert params["EKF2_ARSP_THR"] == 8                                   # sourced rc.fw_defaults


@needs_px4
def test_channel_map_overrides_win_over_the_airframe():
    m = px4_channel_map(PX4, 1030, {"PWM_MAIN_REV": 256 + 128})            # elevator output reversed
    assert m.elevator_sign == 1.0
    m = px4_channel_map(PX4, 1030, {"PWM_MAIN_FUNC1": 203, "PWM_MAIN_FUNC8": 0, "PWM_MAIN_FUNC5": 0,
                                    "PWM_MAIN_FUNC2": 101})
    assert (m.elevator, m.throttle) == (0, 1)
    m = px4_channel_map(PX4, 1030, {"CA_SV_CS2_TRQ_P": -1.0})
    assert m.elevator_sign == 1.0
    with pytest.raises(airframe.AirframeError, match="elevators"):
        px4_channel_map(PX4, 1030, {"PWM_MAIN_FUNC8": 0})


def test_channel_map_from_a_parameter_dict():
    params = {"PWM_MAIN_FUNC1": 201, "PWM_MAIN_FUNC2": 202, "PWM_MAIN_FUNC3": 101, "CA_SV_CS_COUNT": 2,
              "CA_SV_CS0_TYPE": 3, "CA_SV_CS0_TRQ_P": 1.0, "CA_SV_CS1_TYPE": 4, "CA_SV_CS1_TRQ_Y": 1.0,
              "PWM_MAIN_REV": 1}
    m = channel_map(params)
    assert (m.elevator, m.elevator_sign, m.throttle) == (0, 1.0, 2)       # reversed: + is nose down
    with pytest.raises(airframe.AirframeError):                        # HITL's prefix: none set
        channel_map(params, prefix="HIL_ACT")


# ------------------------------------------------------------------ the shell, with a fake PX4

@needs_px4                                  # the channel map comes from the package's airframe
@pytest.mark.e2e
def test_sim_shell_flies_a_fake_px4_over_tcp_and_waits_for_it_to_close(tmp_path):
    """``sim --px4-sitl`` against a TCP client that behaves as SimulatorMavlink: connects,
    asks for HIL_STATE_QUATERNION, answers nothing for its first steps, then one reply per
    HIL_SENSOR (disarmed, then armed); the flight runs in lockstep to the end, the sim keeps
    the link until the client closes and exits 0."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    sim = subprocess.Popen(
        [sys.executable, "-m", "scripts.cli", "sim", "--px4-sitl", "--hil", f"tcpin:127.0.0.1:{port}",
         "--px4-dir", str(PX4), "--duration", "1", "--startup-timeout", "300", "--linger", "20",
         "--out", str(tmp_path / "sim")],
        cwd=Path(__file__).resolve().parents[1], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True)
    try:
        said = ""
        deadline = time.time() + 300
        while time.time() < deadline and sim.poll() is None and "listening" not in said:
            r, _, _ = select.select([sim.stderr], [], [], 1.0)
            if r:
                said += sim.stderr.readline()
        cli = socket.create_connection(("127.0.0.1", port))
        cli.sendall(interval_request() + px4_frame(mavlink2.MAVLink_heartbeat_message(0, 12, 0, 0, 0, 3)))
        mav = mavlink2.MAVLink(None)
        n_sensor, answered, times = 0, 0, []
        cli.settimeout(3.0)
        while True:
            try:
                data = cli.recv(65536)
            except TimeoutError:                             # silent: the flight is over
                break
            for m in mav.parse_buffer(data) or []:
                if m.get_type() != "HIL_SENSOR":
                    continue
                n_sensor += 1
                times.append(m.time_usec)
                if n_sensor > 10:                           # PX4's outputs start late
                    cli.sendall(reply(m.time_usec, [0.0] * 16, armed=answered >= 50))
                    answered += 1
            if sim.poll() is not None or not data:
                break
        assert sim.poll() is None                            # lingering: the link is PX4's to close
        cli.close()
        _, err = sim.communicate(timeout=30)
    finally:
        if sim.poll() is None:
            os.killpg(sim.pid, signal.SIGKILL)
            sim.communicate(timeout=5)
    assert sim.returncode == 0, err[-2000:]
    rep = json.loads((tmp_path / "sim" / "sim_report.json").read_text())
    lk = rep["px4_link"]
    assert rep["steps"] == 250 and lk["flight_steps"] == 250           # 1 s at 250 Hz, from the arming
    assert lk["reply_stalls"] == 0 and lk["replies_armed"] >= 250
    assert lk["hil_state_quaternion_interval_us"] == 5000 and lk["px4"] == {"sysid": PX4_SYSID, "compid": 1}
    assert np.all(np.diff(times) == 4000) and times[0] == 4000        # one HIL_SENSOR a step, in order
    assert "flight flown" in err


# ------------------------------------------------------------------ e2e: the real PX4 on our sim

def _free_instance() -> int:
    """A PX4 instance in 10..19 whose TCP port, GCS port and socket file are free."""
    for n in range(10, 20):
        if Path(f"/tmp/px4-sock-{n}").exists():
            continue
        try:
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                s.bind(("127.0.0.1", sim_port(n)))
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.bind(("127.0.0.1", gcs_port(n)))
        except OSError:
            continue
        return n
    pytest.skip("no free PX4 instance in 10..19")


def _stop_px4(bin_: Path, n: int, px4: subprocess.Popen, env) -> None:
    subprocess.run([str(bin_ / "px4-shutdown"), "--instance", str(n)], env=env, capture_output=True, timeout=20)
    try:
        px4.wait(timeout=10)
    except subprocess.TimeoutExpired:
        os.killpg(px4.pid, signal.SIGKILL)
        px4.wait(timeout=5)
    for f in (f"/tmp/px4-sock-{n}", f"/tmp/px4_lock-{n}"):
        try:
            os.unlink(f)
        except FileNotFoundError:
            pass


@needs_px4
@pytest.mark.e2e
def test_real_px4_flies_our_sim_in_lockstep_and_ekf2_aligns(tmp_path):
    """PX4 v1.14 (airframe 1030) connects to ``sim --px4-sitl``, answers every HIL_SENSOR in
    lockstep, and EKF2 aligns on the held level flight: its pitch and altitude (ATTITUDE,
    GLOBAL_POSITION_INT from PX4's own GCS port 18570 + N; nothing listens on 14550) match
    our truth (θ0 = α0, h0)."""
    from pymavlink import mavutil

    n = _free_instance()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.pop("PX4_SIM_MODEL", None)
    env.pop("PX4_SIMULATOR", None)
    # the paper's scenario with the GPS altitude noise off: EKF2 (EKF2_HGT_REF = baro, the
    # default) anchors its global altitude on one GPS fix, whose vertical error (σ 3.2 m by
    # default) would otherwise be all the altitude check sees (measured: +3.0 m with it)
    shipped = Path(scenario.__file__).parent / "scenarios" / "paper_section5.toml"
    scn = tmp_path / "scenario.toml"
    scn.write_text(shipped.read_text() + "\n[sensors.gps]\npos_noise_v_m = 0.0\n")
    sc0 = scenario.load(scn)
    sim = subprocess.Popen(
        [sys.executable, "-m", "scripts.cli", "sim", "--px4-sitl", "--px4-instance", str(n), "--px4-dir", str(PX4),
         "--scenario", str(scn),
         "--startup-timeout", "300", "--linger", "5", "--out", str(tmp_path / "sim")],
        cwd=Path(__file__).resolve().parents[1], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True)
    px4 = None
    bin_ = bin_dir(PX4, tmp_path)
    gcs = None
    try:
        # wait for its start line (a probe connection would be taken for PX4: one peer)
        deadline = time.time() + 300                         # the sim may be compiling its kernels
        said = ""
        while time.time() < deadline and sim.poll() is None and "listening" not in said:
            r, _, _ = select.select([sim.stderr], [], [], 1.0)
            if r:
                said += sim.stderr.readline()
        assert sim.poll() is None, sim.communicate()[1]
        work = tmp_path / "px4"
        work.mkdir()
        px4_log = open(tmp_path / "px4.log", "wb")  # noqa: SIM115 (closed with the process below)
        px4 = subprocess.Popen([str(bin_ / "px4"), "-i", str(n), "-d", str(PX4 / "etc")], cwd=work,
                               env=dict(env, PX4_SYS_AUTOSTART="1030"), stdout=px4_log,
                               stderr=subprocess.STDOUT, start_new_session=True)
        gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{gcs_port(n)}", source_system=255,
                                         source_component=190)
        att, pos = [], []
        t0 = time.time()
        last_hb = 0.0
        # until 25 s on PX4's clock and 20 of each after 15 s (lockstep runs PX4 faster than
        # the wall: this process, starved under load, may miss stretches of the stream, below)
        while time.time() - t0 < 120 and (not pos or pos[-1][0] < 25_000 or sum(t > 15_000 for t, _ in pos) < 20
                                          or sum(t > 15_000 for t, _ in att) < 20):
            if time.time() - last_hb > 0.5:                  # PX4's GCS link answers the sender
                gcs.mav.heartbeat_send(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                last_hb = time.time()
            m = gcs.recv_match(type=["ATTITUDE", "GLOBAL_POSITION_INT"], blocking=True, timeout=0.2)
            if m is None:
                continue
            if m.get_type() == "ATTITUDE":
                att.append((m.time_boot_ms, m.pitch))
            else:
                pos.append((m.time_boot_ms, m.alt * 1e-3))
        assert pos, (f"no GLOBAL_POSITION_INT ({len(att)} ATTITUDE): EKF2 gave no position; PX4 said "
                     f"{(tmp_path / 'px4.log').read_bytes()[-3000:].decode(errors='replace')}")
        _stop_px4(bin_, n, px4, env)                        # its log closed, then read
        px4 = None
        ulogs = sorted((work / "log").glob("**/*.ulg"))
        assert ulogs, f"PX4 wrote no log in {work / 'log'}"
        # when EKF2 first had a global position, from PX4's own log: the first GLOBAL_POSITION_INT
        # this client hears can be much later (a CI run: 26.6 s heard against 5.3 s in the log,
        # the client starved while lockstep ran PX4 ahead and its socket buffer overflowed)
        est = read_estimates(ulogs[-1])
        assert "alt_m" in est, f"EKF2 published no vehicle_global_position in {ulogs[-1]}"
        first_pos_s = float(est["alt_m"][0][0]) * 1e-6
        late = [(t, p) for t, p in att if t > 15_000]
        late_alt = [a for t, a in pos if t > 15_000]
        assert late and late_alt
        pitch_err = np.degrees(np.array([p for _, p in late]) - sc0.alpha0_rad)
        alt_err = np.array(late_alt) - sc0.h0_m
        # in straight level flight an accelerometer bias is indistinguishable from tilt: EKF2's
        # pitch should be off by the tilt of our turn-on bias (sensor seed), no more
        b = SensorSuite(sc0.sensors, 4000, sc0.geodesy.to_array(), np.array([sc0.h0_m, 0, 0, 0, 0, 0])).state
        g, th = hil.G0_M_S2, sc0.alpha0_rad
        tilt_deg = math.degrees(math.atan2(g * math.sin(th) + b[0], g * math.cos(th) - b[2]) - th)
        print(json.dumps({"instance": n, "first_global_position_s": first_pos_s,
                          "first_heard_s": pos[0][0] * 1e-3, "late_samples": [len(late), len(late_alt)],
                          "bias_tilt_deg": tilt_deg,
                          "pitch_err_deg": [float(pitch_err.mean()), float(np.abs(pitch_err).max())],
                          "alt_err_m": [float(alt_err.mean()), float(np.abs(alt_err).max())]}))
        assert first_pos_s < 15.0
        assert abs(pitch_err.mean() - tilt_deg) < 0.05       # measured 0.172° against 0.170°
        assert np.abs(pitch_err - tilt_deg).max() < 0.15
        assert np.abs(alt_err).max() < 0.5
    finally:
        if gcs is not None:
            gcs.close()
        if px4 is not None:
            _stop_px4(bin_, n, px4, env)
        try:
            _, err = sim.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(sim.pid, signal.SIGKILL)
            _, err = sim.communicate(timeout=5)
    assert subprocess.run(["pgrep", "-f", f"px4 -i {n} "], capture_output=True).returncode == 1
    rep = json.loads((tmp_path / "sim" / "sim_report.json").read_text())
    lk = rep["px4_link"]
    print(json.dumps({k: rep.get(k) for k in ("reply_latency_us",)} | {k: lk[k] for k in (
        "wire_time_s", "first_reply_s", "replies", "reply_stalls", "replies_refused", "sent", "px4")}))
    assert lk["px4"] == {"sysid": n + 1, "compid": 1}
    assert lk["commands"][0]["command"] == 511 and lk["hil_state_quaternion_interval_us"] == 5000
    assert lk["first_reply_s"] < 2.0
    steps_after = lk["wire_steps"] - round(lk["first_reply_s"] / 0.004)
    assert lk["replies"] >= steps_after - 2                  # one reply per step in lockstep
    assert lk["reply_stalls"] <= 1
    assert "PX4 connected" in said + err



# ------------------------------------------------------------------ board mode = PX4 SITL

@needs_px4
def test_board_mode_and_px4_sitl_fly_the_same_controls_onto_the_same_surfaces(sc):
    """A PX4 board in HITL with airframe 1030's outputs (HIL_ACT_FUNCn = its PWM_MAIN_FUNCn)
    and PX4 SITL send the same HIL_ACTUATOR_CONTROLS for the same outputs: both paths (sitl/
    board.py + board_process's conversion; sitl/px4/sim_link.py) fly the same δ1 and throttle."""
    from sitl import board
    from sitl.board import BoardLink, board_channel_map, parse_channel_map
    from sitl.simulator import SimulatorCore

    params = airframe.airframe_params(PX4 / "etc", 1030)
    sitl_map = channel_map(params)
    hitl = {k.replace("PWM_MAIN_", "HIL_ACT_"): v for k, v in params.items()}
    hitl_map = channel_map(hitl, prefix="HIL_ACT")
    assert (hitl_map.elevator, hitl_map.elevator_sign, hitl_map.throttle) == (7, -1.0, 4)
    cm = parse_channel_map(f"ch_elevator={hitl_map.elevator},ch_throttle={hitl_map.throttle},"
                           "ch_taileron=5,ch_rudder=2")
    bmap = board_channel_map(cm)
    assert (bmap.elevator, bmap.elevator_sign, bmap.throttle) == (7, -1.0, 4)
    rng = np.random.default_rng(7)
    for _ in range(5):
        c = np.float32(np.concatenate([rng.uniform(-1, 1, 16)])).astype(np.float64)
        c[4] = abs(c[4])                                      # a motor: [0, 1]
        # PX4 SITL (SimulatorMavlink: mode 129, flags 1)
        link = Px4SimLink(sc, sitl_map)
        link.frames()
        link.receive(reply(link.wire_us, c, armed=True))
        link.step()                                          # armed, elevator live: the flight starts
        link.frames()
        assert link.receive(reply(link.wire_us, c, armed=True))
        link.step()
        # HITL board (HilActuatorControls::send: mode custom | armed | HIL, flags 0)
        bl = BoardLink()
        bl.receive_board(px4_frame(mavlink2.MAVLink_heartbeat_message(1, 12, 0, 0, 3, 3), 1, 1), 0.0)
        mode = 1 | MODE_ARMED | mavlink2.MAV_MODE_FLAG_HIL_ENABLED
        bl.receive_board(px4_frame(mavlink2.MAVLink_hil_actuator_controls_message(99, list(c), mode, 0), 1, 1), 0.1)
        assert bl.armed and bl.fresh
        core = SimulatorCore(sc, channel_map=cm, lockstep=False, protocol=hil.Protocol.SENSORS)
        core.apply_controls(bmap.to_ours(bl.controls, sc))
        assert core.u == pytest.approx(link.core.u, abs=0, rel=1e-12)
        assert core.u[0] == pytest.approx(-c[7] * cm.elevator_limit_rad)   # PX4 + nose up = our −δ1
        assert core.u[3] == pytest.approx(c[4])
    assert board.PX4_FW_CHANNEL_MAP.ch_elevator == 1                   # the AERT default, for a board


def test_armed_replies_with_a_dead_elevator_hold_the_plant_only_so_long(sc):
    from sitl.px4.sim_link import LIVE_WAIT_STEPS

    link = Px4SimLink(sc, fixed_map())
    for _ in range(LIVE_WAIT_STEPS):
        link.frames()
        link.receive(reply(link.wire_us, armed=True))
        link.step()
        assert not link.flying
    link.frames()
    link.receive(reply(link.wire_us, armed=True))
    link.step()
    assert link.flying and link.report()["armed_dead_steps"] == LIVE_WAIT_STEPS   # PX4 that never moves it
