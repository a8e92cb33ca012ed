"""The ground-station link core (sans-IO), driven in memory with literal wall times: identity,
parameters, commands (missions, FTP, robustness and flights: test_ground_station_flight.py).

A fake client packs real MAVLink 2 frames with pymavlink and parses what the core sends;
flights are flown in memory (SimulatorCore <-> AutopilotCore over HIL bytes) with the
core's requests applied between control steps, as the asyncio shell does.
"""

from __future__ import annotations

import ast
import subprocess
import sys

import numpy as np
from gcs_rig import N_PARAMS, ROOT, Rig, acks, cmd_int, cmd_long, short
from pymavlink.dialects.v20 import common as mav

from autopilot import ground_station as gs
from autopilot import signals as sig
from autopilot.controller import O_LAW, ControllerKind, ControllerParams

# ------------------------------------------------------------------------------ sans-IO

def test_core_module_imports_no_event_loop_socket_or_clock():
    modules = sorted((ROOT / "autopilot" / "ground_station").glob("*.py"))
    assert {p.stem for p in modules} >= {"__init__", "link", "params", "commands", "missions", "streams",
                                          "statustext", "ftp"}
    names = set()
    for path in modules:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names.update(a.name.split(".")[0] for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module:
                names.add(node.module.split(".")[0])
    assert names & {"asyncio", "socket", "time", "rerun", "select", "threading"} == set()
    probe = ("import sys, autopilot.ground_station; "
             "print(sorted(m for m in ('asyncio', 'rerun') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=120,
                         env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


# ------------------------------------------------------------------------------ identity

def test_heartbeat_at_1hz_on_wall_clock_with_identity_and_mode():
    rig = Rig(sc=short(5.0))
    rig.advance(5.5)
    hbs = rig.take(0, "HEARTBEAT")
    assert len(hbs) == 6                       # t = 0, 1, ..., 5 s of wall time
    hb = hbs[-1]
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == mav.MAV_COMP_ID_AUTOPILOT1
    assert hb.type == mav.MAV_TYPE_FIXED_WING and hb.custom_mode == int(ControllerKind.ESO)
    assert hb.base_mode & mav.MAV_MODE_FLAG_HIL_ENABLED and hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED and hb.system_status == mav.MAV_STATE_STANDBY
    rig.step(3000)                              # 3 s of sim time take no wall time here
    rig.advance(1.0)
    msgs = rig.take()
    hb = [m for m in msgs if m.get_type() == "HEARTBEAT"][-1]
    assert hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED and hb.system_status == mav.MAV_STATE_ACTIVE
    assert any("controller ESO engaged at t=2.999 s" in m.text for m in msgs if m.get_type() == "STATUSTEXT")


def test_sys_status_bits_are_honest_and_alarm_free():
    rig = Rig(sc=short(2.0))
    rig.step(10)
    rig.advance(1.1)
    s = rig.take(0, "SYS_STATUS")[-1]
    present, enabled, health = (s.onboard_control_sensors_present, s.onboard_control_sensors_enabled,
                                s.onboard_control_sensors_health)
    assert present == enabled and health & present == present        # everything present is healthy
    assert health & mav.MAV_SYS_STATUS_GEOFENCE and not present & mav.MAV_SYS_STATUS_GEOFENCE  # no fence, no breach
    assert present & mav.MAV_SYS_STATUS_PREARM_CHECK and present & mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    assert s.battery_remaining == -1 and s.voltage_battery == 65535   # no battery: unknown, not empty


def test_autopilot_version_capabilities_on_request():
    rig = Rig()
    rig.send(cmd_long(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
    msgs = rig.take()
    assert [m.get_type() for m in msgs if m.get_type() != "HEARTBEAT"] == ["COMMAND_ACK", "AUTOPILOT_VERSION"]
    ack, ver = [m for m in msgs if m.get_type() != "HEARTBEAT"]
    assert ack.result == mav.MAV_RESULT_ACCEPTED and (ack.target_system, ack.target_component) == (255, 190)
    for bit in (mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2, mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT,
                mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT):
        assert ver.capabilities & bit
    assert not ver.capabilities & (mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                                   | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)   # all REAL32


# ------------------------------------------------------------------------------ parameters

def test_param_request_list_sends_every_value_in_index_order_with_the_count():
    rig = Rig()
    rig.send(mav.MAVLink_param_request_list_message(1, 1))
    vals = rig.take(0, "PARAM_VALUE")
    table = ControllerParams().parameter_table()
    assert [v.param_index for v in vals] == list(range(N_PARAMS))
    assert {v.param_count for v in vals} == {N_PARAMS}
    assert {v.param_type for v in vals} == {mav.MAV_PARAM_TYPE_REAL32}
    assert [v.param_id for v in vals] == [r[0] for r in table]
    assert [v.param_value for v in vals] == [gs.f32(r[1]) for r in table]
    names = {r[0] for r in table}
    for needed in ("BS_K1", "BS_K2", "BS_K3", "BS_K4", "BS_LAMBDA1", "EMU_W1", "EMU_S1", "EQ_W3", "EQ_S2",
                   "FTCD_EPS", "FTCD_BETA", "FTCD_EPS_B", "EST_K_H", "BS_DE_LIM"):
        assert needed in names


def test_param_request_read_by_name_and_by_index():
    rig = Rig()
    rig.send(mav.MAVLink_param_request_read_message(1, 1, b"BS_K3", -1))
    rig.send(mav.MAVLink_param_request_read_message(1, 1, b"", 4))
    rig.send(mav.MAVLink_param_request_read_message(1, 1, b"NO_SUCH", -1))
    vals = rig.take(0, "PARAM_VALUE")
    assert [(v.param_id, v.param_value, v.param_index) for v in vals] == [("BS_K3", 8.0, 3), ("BS_K4", 10.0, 4)]


def test_param_set_is_checked_applied_from_the_next_step_and_echoed_on_every_link():
    rig = Rig(links=2, sc=short(1.0))
    rig.step(100)
    rig.send(mav.MAVLink_param_set_message(1, 1, b"BS_K1", 6.25, mav.MAV_PARAM_TYPE_REAL32), link=0)
    for link in (0, 1):
        v = rig.take(link, "PARAM_VALUE")
        assert [(x.param_id, x.param_value, x.param_index) for x in v] == [("BS_K1", 6.25, 1)]
    assert rig.applied == [{"after_time_us": 99_000, "event": "param", "name": "BS_K1", "value": 6.25}]
    assert rig.core.params.law.k1 == 6.25 and rig.gcs.params.law.k1 == 6.25
    rig.step(1)                                   # the next step runs with it
    assert rig.core.pc[O_LAW] == 6.25               # BS_K1: the law's first parameter


def test_param_set_out_of_bounds_is_rejected_with_the_old_value_and_a_reason():
    rig = Rig(links=2)
    rig.send(mav.MAVLink_param_set_message(1, 1, b"BS_K2", 0.1, mav.MAV_PARAM_TYPE_REAL32))
    v = rig.take(0)
    echoed = [m for m in v if m.get_type() == "PARAM_VALUE"]
    assert [(m.param_id, m.param_value) for m in echoed] == [("BS_K2", 7.0)]
    why = [m.text for m in v if m.get_type() == "STATUSTEXT"]
    assert why == ["param BS_K2=0.1 rejected: outside [0.5, 100]"]
    assert rig.texts(1) == why                    # every ground station hears why
    assert rig.applied == [] and rig.gcs.params == ControllerParams()
    rig.send(mav.MAVLink_param_set_message(1, 1, b"EMU_S2", 0.9, mav.MAV_PARAM_TYPE_REAL32))  # ς2 < ς1 violated
    assert "rejected" in rig.texts()[0] and rig.applied == []
    rig.send(mav.MAVLink_param_set_message(1, 1, b"BS_K1", float("nan"), mav.MAV_PARAM_TYPE_REAL32))
    assert "not finite" in rig.texts()[0] and rig.applied == []


def test_param_set_of_another_type_or_name_is_refused():
    rig = Rig()
    rig.send(mav.MAVLink_param_set_message(1, 1, b"BS_K1", 6.0, mav.MAV_PARAM_TYPE_INT32))
    msgs = rig.take()
    assert [(m.param_id, m.param_value) for m in msgs if m.get_type() == "PARAM_VALUE"] == [("BS_K1", 5.0)]
    assert any("REAL32" in m.text for m in msgs if m.get_type() == "STATUSTEXT")
    rig.send(mav.MAVLink_param_set_message(1, 1, b"BS_K9", 6.0, mav.MAV_PARAM_TYPE_REAL32))
    assert rig.texts() == ["param set: no parameter BS_K9"] and rig.applied == []


def test_writing_back_the_float32_value_read_changes_nothing():
    rig = Rig()
    beta = ControllerParams().ftcd.beta            # 1/3: not a float32
    rig.send(mav.MAVLink_param_set_message(1, 1, b"FTCD_BETA", gs.f32(beta), mav.MAV_PARAM_TYPE_REAL32))
    assert [m.param_value for m in rig.take(0, "PARAM_VALUE")] == [gs.f32(beta)]
    assert rig.applied == [] and rig.gcs.params.ftcd.beta == beta


def test_controller_kind_changes_before_flight_only():
    rig = Rig(sc=short(1.0))
    rig.send(cmd_long(mav.MAV_CMD_DO_SET_MODE, 1, 2))          # custom mode 2 = PID, on the ground
    assert acks(rig) == [(mav.MAV_CMD_DO_SET_MODE, mav.MAV_RESULT_ACCEPTED)]
    assert rig.core.params.kind == ControllerKind.PID
    rig.send(mav.MAVLink_param_set_message(1, 1, b"CTRL_KIND", 0.0, mav.MAV_PARAM_TYPE_REAL32))
    assert rig.core.params.kind == ControllerKind.ESO
    rig.step(5)
    rig.advance(0.2)
    rig.take()
    rig.send(mav.MAVLink_param_set_message(1, 1, b"CTRL_KIND", 1.0, mav.MAV_PARAM_TYPE_REAL32))
    assert "controller cannot change in flight" in rig.texts()[0]
    rig.send(cmd_long(mav.MAV_CMD_DO_SET_MODE, 1, 1))
    assert acks(rig) == [(mav.MAV_CMD_DO_SET_MODE, mav.MAV_RESULT_DENIED)]
    assert rig.core.params.kind == ControllerKind.ESO


def test_parameter_storage_writes_changed_values_and_reads_them_back(tmp_path):
    rig = Rig()
    rig.send(mav.MAVLink_param_set_message(1, 1, b"BS_K4", 12.0, mav.MAV_PARAM_TYPE_REAL32))
    rig.send(cmd_long(mav.MAV_CMD_PREFLIGHT_STORAGE, 1))
    store = [a["ev"] for a in rig.applied if a["event"] == "StoreParams"]
    assert len(store) == 1 and gs.parse_param_file(store[0].text) == [("BS_K4", 12.0)]
    rig.send(cmd_long(mav.MAV_CMD_PREFLIGHT_STORAGE, 2))       # defaults
    assert rig.core.params == ControllerParams()
    rig.send(cmd_long(mav.MAV_CMD_PREFLIGHT_STORAGE, 0))       # read back
    assert rig.applied[-1]["event"] == "LoadParams"
    rig.gcs.load_param_text(store[0].text)
    rig.pump()
    assert rig.core.params.law.k4 == 12.0
    assert [r for _, r in acks(rig)] == [mav.MAV_RESULT_ACCEPTED] * 3
    assert gs.apply_param_file(ControllerParams(), "1 1 BS_K1 2.5 9\nBS_K2,3.0\n").law.k2 == 3.0   # QGC, csv
    no_file = Rig(config=gs.GcsConfig(storage=False))
    no_file.send(cmd_long(mav.MAV_CMD_PREFLIGHT_STORAGE, 1))
    assert acks(no_file) == [(mav.MAV_CMD_PREFLIGHT_STORAGE, mav.MAV_RESULT_DENIED)]


# ------------------------------------------------------------------------------ commands

def test_every_command_gets_an_ack_to_its_sender_unsupported_when_unknown():
    rig = Rig(links=2)
    rig.send(cmd_long(mav.MAV_CMD_NAV_TAKEOFF), link=1)
    rig.send(cmd_int(mav.MAV_CMD_DO_SET_ROI_LOCATION, mav.MAV_FRAME_GLOBAL_INT), link=1)
    rig.send(cmd_long(mav.MAV_CMD_NAV_TAKEOFF, target=(7, 1)), link=1)       # another vehicle: not ours
    got = rig.take(1, "COMMAND_ACK")
    assert [(m.command, m.result) for m in got] == [(mav.MAV_CMD_NAV_TAKEOFF, mav.MAV_RESULT_UNSUPPORTED),
                                                    (mav.MAV_CMD_DO_SET_ROI_LOCATION, mav.MAV_RESULT_UNSUPPORTED)]
    assert {(m.target_system, m.target_component) for m in got} == {(255, 191)}
    assert rig.take(0, "COMMAND_ACK") == []


def test_message_interval_and_request_message_per_link():
    rig = Rig(links=2, sc=short(2.0))
    rig.step(10)
    rig.send(cmd_long(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, 20_000), link=0)   # 50 Hz
    rig.send(cmd_long(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_VFR_HUD, -1), link=1)       # off
    rig.send(cmd_long(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000), link=1)
    assert acks(rig, 1) == [(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAV_RESULT_ACCEPTED),
                            (mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAV_RESULT_UNSUPPORTED)]
    rig.take(0)
    rig.advance(2.0)
    msgs0, msgs1 = rig.take(0), rig.take(1)
    n = {(k, t): sum(m.get_type() == t for m in ms) for k, ms in ((0, msgs0), (1, msgs1))
         for t in ("ATTITUDE", "VFR_HUD", "NAMED_VALUE_FLOAT", "DEBUG_FLOAT_ARRAY")}
    assert 99 <= n[0, "ATTITUDE"] <= 101 and 19 <= n[1, "ATTITUDE"] <= 21   # 50 Hz vs default 10 Hz
    assert n[1, "VFR_HUD"] == 0 and 7 <= n[0, "VFR_HUD"] <= 9
    assert n[0, "NAMED_VALUE_FLOAT"] >= 4 * len(gs.NAMED_VALUES) and n[0, "DEBUG_FLOAT_ARRAY"] == 0
    rig.send(cmd_long(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_DEBUG_FLOAT_ARRAY), link=1)
    got = rig.take(1)
    arr = [m for m in got if m.get_type() == "DEBUG_FLOAT_ARRAY"]
    assert len(arr) == 1 and arr[0].name == "CTRL" and arr[0].time_usec == rig.core.last_time_usec
    assert np.allclose(arr[0].data[:sig.N_OUT], rig.core.rows[-1], rtol=1e-6, atol=1e-30)
    rig.send(cmd_long(mav.MAV_CMD_GET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE), link=0)
    iv = rig.take(0, "MESSAGE_INTERVAL")
    assert [(m.message_id, m.interval_us) for m in iv] == [(mav.MAVLINK_MSG_ID_ATTITUDE, 20_000)]
    rig.send(cmd_long(mav.MAV_CMD_REQUEST_MESSAGE, 12345), link=0)
    assert acks(rig, 0) == [(mav.MAV_CMD_GET_MESSAGE_INTERVAL, mav.MAV_RESULT_ACCEPTED),
                            (mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_RESULT_UNSUPPORTED)]


def test_streams_before_the_first_state_only_carry_health():
    rig = Rig()
    rig.send(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
    rig.advance(2.0)
    types = {m.get_type() for m in rig.take()}
    assert {"HEARTBEAT", "SYS_STATUS", "EXTENDED_SYS_STATE"} <= types
    assert types.isdisjoint({"ATTITUDE", "GLOBAL_POSITION_INT", "VFR_HUD", "SERVO_OUTPUT_RAW"})
    rig.send(cmd_long(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_ATTITUDE))
    assert acks(rig) == [(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_RESULT_TEMPORARILY_REJECTED)]


def test_altitude_targets_from_every_client_form():
    rig = Rig(config=gs.GcsConfig(alt_min_m=100.0, alt_max_m=1000.0, home_alt_m=10.0))
    R = mav.MAV_RESULT_ACCEPTED
    rig.send(cmd_long(mav.MAV_CMD_DO_CHANGE_ALTITUDE, 400.0, mav.MAV_FRAME_GLOBAL))
    rig.send(cmd_long(mav.MAV_CMD_DO_CHANGE_ALTITUDE, 400.0, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT))
    rig.send(cmd_int(mav.MAV_CMD_DO_REPOSITION, mav.MAV_FRAME_GLOBAL_INT, -1, 0, 0, 0, 0, 0, 420.0))
    rig.send(cmd_int(mav.MAV_CMD_DO_REPOSITION, mav.MAV_FRAME_GLOBAL_INT, -1, 0, 0, 0, 0, 0, float("nan")))
    rig.send(cmd_long(mav.MAV_CMD_DO_REPOSITION, -1, 0, 0, 0, 0, 0, 430.0))
    rig.send(mav.MAVLink_set_position_target_global_int_message(0, 1, 1, mav.MAV_FRAME_GLOBAL_INT, 0xFF8, 0, 0,
                                                                 440.0, 0, 0, 0, 0, 0, 0, 0, 0))
    rig.send(mav.MAVLink_set_position_target_global_int_message(0, 1, 1, mav.MAV_FRAME_GLOBAL_INT,
                                                                 mav.POSITION_TARGET_TYPEMASK_Z_IGNORE, 0, 0,
                                                                 999.0, 0, 0, 0, 0, 0, 0, 0, 0))
    rig.send(mav.MAVLink_mission_item_message(1, 1, 0, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_CMD_NAV_WAYPOINT,
                                              3, 1, 0, 0, 0, 0, 0, 0, 450.0))      # MAVProxy changealt
    rig.send(mav.MAVLink_mission_item_int_message(1, 1, 0, mav.MAV_FRAME_GLOBAL_INT, mav.MAV_CMD_NAV_WAYPOINT,
                                                  2, 1, 0, 0, 0, 0, 0, 0, 470.0))  # guided
    assert [a["alt_m"] for a in rig.applied] == [400.0, 410.0, 420.0, 430.0, 440.0, 460.0, 470.0]
    assert rig.core.h_cmd_override == 470.0
    msgs = rig.take()
    assert [m.result for m in msgs if m.get_type() == "COMMAND_ACK"] == [R] * 5
    assert [m.type for m in msgs if m.get_type() == "MISSION_ACK"] == [mav.MAV_MISSION_ACCEPTED] * 2
    # outside the configured limits, or a frame we cannot honour: refused, nothing changes
    rig.send(cmd_long(mav.MAV_CMD_DO_CHANGE_ALTITUDE, 5000.0, mav.MAV_FRAME_GLOBAL))
    rig.send(cmd_long(mav.MAV_CMD_DO_CHANGE_ALTITUDE, 400.0, mav.MAV_FRAME_GLOBAL_TERRAIN_ALT))
    rig.send(mav.MAVLink_mission_item_message(1, 1, 0, mav.MAV_FRAME_GLOBAL, mav.MAV_CMD_NAV_WAYPOINT,
                                              3, 1, 0, 0, 0, 0, 0, 0, 50.0))
    assert [m.type for m in rig.take(0, "MISSION_ACK")] == [mav.MAV_MISSION_DENIED]
    assert rig.texts() == ["DO_CHANGE_ALTITUDE: 5000 m outside [100, 1000]",
                           "DO_CHANGE_ALTITUDE: altitude frame 10 not supported",
                           "guided MISSION_ITEM: 50 m outside [100, 1000]"]
    assert [r for _, r in acks(rig)] == [mav.MAV_RESULT_DENIED] * 2
    assert rig.core.h_cmd_override == 470.0 and len(rig.applied) == 7


def test_arm_and_disarm_answers():
    rig = Rig(sc=short(1.0))
    rig.send(cmd_long(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    rig.step(3)
    rig.advance(0.2)
    rig.take()
    rig.send(cmd_long(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0))
    msgs = rig.take()
    assert [m.result for m in msgs if m.get_type() == "COMMAND_ACK"] == [mav.MAV_RESULT_DENIED]
