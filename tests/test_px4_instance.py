"""PX4 instance management and the ground-station core (no PX4 process: fast)."""

from __future__ import annotations

import math
import os
import socket

import pytest
from pymavlink.dialects.v20 import common as mav

from sitl.px4 import gcs
from sitl.px4 import instance as px4i

PX4_DIR = px4i.default_px4_dir()
HAVE_PX4 = (PX4_DIR / "bin" / "px4").exists()


def test_claim_is_exclusive_and_released():
    a = px4i.claim_instance()
    try:
        assert a.number in px4i.AUTO_INSTANCES
        b = px4i.claim_instance()           # another flight gets another instance
        try:
            assert b.number != a.number
        finally:
            b.release()
        with pytest.raises(px4i.Px4Error, match="held by another"):
            px4i.claim_instance(a.number)
    finally:
        a.release()
    assert not a.path.exists()
    px4i.claim_instance(a.number).release()   # free again


def test_instance_with_a_bound_port_is_skipped():
    n = px4i.AUTO_INSTANCES[0]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("0.0.0.0", px4i.GCS_UDP_LOCAL_BASE + n))
        except OSError:
            pytest.skip("the port is taken by something else here")
        assert "UDP" in px4i.instance_in_use(n)
        c = px4i.claim_instance()
        try:
            assert c.number != n
        finally:
            c.release()


def test_missing_px4_dir_is_named(tmp_path):
    with pytest.raises(px4i.Px4Error, match="px4 binary"):
        px4i.resolve_px4_dir(tmp_path)


@pytest.mark.skipif(not HAVE_PX4, reason=f"PX4 SITL not found at {PX4_DIR}")
def test_overlays_link_the_package_and_add_ours(tmp_path):
    d = px4i.resolve_px4_dir(None)
    etc = px4i.make_overlay(d, tmp_path / "etc")
    posix = etc / "init.d-posix"
    assert (posix / "rcS").is_symlink() and (posix / "rcS").resolve() == (d / "etc/init.d-posix/rcS").resolve()
    ours = posix / "px4-rc.mavlink"
    assert not ours.is_symlink() and px4i.GCS_PORT_ENV in ours.read_text()
    assert (posix / "airframes" / f"{px4i.SAUCER_AIRFRAME}_saucer_sitl").read_text().count("param set-default") > 20
    assert (posix / "airframes" / px4i.BASE_AIRFRAME_FILE).is_symlink()
    wd = px4i.prepare(d, tmp_path / "wd")
    assert (wd.etc / "init.d-posix" / "px4-rc.mavlink").read_text() == ours.read_text()
    b = wd.bindir
    assert os.path.realpath(b / "px4-param") == os.path.realpath(d / "bin" / "px4")
    assert os.path.realpath(b / "px4-shutdown") == os.path.realpath(d / "bin" / "px4")
    # the simulator reads the same airframe for its channel map (one source)
    from sitl.px4.airframe import px4_channel_map
    cm = px4_channel_map(wd.romfs, px4i.SAUCER_AIRFRAME)
    assert cm == px4_channel_map(d, 1030) and cm.elevator == 7


def test_every_airframe_value_is_explained():
    text = px4i.romfs_file(f"init.d-posix/airframes/{px4i.SAUCER_AIRFRAME}_saucer_sitl")
    lines = [ln for ln in text.splitlines() if ln.startswith("param set-default")]
    assert lines and all("#" in ln for ln in lines), [ln for ln in lines if "#" not in ln]


def _msg(m, t_ms=None, sysid=2):
    if t_ms is not None:
        m.time_boot_ms = t_ms
    m._header = mav.MAVLink_header(m.id, srcSystem=sysid, srcComponent=1)
    return m


