"""The ground-station link core (sans-IO), driven in memory with literal wall times.

A fake client packs real MAVLink 2 frames with pymavlink and parses what the core sends;
flights are flown in memory (SimulatorCore <-> AutopilotCore over HIL bytes) with the
core's requests applied between control steps, as the asyncio shell does.
"""

from __future__ import annotations

import ast
import dataclasses
import json
import math
import random
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import took
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mav

from autopilot import ground_station as gs
from autopilot import signals as sig
from autopilot.controller import O_LAW, ControllerKind, ControllerParams
from autopilot.core import AutopilotCore
from autopilot.reference import discretise, reference_step
from sitl import scenario
from sitl.simulator import SimulatorCore

ROOT = Path(__file__).resolve().parents[1]
N_PARAMS = len(ControllerParams().parameter_table())


def short(duration_s: float, h_cmd: float = 350.0):
    sc = dataclasses.replace(scenario.load(), duration_s=duration_s, commands=(scenario.Command(0.0, h_cmd),))
    return sc


class Rig:
    """A GroundStation with clients on its links, an optional in-memory flight, a wall clock."""

    def __init__(self, links=1, config=None, params=None, sc=None, fixed=True):
        self.params = params or ControllerParams()
        self.gcs = gs.GroundStation(self.params, config or gs.GcsConfig(storage=True))
        self.addrs = [("127.0.0.1", 14550 + i) for i in range(links)]
        for i in range(links):
            self.gcs.add_link(f"l{i}", self.addrs[i] if fixed else None)
        self.clients = [mav.MAVLink(None, srcSystem=255, srcComponent=190 + i) for i in range(links)]
        self.parsers = [mav.MAVLink(None) for _ in range(links)]
        self.inbox: list[list] = [[] for _ in range(links)]
        self.now = 100.0
        self.sc = sc
        self.core = AutopilotCore(self.params, sc) if sc else AutopilotCore(self.params, short(1.0))
        self.sim = SimulatorCore(sc) if sc else None
        self.applied: list[dict] = []

    # the shell's work
    def snap(self):
        return self.core.snapshot(self.now)

    def pump(self):
        while (ev := self.gcs.next_event()) is not None:
            entry = {"after_time_us": self.core.last_time_usec}
            if isinstance(ev, gs.ParamsChanged):
                self.core.set_params(ev.params)
                self.applied.append(entry | {"event": "param", "name": ev.name, "value": ev.value})
            elif isinstance(ev, gs.AltitudeTarget):
                self.core.set_altitude_target(ev.alt_m)
                self.applied.append(entry | {"event": "altitude", "alt_m": ev.alt_m})
            else:
                self.applied.append(entry | {"event": type(ev).__name__, "ev": ev})
        for link, buf, addr in self.gcs.datagrams_to_send():
            assert addr == (self.addrs[link] if self.gcs.links[link].fixed else addr)
            for m in self.parsers[link].parse_buffer(buf) or []:
                self.inbox[link].append(m)

    def send(self, msg, link=0, addr=None):
        buf = msg.pack(self.clients[link])
        self.clients[link].seq = (self.clients[link].seq + 1) % 256
        self.gcs.receive_datagram(link, bytes(buf), addr or self.addrs[link], self.now, self.snap())
        self.pump()

    def advance(self, dt: float):
        """Run the wall clock ``dt`` seconds forward, firing every timer (the core's too) on time."""
        end = self.now + dt
        while True:
            t_core = self.core.get_timer()
            t = max(min(self.gcs.get_timer(), math.inf if t_core is None else t_core), self.now)
            if t > end:
                break
            self.now = t
            self.core.handle_timer(self.now)
            self.gcs.handle_timer(self.now, self.snap())
            self.pump()
        self.now = end

    def step(self, n: int = 1, clock: bool = False):
        """Fly n control steps (HIL bytes in memory); ``clock``: at ``now``, which arms the
        core's stale-stream failsafe (else the core has no clock and never goes stale)."""
        for _ in range(n):
            frame = self.sim.state_frame()
            reply = self.core.receive(frame, self.now if clock else None)
            assert took(self.sim, reply)

    def take(self, link=0, type_=None):
        """Messages received on ``link`` (of one type, the others stay), oldest first."""
        msgs = self.inbox[link]
        got = [m for m in msgs if type_ is None or m.get_type() == type_]
        self.inbox[link] = [m for m in msgs if not (type_ is None or m.get_type() == type_)]
        return got

    def texts(self, link=0):
        """STATUSTEXTs received, chunks (same non-zero id) joined."""
        out, last_id = [], 0
        for m in self.take(link, "STATUSTEXT"):
            if m.id and m.id == last_id:
                out[-1] += m.text
            else:
                out.append(m.text)
            last_id = m.id
        return out


