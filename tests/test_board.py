"""Driving a HITL flight controller (sitl/board.py, sitl/board_process.py) and the stand-in PX4
board it is tested against (sitl/boards/px4_standin.py).

Unit tests run the sans-IO cores with literal times. The e2e test puts the stand-in on one end
of a pty, ``saucer-sitl sim --board px4`` on the other and a pymavlink ground station on UDP:
the simulator wakes the board, streams its sensors at the stated rates (measured by the
stand-in), flies its controls through the channel map, and forwards a ground station's
parameter request to it and the answer back."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
import tty

import numpy as np
import pytest
from conftest import cli
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from sitl import board
from sitl.board import BoardLink, Schedule, parse_channel_map
from sitl.boards.px4_standin import StandinCore, bytewise_int
from sitl.flight import launcher
from sitl.link import hil
from sitl.parameters import ParameterError
from telemetry import history as hc
from telemetry import rundir

PX4 = mavlink2.MAVLink(None, srcSystem=1, srcComponent=mavlink2.MAV_COMP_ID_AUTOPILOT1)
GCS = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)


def pack(mav, msg, v1: bool = False) -> bytes:
    frame = bytes(msg.pack(mav, force_mavlink1=v1))
    mav.seq = (mav.seq + 1) % 256
    return frame


def board_heartbeat(base_mode: int = board.MODE_REQUIRED, v1: bool = False) -> bytes:
    return pack(PX4, mavlink2.MAVLink_heartbeat_message(
        mavlink2.MAV_TYPE_FIXED_WING, mavlink2.MAV_AUTOPILOT_PX4, base_mode, 0, mavlink2.MAV_STATE_ACTIVE, 3), v1)


def controls_frame(controls, mode: int, flags: int = 8, t_us: int = 123) -> bytes:
    return pack(PX4, mavlink2.MAVLink_hil_actuator_controls_message(t_us, list(controls), mode, flags))


def drive(link: BoardLink, t_end: float, step: float = 0.001, t0: float = 0.0) -> list[tuple[float, bytes]]:
    """Run the link's timer on a 1 ms grid, 0.1 ms after each whole ms (no ties with a deadline
    in floating point), from ``t0`` to ``t_end``; (time, frame) of everything sent."""
    out = []
    for i in range(int(round(t0 / step)), int(round(t_end / step))):
        now = i * step + 1e-4
        if now >= link.get_timer():
            link.handle_timer(now)
        out += [(now, f) for f in link.to_board()]
    return out


# ---------------------------------------------------------------- the board link's core

def test_heartbeats_at_1_hz_and_no_sensors_until_the_board_is_heard():
    link = BoardLink()
    sent = drive(link, 3.5)
    assert [t for t, _ in sent] == pytest.approx([1e-4, 1.0001, 2.0001, 3.0001])
    hb = hil.decode(sent[0][1])
    assert hb.msgid == mavlink2.MAVLINK_MSG_ID_HEARTBEAT and (hb.sysid, hb.compid) == (hil.SIM_SYSID, hil.SIM_COMPID)
    custom_mode, mav_type, autopilot, base_mode = hb.fields[:4]
    assert (mav_type, autopilot, base_mode) == (mavlink2.MAV_TYPE_GENERIC, mavlink2.MAV_AUTOPILOT_INVALID, 0)
    assert link.report()["board_heartbeat"] is None and link.first_heartbeat_sent_s == 1e-4


def test_the_board_heartbeat_starts_the_sensor_streams_which_go_whole_and_counted():
    link = BoardLink()
    assert not link.streaming
    link.receive_board(board_heartbeat(v1=True), 0.5)   # PX4 may speak MAVLink 1 until it hears 2
    assert link.streaming and link.board.autopilot == mavlink2.MAV_AUTOPILOT_PX4 and link.board.at_s == 0.5
    sim = mavlink2.MAVLink(None, srcSystem=1, srcComponent=200)
    gps = pack(sim, mavlink2.MAVLink_hil_gps_message(0, 3, 0, 0, 0, 30, 50, 0, 0, 0, 0, 65535, 10, 0, 0))
    sensor = pack(sim, mavlink2.MAVLink_hil_sensor_message(0, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 1013, 0, 0, 15, 8191, 0))
    link.send_sensors([gps, sensor])
    link.send_sensors([sensor])
    sent = link.to_board()
    but_number = lambda f: f[:4] + f[5:-2]                                      # noqa: E731
    assert [but_number(f) for f in sent] == [but_number(f) for f in (gps, sensor, sensor)]   # whole
    rx = mavlink2.MAVLink(None)
    assert [rx.decode(bytearray(f)).get_seq() for f in sent] == [0, 1, 2]      # CRC made again
    assert link.report()["sent"] == {"HIL_GPS": 1, "HIL_SENSOR": 2}


def test_heartbeats_and_plant_frames_share_one_sequence_counter():
    """One component, one counter (Gazebo's mavlink_interface): the board's receiver sees no
    gap where the heartbeat and the sensor stream interleave."""
    link = BoardLink()
    link.receive_board(board_heartbeat(), 0.0)
    sim = mavlink2.MAVLink(None, srcSystem=1, srcComponent=200)
    sensor = pack(sim, mavlink2.MAVLink_hil_sensor_message(0, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 1013, 0, 0, 15, 8191, 0))
    sent = []
    for i in range(700):                      # 2.8 s at 250 Hz: three heartbeats among them
        now = i * 0.004 + 1e-4
        if now >= link.get_timer():
            link.handle_timer(now)
        link.send_sensors([sensor])
        sent += link.to_board()
    rx = mavlink2.MAVLink(None)
    msgs = [rx.decode(bytearray(f)) for f in sent]
    assert sum(m.get_type() == "HEARTBEAT" for m in msgs) == 3
    assert [m.get_seq() for m in msgs] == [k & 0xFF for k in range(len(msgs))]


def test_a_rate_that_does_not_divide_the_tick_keeps_its_mean_and_a_stall_sends_no_burst():
    s = Schedule(300.0, 0.0)                 # 3.33 ms against a 1 ms clock
    ticks = [i * 1e-3 for i in range(1001)]
    assert sum(s.due(t) for t in ticks) == 301
    s = Schedule(250.0, 0.0)
    assert s.due(0.0) and not s.due(0.003) and s.due(0.004)
    assert s.due(0.1) and not s.due(0.1005)  # 23 deadlines missed: one frame, not 24
    assert s.skipped == 23 and s.next == pytest.approx(0.104)


def test_armed_controls_are_applied_and_disarmed_ones_go_to_the_safe_values():
    link = BoardLink()
    link.receive_board(board_heartbeat(), 0.0)
    c = [0.1, -0.4, 0.2, 0.7] + [0.0] * 12
    link.receive_board(controls_frame(c, board.MODE_REQUIRED | mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 0.01)
    assert link.fresh and link.armed and np.array_equal(link.controls, np.float32(c).astype(np.float64))
    link.taken()
    for mode in (mavlink2.MAV_MODE_FLAG_HIL_ENABLED, mavlink2.MAV_MODE_FLAG_SAFETY_ARMED, 0):
        link.receive_board(controls_frame(c, mode), 0.02)       # one bit missing: not flown
        assert link.fresh and not link.armed and not link.controls.any()
    rep = link.report()
    assert rep["controls_applied"] == 1 and rep["controls_disarmed"] == 3
    assert rep["motor_outputs"] == [3]                        # flags = 8: output 4 is a motor
    assert "HIL_ACTUATOR_CONTROLS" not in rep["forwarded_to_gcs"]   # consumed, not forwarded
    # through the default channel map (PX4's AERT order) and PX4's allocation onto our effectors:
    # the elevator with PX4's sign (+ nose up there, δ1 + nose down here), the throttle; the
    # aileron and rudder (roll, yaw) fly nothing: δ2, δ3 keep the scenario's values
    from sitl import scenario

    sc = scenario.load()
    cm = board.PX4_FW_CHANNEL_MAP
    ours = board.board_channel_map(cm).to_ours(np.float32(c).astype(np.float64), sc)
    u = hil.controls_to_actuators(ours, cm.to_array())
    assert u == pytest.approx([0.4 * cm.elevator_limit_rad, sc.delta2_rad, sc.delta3_rad, 0.7], rel=1e-6)


def test_bad_controls_are_refused_and_counted():
    link = BoardLink()
    link.receive_board(board_heartbeat(), 0.0)
    link.receive_board(controls_frame([1.5] + [0.0] * 15, board.MODE_REQUIRED), 0.01)
    link.receive_board(controls_frame([math.nan] + [0.0] * 15, board.MODE_REQUIRED), 0.01)
    other = mavlink2.MAVLink(None, srcSystem=7, srcComponent=1)
    link.receive_board(pack(other, mavlink2.MAVLink_hil_actuator_controls_message(1, [0.0] * 16, 161, 0)), 0.01)
    assert not link.fresh and link.report()["controls_refused"] == {
        "out_of_range": 1, "not_finite": 1, "wrong_source": 1}


def test_everything_else_is_forwarded_whole_both_ways():
    link = BoardLink()
    hb = board_heartbeat()
    att = pack(PX4, mavlink2.MAVLink_attitude_message(1, 0.0, 0.1, 0.0, 0.0, 0.0, 0.0))
    for f in (hb, att):
        link.receive_board(f, 0.1)
    assert link.to_gcs() == [hb, att]
    req = pack(GCS, mavlink2.MAVLink_param_request_read_message(1, 1, b"SYS_HITL", -1))
    link.receive_gcs(req, 0.2)
    assert link.to_board() == [req]
    assert link.report()["forwarded_to_board"] == {"PARAM_REQUEST_READ": 1}
    assert link.report()["forwarded_to_gcs"] == {"HEARTBEAT": 1, "ATTITUDE": 1}


def test_channel_map_option():
    cm = parse_channel_map("HIL_CH_ELEV=5,ch_throttle=7")
    assert (cm.ch_elevator, cm.ch_throttle, cm.ch_taileron) == (5, 7, 0)
    assert parse_channel_map("") == board.PX4_FW_CHANNEL_MAP
    with pytest.raises(ParameterError, match="distinct"):
        parse_channel_map("ch_elevator=0")
    with pytest.raises(ParameterError, match="unknown"):
        parse_channel_map("ch_flaps=4")


def test_the_command_line_refuses_what_a_board_cannot_do(tmp_path, capsys):
    from scripts.cli import main

    base = ["sim", "--hil", "/dev/ttyACM_no_such_board,921600", "--board", "px4", "--duration", "1"]
    assert main([*base, "--protocol", "state"]) == 2
    assert "needs --protocol sensors" in capsys.readouterr().err
    assert main([*base, "--protocol", "sensors", "--speed", "2"]) == 2
    assert "--speed 1 only" in capsys.readouterr().err
    assert main([*base, "--protocol", "sensors"]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["sim", "--hil", "udpout:127.0.0.1:14560", "--protocol", "sensors", "--board", "px4"]) == 2
    assert "needs a serial device" in capsys.readouterr().err
    assert main([*base[:2], "/dev/ttyACM_no_such_board,57600", *base[3:], "--protocol", "sensors"]) == 2
    assert "57600 baud line carries" in capsys.readouterr().err
    assert main(["sim", "--gcs-forward", "udpout:127.0.0.1:14550"]) == 2
    assert "for a HITL board" in capsys.readouterr().err
    assert main([*base, "--protocol", "sensors", "--rate", "1000"]) == 2
    assert "set --sensor-rate, not --rate" in capsys.readouterr().err


def test_board_controls_in_sensors_mode_keep_the_step_readings_and_gps_comes_at_its_rate():
    """What the board shell does with the core: the readings of a step are drawn once (a
    board's controls between ticks do not re-sense), HIL_GPS at 10 Hz of a 250 Hz plant."""
    from sitl import scenario
    from sitl.simulator import SimulatorCore

    core = SimulatorCore(scenario.load().with_rate(250.0), lockstep=False, protocol=hil.Protocol.SENSORS,
                         channel_map=board.PX4_FW_CHANNEL_MAP)
    core.report_actuators = False                           # as the board shell builds it
    frames = core.frames()
    dec = mavlink2.MAVLink(None)
    assert [dec.decode(bytearray(f)).get_type() for f in frames] == ["HIL_GPS", "HIL_SENSOR"]
    c = np.zeros(16)
    c[1] = 0.5                                              # PX4's elevator output: + nose up
    core.apply_controls(board.board_channel_map().to_ours(c, core.scenario))
    assert core.frames() == frames and core.fresh
    assert core.u[0] == pytest.approx(-0.5 * board.PX4_FW_CHANNEL_MAP.elevator_limit_rad)
    gps_steps = []
    for k in range(1, 60):
        core.advance_holding()
        if len(core.frames()) == 2:
            gps_steps.append(k)
    assert gps_steps == [25, 50]


# ---------------------------------------------------------------- the stand-in board

def test_standin_is_silent_until_a_heartbeat_and_answers_sensors_at_200_hz():
    core = StandinCore()
    sim = mavlink2.MAVLink(None, srcSystem=1, srcComponent=200)
    sensor = lambda t_us: pack(sim, mavlink2.MAVLink_hil_sensor_message(  # noqa: E731
        t_us, 0, 0, -9.81, 0, 0.1, 0, 0.2, 0, 0.4, 1013.0, 0, 0, 15, 0x1FFF, 0))
    state = pack(sim, mavlink2.MAVLink_hil_state_message(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))
    core.receive(sensor(0), 0.0)
    core.receive(state, 0.0)
    core.handle_timer(0.0)
    assert core.frames_to_send() == [] and core.hil_state_ignored == 1
    core.receive(pack(sim, mavlink2.MAVLink_heartbeat_message(0, 8, 0, 0, 0, 3)), 0.01)
    for k in range(250):                                    # 1 s of sensors at 250 Hz
        core.receive(sensor(4000 * k), 0.01 + 0.004 * k)
        core.handle_timer(0.01 + 0.004 * k)
    dec = mavlink2.MAVLink(None)
    sent = [dec.decode(bytearray(f)) for f in core.frames_to_send()]
    controls = [m for m in sent if m.get_type() == "HIL_ACTUATOR_CONTROLS"]
    assert len(controls) == 200
    m = controls[0]
    assert m.mode == board.MODE_REQUIRED | mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and m.flags == 0
    assert m.controls[1] == pytest.approx(-0.05)            # elevator = −0.5 × 0.1 rad/s
    hbs = [m for m in sent if m.get_type() == "HEARTBEAT"]
    assert len(hbs) == 1 and (hbs[0].type, hbs[0].autopilot) == (mavlink2.MAV_TYPE_FIXED_WING,
                                                                 mavlink2.MAV_AUTOPILOT_PX4)
    # 251 sensors (the one before the heartbeat too) from t = 0 to 1.006 s
    assert core.report()["rates_hz"]["HIL_SENSOR"] == pytest.approx(250 / 1.006)


def test_standin_parameters_are_read_listed_and_set():
    core = StandinCore(params={"SYS_HITL": (1, 6), "SI_ELEV_TRIM": (0.0, 9)})
    core.receive(pack(GCS, mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)), 0.0)
    core.frames_to_send()
    core.receive(pack(GCS, mavlink2.MAVLink_param_request_read_message(1, 1, b"SYS_HITL", -1)), 0.1)
    core.receive(pack(GCS, mavlink2.MAVLink_param_request_read_message(1, 1, b"", 1)), 0.1)
    core.receive(pack(GCS, mavlink2.MAVLink_param_set_message(1, 1, b"SI_ELEV_TRIM", 0.25, 9)), 0.1)
    core.receive(pack(GCS, mavlink2.MAVLink_param_request_list_message(1, 1)), 0.1)
    dec = mavlink2.MAVLink(None)
    got = [dec.decode(bytearray(f)) for f in core.frames_to_send()]
    assert [(m.param_id, m.param_index, m.param_count) for m in got] == [
        ("SYS_HITL", 0, 2), ("SI_ELEV_TRIM", 1, 2), ("SI_ELEV_TRIM", 1, 2), ("SYS_HITL", 0, 2), ("SI_ELEV_TRIM", 1, 2)]
    assert bytewise_int(got[0].param_value) == 1 and got[0].param_type == mavlink2.MAV_PARAM_TYPE_INT32
    assert got[2].param_value == pytest.approx(0.25) and core.params["SI_ELEV_TRIM"][0] == pytest.approx(0.25)


# ---------------------------------------------------------------- e2e: sim, stand-in, ground station

@pytest.mark.e2e
def test_the_simulator_drives_a_standin_px4_board_over_a_pty(tmp_path, env, procs):
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    port = launcher.free_udp_port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    elevator = 0.2          # the stand-in flies a constant elevator: no pitch damping, a trim
    try:
        standin = subprocess.Popen(
            [sys.executable, "-m", "sitl.boards.px4_standin", "--fd", str(master), "--param", "SI_PITCH_DAMP=0",
             "--param", f"SI_ELEV_TRIM={elevator}", "--armed-after", "0.5",
             "--report", str(tmp_path / "standin.json")],
            pass_fds=(master,), env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append(standin)
        sim = subprocess.Popen(
            cli("sim", "--hil", f"{path},921600", "--protocol", "sensors", "--board", "px4",
                "--gcs-forward", f"udpout:127.0.0.1:{port}", "--duration", "6", "--startup-timeout", "200",
                "--out", str(tmp_path / "run")),
            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs.append(sim)
        seen: dict[str, list] = {"HEARTBEAT": [], "PARAM_VALUE": [], "HIL_ACTUATOR_CONTROLS": []}
        asked = 0.0
        deadline = time.monotonic() + 300
        while sim.poll() is None and time.monotonic() < deadline:
            m = gcs.recv_match(blocking=True, timeout=0.05)
            if m is not None and m.get_type() in seen:
                seen[m.get_type()].append(m)
            if seen["HEARTBEAT"] and not seen["PARAM_VALUE"] and time.monotonic() - asked > 0.5:
                gcs.mav.param_request_read_send(1, 1, b"SYS_HITL", -1)   # to the board, through the sim
                asked = time.monotonic()
        sim_out, sim_err = sim.communicate(timeout=30)
        standin.send_signal(signal.SIGTERM)
        standin.communicate(timeout=30)
    finally:
        gcs.close()
        os.close(slave)
    assert sim.returncode == 0, sim_err[-3000:]
    rep = json.loads((tmp_path / "run" / "sim_report.json").read_text())
    fc = json.loads((tmp_path / "standin.json").read_text())
    print(json.dumps({"sim": rep, "standin": fc}, indent=1))     # the measured rates, with -s
    link = rep["board_link"]
    # the simulator woke the board: the board spoke only after the simulator's heartbeat
    assert link["board_heartbeat"]["autopilot"] == mavlink2.MAV_AUTOPILOT_PX4
    assert link["board_heartbeat"]["type"] == mavlink2.MAV_TYPE_FIXED_WING
    assert fc["received"]["HEARTBEAT"] >= 1 and fc["first_sent_s"] >= fc["heard_heartbeat_s"]
    assert link["first_heartbeat_sent_s"] <= link["board_heartbeat"]["at_s"]
    assert "HIL_STATE" not in fc["received"]                 # sensors only: the board ignores HIL_STATE
    # sensors streamed at the stated rates, measured at the board (wide: a loaded 2-core machine)
    assert fc["received"]["HIL_SENSOR"] > 500 and fc["received"]["HIL_GPS"] > 20
    assert 0.7 * 250 <= fc["rates_hz"]["HIL_SENSOR"] <= 1.3 * 250
    assert 0.7 * 10 <= fc["rates_hz"]["HIL_GPS"] <= 1.3 * 10
    # the board's controls were flown through the channel map: elevator = 0.2 of its limit, in
    # PX4's sign (+ nose up: δ1 = −0.2 × 25°); flags 0, as PX4 v1.14's HIL_ACTUATOR_CONTROLS stream
    assert link["controls_applied"] > 100 and link["motor_outputs"] == []
    # disarmed for its first 0.5 s: counted, and the plant waited for the armed board
    assert link["controls_disarmed"] > 10 and rep["started_after_s"] >= link["board_heartbeat"]["at_s"] + 0.25
    assert rep["steps"] == 1500 and rep["rate_hz"] == 250.0   # 6 s, one HIL_SENSOR a step
    _, sim_rows = rundir.read_sim(tmp_path / "run")
    want = -float(np.float32(elevator)) * board.PX4_FW_CHANNEL_MAP.elevator_limit_rad
    assert np.all(sim_rows[:, hc.C_D1] == pytest.approx(want, rel=1e-9))   # the plant starts with them
    # the ground station saw the board's heartbeat, asked it for SYS_HITL, got the answer back
    hbs = [m for m in seen["HEARTBEAT"] if m.get_srcSystem() == 1 and m.get_srcComponent() == 1]
    assert hbs and hbs[0].autopilot == mavlink2.MAV_AUTOPILOT_PX4
    assert fc["received"].get("PARAM_REQUEST_READ", 0) >= 1 and link["forwarded_to_board"]["PARAM_REQUEST_READ"] >= 1
    pv = seen["PARAM_VALUE"][0]
    assert pv.param_id == "SYS_HITL" and bytewise_int(pv.param_value) == 1
    assert not seen["HIL_ACTUATOR_CONTROLS"]               # consumed by the simulator, not forwarded
