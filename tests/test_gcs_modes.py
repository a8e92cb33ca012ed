"""What PX4 answers a ground station and ours did not (issue 19, 4(b); the table is in
docs/ground-stations-vs-px4.md): PX4's flight modes in HEARTBEAT and MAV_CMD_DO_SET_MODE as
MAVSDK sends them (Hold, Mission), GPS_RAW_INT, ALTITUDE and FLIGHT_INFORMATION. Sans-IO: a
pymavlink client against the link core with an in-memory flight (``gcs_rig.Rig``);
the same through MAVSDK and MAVProxy over UDP is ``tests/test_gcs_vs_px4.py``.
"""

from __future__ import annotations

from gcs_rig import Rig, acks, cmd_long, short, upload
from pymavlink.dialects.v20 import common as mav

from autopilot import ground_station as gs
from autopilot import signals as sig
from autopilot.controller import ControllerKind, ControllerParams

POSCTL = 3 << 16                       # px4_custom_mode.h: main mode 3 (POSCTL), sub 0
AUTO_LOITER = 4 << 16 | 3 << 24        # main 4 (AUTO), sub 3 (LOITER): MAVSDK's "Hold"
AUTO_MISSION = 4 << 16 | 4 << 24       # main 4, sub 4 (MISSION)


def set_mode(main: int, sub: int = 0):
    """MAV_CMD_DO_SET_MODE exactly as MAVSDK sends a PX4 mode (system_impl.cpp: make_command_flight_mode)."""
    return cmd_long(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)


def heartbeat(rig):
    rig.advance(1.0)
    return rig.take(0, "HEARTBEAT")[-1]


def flying(duration_s: float = 100.0, params=None) -> Rig:
    rig = Rig(sc=short(duration_s), params=params)
    rig.step(10)
    rig.advance(0.1)
    rig.take()
    return rig


def test_modes_in_heartbeat_as_px4_encodes_them_controller_kind_kept_in_the_low_bits():
    rig = Rig(sc=short(5.0), params=ControllerParams().with_parameter("CTRL_KIND", float(ControllerKind.PID)))
    assert heartbeat(rig).custom_mode == int(ControllerKind.PID)          # before the first state: no mode
    rig.step(10)
    hb = heartbeat(rig)
    assert hb.custom_mode == POSCTL | int(ControllerKind.PID) and hb.custom_mode & 0xFFFF == ControllerKind.PID
    rig.send(cmd_long(mav.MAV_CMD_DO_CHANGE_ALTITUDE, 355.0, mav.MAV_FRAME_GLOBAL))
    assert acks(rig) == [(mav.MAV_CMD_DO_CHANGE_ALTITUDE, mav.MAV_RESULT_ACCEPTED)]
    assert heartbeat(rig).custom_mode == AUTO_LOITER | int(ControllerKind.PID)   # a target: PX4 says Hold


def test_hold_holds_the_altitude_estimate_and_pauses_a_mission():
    rig = flying()
    rig.step(2000)
    assert [a.type for a in upload(rig, [360.0, 370.0])] == [mav.MAV_MISSION_ACCEPTED]
    rig.send(set_mode(4, 4))                                                  # MAVSDK mission.start_mission
    assert acks(rig) == [(mav.MAV_CMD_DO_SET_MODE, mav.MAV_RESULT_ACCEPTED)]
    hb = heartbeat(rig)
    assert hb.custom_mode == AUTO_MISSION and hb.base_mode & mav.MAV_MODE_FLAG_AUTO_ENABLED
    assert rig.applied[-1]["alt_m"] == 360.0 and rig.gcs.mission_active
    rig.step(1500)
    h_now = rig.core.rows[-1][sig.H_EST]
    rig.send(set_mode(4, 3))                                                  # MAVSDK action.hold / pause_mission
    assert acks(rig) == [(mav.MAV_CMD_DO_SET_MODE, mav.MAV_RESULT_ACCEPTED)]
    assert not rig.gcs.mission_active
    assert rig.applied[-1]["event"] == "altitude" and abs(rig.applied[-1]["alt_m"] - h_now) < 0.01
    assert heartbeat(rig).custom_mode == AUTO_LOITER
    assert rig.take(0, "MISSION_CURRENT")[-1].mission_state == 2            # MISSION_STATE_NOT_STARTED: paused
    assert "mission paused (hold)" in " ".join(rig.texts())
    rig.send(set_mode(4, 4))                                                  # resumed at the current item
    assert acks(rig) == [(mav.MAV_CMD_DO_SET_MODE, mav.MAV_RESULT_ACCEPTED)]
    assert rig.applied[-1]["alt_m"] == 360.0 and heartbeat(rig).custom_mode == AUTO_MISSION