def cmd_long(cmd, *p, target=(1, 1)):
    p = list(p) + [0.0] * (7 - len(p))
    return mav.MAVLink_command_long_message(target[0], target[1], cmd, 0, *p)


def cmd_int(cmd, frame, p1=0, p2=0, p3=0, p4=0, x=0, y=0, z=0.0):
    return mav.MAVLink_command_int_message(1, 1, frame, cmd, 0, 0, p1, p2, p3, p4, x, y, z)


def acks(rig, link=0):
    return [(m.command, m.result) for m in rig.take(link, "COMMAND_ACK")]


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


# ------------------------------------------------------------------------------ mission, FTP

def upload(rig, alts, link=0, frame=mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, hold_s=0.0, radius=0.0):
    rig.send(mav.MAVLink_mission_count_message(1, 1, len(alts)), link)
    for _ in alts:
        req = rig.take(link, "MISSION_REQUEST_INT")
        assert len(req) == 1
        s = req[0].seq
        rig.send(mav.MAVLink_mission_item_int_message(1, 1, s, frame, mav.MAV_CMD_NAV_WAYPOINT, 0, 1,
                                                      hold_s, radius, 0, 0, 473977420, 85455940, alts[s]), link)
    return rig.take(link, "MISSION_ACK")


def test_mission_upload_download_and_an_altitude_profile_flown_in_order():
    fast = ControllerParams().with_parameter("REF_WN2", 0.5).with_parameter("REF_2ZW", 1.5)   # quicker reference
    rig = Rig(sc=short(100.0), params=fast)
    assert [a.type for a in upload(rig, [355.0, 345.0, 352.0], radius=0.5)] == [mav.MAV_MISSION_ACCEPTED]
    rig.send(mav.MAVLink_mission_request_list_message(1, 1))
    (count,) = rig.take(0, "MISSION_COUNT")
    assert count.count == 3
    for s in range(3):
        rig.send(mav.MAVLink_mission_request_int_message(1, 1, s))
    items = rig.take(0, "MISSION_ITEM_INT")
    assert [(i.seq, i.z, i.x) for i in items] == [(0, 355.0, 473977420), (1, 345.0, 473977420), (2, 352.0, 473977420)]
    rig.step(10)
    rig.send(cmd_long(mav.MAV_CMD_MISSION_START, 0, 0))
    assert acks(rig) == [(mav.MAV_CMD_MISSION_START, mav.MAV_RESULT_ACCEPTED)]
    reached = []
    for _ in range(100):                      # 100 s of sim time, 0.1 s of wall time per second
        rig.step(1000)
        rig.advance(0.1)
        reached += [m.seq for m in rig.take(0, "MISSION_ITEM_REACHED")]
        if len(reached) == 3:
            break
    assert reached == [0, 1, 2]
    assert [a["alt_m"] for a in rig.applied if a["event"] == "altitude"] == [355.0, 345.0, 352.0]
    assert abs(rig.core.rows[-1][sig.H_EST] - 352.0) <= 0.5 and not rig.gcs.mission_active
    rig.advance(1.0)
    assert rig.take(0, "MISSION_CURRENT")[-1].mission_state == gs.MISSION_STATE_NOT_STARTED


def test_fence_and_rally_lists_are_empty_and_uploads_refused():
    rig = Rig()
    for mt in (mav.MAV_MISSION_TYPE_FENCE, mav.MAV_MISSION_TYPE_RALLY, mav.MAV_MISSION_TYPE_MISSION):
        rig.send(mav.MAVLink_mission_request_list_message(1, 1, mt))
    assert [(m.count, m.mission_type) for m in rig.take(0, "MISSION_COUNT")] == [
        (0, mav.MAV_MISSION_TYPE_FENCE), (0, mav.MAV_MISSION_TYPE_RALLY), (0, mav.MAV_MISSION_TYPE_MISSION)]
    rig.send(mav.MAVLink_mission_count_message(1, 1, 2, mav.MAV_MISSION_TYPE_FENCE))
    assert [m.type for m in rig.take(0, "MISSION_ACK")] == [mav.MAV_MISSION_UNSUPPORTED]
    ack = upload(rig, [350.0], frame=mav.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT)
    assert [m.type for m in ack] == [mav.MAV_MISSION_UNSUPPORTED_FRAME] and rig.gcs.mission == []