def test_ground_station_sequence():
    gs = gcs.GroundStation(((0.0, 450.0), (30.0, 400.0)), 0.0, target_system=2)
    hb = lambda base, custom: _msg(mav.MAVLink_heartbeat_message(1, 12, base, custom, 3, 3))  # noqa: E731
    assert gs.receive(hb(0, 0)) == []                      # no PX4 time yet
    out = gs.receive(_msg(mav.MAVLink_attitude_message(1000, 0, 0.06, 0, 0, 0, 0), 1000))
    assert {o.get_type() for o in out} == {"HEARTBEAT", "MANUAL_CONTROL"}
    flags = (mav.ESTIMATOR_ATTITUDE | mav.ESTIMATOR_VELOCITY_VERT | mav.ESTIMATOR_POS_HORIZ_ABS
             | mav.ESTIMATOR_POS_VERT_ABS)
    gs.receive(_msg(mav.MAVLink_estimator_status_message(2_000_000, flags, 0, 0, 0, 0, 0, 0, 0, 0)))
    out = gs.receive(_msg(mav.MAVLink_global_position_int_message(2100, 473977420, 85455940, 350000, 0,
                                                                   2189, 0, 0, 0), 2100))
    assert gs.phase == "arming"
    assert [o.command for o in out if o.get_type() == "COMMAND_LONG"] == [mav.MAV_CMD_DO_SET_MODE]
    gs.receive(hb(0, gcs.PX4_MAIN_MODE_POSCTL << 16))
    out = gs.receive(_msg(mav.MAVLink_attitude_message(3200, 0, 0.06, 0, 0, 0, 0), 3200))
    assert [o.command for o in out if o.get_type() == "COMMAND_LONG"] == [mav.MAV_CMD_COMPONENT_ARM_DISARM]
    out = gs.receive(_msg(mav.MAVLink_command_ack_message(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)))
    assert gs.armed and gs.armed_time_s == pytest.approx(3.2)
    rep = [o for o in out if o.get_type() == "COMMAND_INT"]
    assert len(rep) == 1 and rep[0].command == mav.MAV_CMD_DO_REPOSITION and rep[0].z == 450.0
    assert rep[0].param2 == mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
    assert rep[0].x > 473977420 + 4_000_000 and abs(rep[0].y - 85455940) < 100   # 50 km north
    out = gs.receive(_msg(mav.MAVLink_attitude_message(3700, 0, 0.06, 0, 0, 0, 0), 3700))
    assert not [o for o in out if o.get_type() == "COMMAND_INT"]          # not re-sent within RETRY_S
    out = gs.receive(_msg(mav.MAVLink_attitude_message(4300, 0, 0.06, 0, 0, 0, 0), 4300))
    assert [o.z for o in out if o.get_type() == "COMMAND_INT"] == [450.0]  # re-sent: no ack yet
    gs.receive(_msg(mav.MAVLink_command_ack_message(mav.MAV_CMD_DO_REPOSITION, 0)))
    out = gs.receive(_msg(mav.MAVLink_attitude_message(20000, 0, 0.06, 0, 0, 0, 0), 20000))
    assert not [o for o in out if o.get_type() == "COMMAND_INT"]          # next one due at t = 30 s
    out = gs.receive(_msg(mav.MAVLink_attitude_message(33300, 0, 0.06, 0, 0, 0, 0), 33300))
    assert [o.z for o in out if o.get_type() == "COMMAND_INT"] == [400.0]
    assert [e["event"] for e in gs.events][:4] == ["heartbeat", "mode", "aligned", "position_valid"]
    # another system's messages are ignored
    assert gs.receive(_msg(mav.MAVLink_attitude_message(99000, 0, 0, 0, 0, 0, 0), 99000, sysid=7)) == []


def test_ahead_is_along_the_heading():
    lat, lon = gcs.ahead(47.0, 8.0, math.pi / 2, 10_000.0)
    assert abs(lat - 47.0) < 1e-3 and lon > 8.1


@pytest.mark.skipif(not HAVE_PX4, reason=f"PX4 SITL not found at {PX4_DIR}")
def test_px4_params_go_after_the_airframe(tmp_path):
    wd = px4i.prepare(px4i.resolve_px4_dir(None), tmp_path / "wd", {"FW_T_ALT_TC": 2.0})
    rc = wd.etc / "init.d-posix" / "px4-rc.params"
    assert not rc.is_symlink() and "param set FW_T_ALT_TC 2.0" in rc.read_text()
    rcs = (wd.etc / "init.d-posix" / "rcS").read_text()
    assert rcs.index(". px4-rc.params") > rcs.index('. "$autostart_file"')   # after the airframe
    with pytest.raises(px4i.Px4Error):
        px4i.params_script({"rm -rf": 1.0})