def test_a_finished_mission_holds_as_px4_loiters():
    fast = ControllerParams().with_parameter("REF_WN2", 0.5).with_parameter("REF_2ZW", 1.5)
    rig = flying(params=fast)
    upload(rig, [352.0], radius=1.0)
    rig.send(set_mode(4, 4))
    for _ in range(60):
        rig.step(1000)
        rig.advance(0.1)
        if not rig.gcs.mission_active:
            break
    assert not rig.gcs.mission_active and heartbeat(rig).custom_mode == AUTO_LOITER


def test_unsupported_modes_are_refused_with_a_reason_and_position_only_as_it_is():
    rig = Rig(sc=short(5.0))
    rig.send(set_mode(4, 3))                                                  # hold before any state
    assert acks(rig) == [(mav.MAV_CMD_DO_SET_MODE, mav.MAV_RESULT_TEMPORARILY_REJECTED)]
    rig.step(10)
    rig.advance(0.1)
    rig.take()
    rig.send(set_mode(3))                                                     # POSCTL: it is the mode
    assert acks(rig) == [(mav.MAV_CMD_DO_SET_MODE, mav.MAV_RESULT_ACCEPTED)]
    for main, sub in ((4, 2), (4, 5), (4, 6), (6, 0)):                       # takeoff, RTL, land, offboard
        rig.send(set_mode(main, sub))
        assert acks(rig) == [(mav.MAV_CMD_DO_SET_MODE, mav.MAV_RESULT_DENIED)], (main, sub)
    assert "mode main 4 sub 2 not supported" in " ".join(rig.texts())
    rig.send(cmd_long(mav.MAV_CMD_DO_CHANGE_ALTITUDE, 355.0, mav.MAV_FRAME_GLOBAL))
    rig.take()
    rig.send(set_mode(3))                                                     # POSCTL after a target
    assert acks(rig) == [(mav.MAV_CMD_DO_SET_MODE, mav.MAV_RESULT_DENIED)]
    assert "not resumed" in " ".join(rig.texts())
    rig.send(cmd_long(mav.MAV_CMD_DO_SET_MODE, 1, 4, 3.5))                   # a sub mode that is no integer
    assert acks(rig) == [(mav.MAV_CMD_DO_SET_MODE, mav.MAV_RESULT_DENIED)]


def test_gps_raw_int_altitude_and_flight_information():
    rig = Rig(sc=short(5.0))
    rig.advance(3.0)
    assert rig.take(0, "GPS_RAW_INT") == []                                   # no position yet
    rig.step(2000)
    rig.advance(3.0)
    gps = rig.take(0, "GPS_RAW_INT")
    assert len(gps) == 3                                                      # 1 Hz of wall time
    g = gps[-1]
    state = rig.core.snapshot(rig.now).state                                  # SI ...
    wire = [int(v) for v in rig.core.estimator.v_last[7:10]]                  # ... of the HIL_STATE's integers
    assert (g.fix_type, g.lat, g.lon, g.alt) == (mav.GPS_FIX_TYPE_3D_FIX, *wire)   # back to them exactly
    assert state.lat_deg == wire[0] * 1e-7 and state.alt_m == wire[2] * 1e-3
    assert (g.satellites_visible, g.eph, g.epv) == (255, 65535, 65535)        # unknown, as MAVLink says
    assert g.time_usec == rig.core.last_time_usec and 2150 < g.vel < 2250     # ~21.9 m/s ground speed
    alt = rig.take(0, "ALTITUDE")
    assert len(alt) == 3 and alt[-1].altitude_amsl == gs.f32(rig.core.rows[-1][sig.H_EST])   # float32 on the wire
    rig.send(cmd_long(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_FLIGHT_INFORMATION))
    assert acks(rig) == [(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_RESULT_ACCEPTED)]
    (fi,) = rig.take(0, "FLIGHT_INFORMATION")
    assert fi.time_boot_ms == rig.core.last_time_usec // 1000 and fi.arming_time_utc == 0