def test_ftp_is_nakked_at_once():
    rig = Rig()
    req = bytearray(251)
    req[0:2] = (41).to_bytes(2, "little")
    req[3] = 4                                 # OpenFileRO "@PARAM/param.pck"
    path = b"@PARAM/param.pck?withdefaults=1"
    req[4] = len(path)
    req[12:12 + len(path)] = path
    rig.send(mav.MAVLink_file_transfer_protocol_message(0, 1, 1, list(req)))
    (nak,) = rig.take(0, "FILE_TRANSFER_PROTOCOL")
    p = bytes(nak.payload)
    assert int.from_bytes(p[0:2], "little") == 42 and p[3] == gs.FTP_NAK and p[5] == 4
    assert p[12] == gs.FTP_ERR_FILE_NOT_FOUND


# ------------------------------------------------------------------------------ robustness, links

@settings(max_examples=150, deadline=None)
@given(st.lists(st.binary(min_size=0, max_size=300), min_size=1, max_size=8))
def test_garbage_never_raises_and_the_link_keeps_working(blobs):
    rig = Rig()
    for b in blobs:
        rig.gcs.receive_datagram(0, b, rig.addrs[0], rig.now, rig.snap())
    rig.pump()
    rig.take()
    rig.send(mav.MAVLink_param_request_read_message(1, 1, b"BS_K1", -1))
    assert [m.param_value for m in rig.take(0, "PARAM_VALUE")] == [5.0]


def test_corrupt_frames_are_counted_and_mavlink1_is_understood():
    rig = Rig()
    good = mav.MAVLink_param_request_read_message(1, 1, b"BS_K2", -1).pack(mav.MAVLink(None, 255, 190))
    bad = bytearray(good)
    bad[-1] ^= 0xFF
    rnd = random.Random(7)
    rig.gcs.receive_datagram(0, bytes(bad), rig.addrs[0], rig.now, rig.snap())
    rig.gcs.receive_datagram(0, bytes(rnd.randbytes(200)), rig.addrs[0], rig.now, rig.snap())
    v1 = mav.MAVLink(None, 255, 190)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    m1 = mav.MAVLink_param_request_read_message(1, 1, b"BS_K3", -1).pack(v1, force_mavlink1=True)
    rig.gcs.receive_datagram(0, bytes(m1), rig.addrs[0], rig.now, rig.snap())
    rig.pump()
    assert [m.param_id for m in rig.take(0, "PARAM_VALUE")] == ["BS_K3"]
    assert rig.gcs.links[0].stats["rx_errors"] >= 2


def test_udpin_peer_is_learnt_and_forgotten_after_the_link_timeout():
    rig = Rig(links=2, fixed=False, config=gs.GcsConfig(link_timeout_s=3.0))
    rig.advance(2.0)
    assert rig.take(0) == [] and rig.take(1) == []          # nobody to send to yet
    rig.send(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3), link=0, addr=("127.0.0.1", 40000))
    rig.advance(2.0)
    assert any(m.get_type() == "HEARTBEAT" for m in rig.take(0))
    assert rig.gcs.links[0].peer == ("127.0.0.1", 40000)
    rig.advance(2.0)
    assert rig.gcs.links[0].peer is None
    rig.take(0)
    rig.advance(2.0)
    assert rig.take(0) == []
    assert any("lost" in t for t in rig.texts(1)) is False       # link 1 has no peer either: told nobody


def test_long_statustext_is_sent_in_chunks():
    rig = Rig()
    rig.gcs.notify(mav.MAV_SEVERITY_INFO, "x" * 120)
    rig.pump()
    chunks = rig.take(0, "STATUSTEXT")
    assert [len(c.text) for c in chunks] == [50, 50, 20] and len({c.id for c in chunks}) == 1 and chunks[0].id != 0
    assert [c.chunk_seq for c in chunks] == [0, 1, 2]


