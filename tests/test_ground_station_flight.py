"""The ground-station link core (sans-IO), driven in memory with literal wall times: missions,
fence and rally, FTP, robustness of the links, and telemetry in flights (identity, parameters,
commands: test_ground_station.py; the rig: gcs_rig.py)."""

from __future__ import annotations

import json
import math
import random

import numpy as np
import pytest
from gcs_rig import N_PARAMS, Rig, acks, cmd_long, short, upload
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mav

from autopilot import ground_station as gs
from autopilot import signals as sig
from autopilot.controller import ControllerParams
from autopilot.reference import discretise, reference_step

# ------------------------------------------------------------------------------ mission, FTP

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