def test_failsafe_and_eso_convergence_are_announced():
    rig = Rig(sc=short(11.0))                   # 10 s flown, then states at t = 10.000 and 10.001 s
    for _ in range(10):
        rig.step(1000)
        rig.advance(0.1)
    texts = rig.texts()
    assert any(t.startswith("ESO converged at t=") for t in texts)
    # the one stale-stream failsafe is the core's: reported once its stale_timeout_s has passed
    rig.step(1, clock=True)
    rig.advance(rig.core.stale_timeout_s - 0.05)
    assert not any(t.startswith("failsafe") for t in rig.texts()) and not rig.core.stale
    rig.advance(0.1)
    assert rig.core.stale and any(t.startswith("failsafe: no HIL_STATE for 0.5 s") for t in rig.texts())
    rig.advance(1.0)
    hb = rig.take(0, "HEARTBEAT")[-1]
    assert hb.system_status == mav.MAV_STATE_CRITICAL
    rig.step(1, clock=True)                     # states again: the core's failsafe ends, so does the link's
    rig.advance(0.2)
    assert "HIL link regained" in rig.texts() and not rig.core.stale
    rig.take(0, "HEARTBEAT")
    rig.send(cmd_long(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HEARTBEAT))
    assert rig.take(0, "HEARTBEAT")[-1].system_status == mav.MAV_STATE_ACTIVE


# ------------------------------------------------------------------------------ telemetry, flights

def test_telemetry_is_the_state_received_stamped_with_sim_time():
    sc = short(3.0, 360.0)
    rig = Rig(sc=sc)
    rig.step(2500)
    for msgid in (mav.MAVLINK_MSG_ID_ATTITUDE, mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mav.MAVLINK_MSG_ID_VFR_HUD,
                  mav.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT, mav.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW):
        rig.send(cmd_long(mav.MAV_CMD_REQUEST_MESSAGE, msgid))
    m = {x.get_type(): x for x in rig.take()}
    truth = rig.sim.flown()[-1]                 # the state the autopilot answered last
    out = rig.core.rows[-1]
    assert m["ATTITUDE"].time_boot_ms == 2499 and m["GLOBAL_POSITION_INT"].time_boot_ms == 2499
    assert m["ATTITUDE"].pitch == pytest.approx(truth[2 + 1], abs=1e-6)          # θ (float32 on the wire)
    assert m["ATTITUDE"].pitchspeed == pytest.approx(truth[4], abs=1e-6)
    assert m["GLOBAL_POSITION_INT"].alt == round(out[sig.H_EST] * 1000)          # the estimate, mm
    assert abs(m["GLOBAL_POSITION_INT"].alt * 1e-3 - truth[1]) < 0.01
    assert m["VFR_HUD"].airspeed == pytest.approx(sc.aircraft.V_m_s, abs=0.02)
    assert m["VFR_HUD"].alt == pytest.approx(out[sig.H_EST], abs=1e-4)
    assert m["NAV_CONTROLLER_OUTPUT"].alt_error == pytest.approx(out[sig.H_D] - out[sig.H_EST], abs=1e-5)
    assert m["SERVO_OUTPUT_RAW"].servo1_raw == round(1500 + 500 * np.float32(out[sig.DELTA1] / (25 * math.pi / 180)))
    assert m["SERVO_OUTPUT_RAW"].servo4_raw == 1000 and m["SERVO_OUTPUT_RAW"].time_usec == 2_499_000


def test_altitude_target_goes_through_the_reference_filter_and_the_vehicle_climbs():
    rig = Rig(sc=short(60.0))
    rig.step(5000)
    rig.send(cmd_long(mav.MAV_CMD_DO_CHANGE_ALTITUDE, 360.0, mav.MAV_FRAME_GLOBAL))
    j = len(rig.core.rows)                       # first step with the new command
    rig.step(55000)
    rows = np.array(rig.core.rows)
    zoh = discretise(rig.params.reference, rig.core.period_s)
    assert np.all(rows[:j + 1, sig.H_D] == rows[0, sig.H_D])         # held before (old command = h0)
    for k in range(j, len(rows) - 1):           # the filter's own recursion, bit for bit
        nxt = reference_step(zoh, rows[k, sig.H_D:sig.H_D_DOT + 1], 360.0)
        assert rows[k + 1, sig.H_D] == nxt[0] and rows[k + 1, sig.H_D_DOT] == nxt[1]
    h = rig.sim.flown()[:, 1]
    assert abs(h[-1] - 360.0) < 0.3 and h[-1] > h[j] + 9.0
    assert np.max(np.abs(rows[:, sig.Z_H])) < 0.5                  # tracked the filtered reference


def _fly(sc, with_gcs: bool, chatter: bool):
    rig = Rig(links=2, sc=sc)
    for _ in range(sc.steps // 500):
        rig.step(500)
        if with_gcs:
            rig.advance(0.05)
            if chatter:
                rig.send(mav.MAVLink_param_request_list_message(1, 1), link=0)
                rig.send(cmd_long(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_ATTITUDE), link=1)
                rig.send(mav.MAVLink_param_set_message(1, 1, b"FTCD_BETA", gs.f32(1 / 3), 9), link=1)
                rig.take(0), rig.take(1)
    return rig


def test_ground_station_traffic_does_not_perturb_the_loop():
    sc = short(10.0, 360.0)
    quiet = _fly(sc, False, False)
    busy = _fly(sc, True, True)
    # (the whole list is sent at most every PARAM_LIST_MIN_S: the rest of the chatter is throttled)
    assert busy.gcs.links[0].stats["tx"] > 200 and busy.gcs.links[0].stats["param_list_throttled"] > 10
    assert np.array_equal(np.array(quiet.core.rows), np.array(busy.core.rows))
    assert np.array_equal(quiet.sim.flown(), busy.sim.flown())


def test_gain_change_mid_flight_is_bounded_logged_and_replayable():
    sc = short(30.0, 360.0)
    rig = Rig(links=2, sc=sc)
    rig.step(8000)
    rig.send(mav.MAVLink_param_set_message(1, 1, b"BS_K1", 2.0, mav.MAV_PARAM_TYPE_REAL32), link=1)
    rig.step(3000)
    rig.send(mav.MAVLink_param_set_message(1, 1, b"EMU_W1", 6.0, mav.MAV_PARAM_TYPE_REAL32), link=0)
    rig.step(sc.steps - 11000)
    assert [(a["after_time_us"], a["name"]) for a in rig.applied] == [(7_999_000, "BS_K1"), (10_999_000, "EMU_W1")]
    rows = np.array(rig.core.rows)
    base = Rig(sc=sc)
    base.step(sc.steps)
    brows = np.array(base.core.rows)
    assert np.array_equal(rows[:8000], brows[:8000])             # identical until the change ...
    assert not np.array_equal(rows[8001:8100], brows[8001:8100])  # ... and visibly different after it
    assert np.max(np.abs(rows[:, sig.Z_H])) < 1.0 and np.all(np.abs(rows[:, sig.DELTA1]) <= 0.4364)
    # replay the logged changes at the logged times: the same flight, bit for bit
    log = json.loads(json.dumps(rig.applied))
    replay = Rig(sc=sc)
    params = replay.params
    for _ in range(sc.steps):
        for a in log:
            if a["after_time_us"] == replay.core.last_time_usec and a.get("done") is None:
                params = params.with_parameter(a["name"], a["value"])
                replay.core.set_params(params)
                a["done"] = True
        replay.step(1)
    assert np.array_equal(np.array(replay.core.rows), rows)


def test_replies_are_framed_as_taken_and_parameter_lists_stream_between_other_messages():
    # the shell takes a few datagrams per event-loop turn (autopilot.process): a list of 56
    # PARAM_VALUEs is a cursor, not 56 frames made at once, and what is queued meanwhile
    # (here a heartbeat and the streams of the first timer) goes out first
    rig = Rig(links=2)
    gcs, snap = rig.gcs, rig.snap()
    for link in (0, 1):
        buf = bytes(mav.MAVLink_param_request_list_message(1, 1).pack(rig.clients[link]))
        gcs.receive_datagram(link, buf, rig.addrs[link], rig.now, snap)
    assert gcs.has_output() and gcs.links[0].stats["tx"] == 0       # nothing framed yet
    first = gcs.datagrams_to_send(3)
    assert len(first) == 3 and gcs.links[0].stats["tx"] + gcs.links[1].stats["tx"] == 3
    gcs.handle_timer(rig.now, snap)
    rest = gcs.datagrams_to_send()
    assert not gcs.has_output() and gcs.datagrams_to_send(5) == []
    msgs = [(link, m) for link, buf, addr in first + rest for m in rig.parsers[link].parse_buffer(buf)]
    kinds = [m.get_type() for _, m in msgs]
    j = kinds.index("HEARTBEAT")
    assert set(kinds[:3]) == {"PARAM_VALUE"} and "PARAM_VALUE" not in kinds[3:j + 1]   # queued first
    assert kinds[j:].count("HEARTBEAT") == 2 and kinds.count("PARAM_VALUE") == 2 * N_PARAMS
    for link in (0, 1):                             # each list whole, in order, its own sequence numbers
        mine = [m for k, m in msgs if k == link]
        assert [m.param_index for m in mine if m.get_type() == "PARAM_VALUE"] == list(range(N_PARAMS))
        assert [m.get_seq() for m in mine] == list(range(len(mine)))
    links = [k for k, m in msgs if m.get_type() == "PARAM_VALUE"]
    assert links[:6] == [0, 1, 0, 1, 0, 1]         # the two lists take turns
