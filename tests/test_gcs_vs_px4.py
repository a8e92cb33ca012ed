"""The same ground-station probes against PX4 v1.14 SITL and against our autopilot (issue 19,
4(b)): MAVSDK's telemetry, info, param, action and mission plugins and MAVProxy's status,
param, mode, changealt and requests, each a real client in a child process
(:mod:`sitl.flight.gcs_vehicles`, :mod:`sitl.flight.gcs_table`). The table is docs/ground-stations-vs-px4.md.

* Ours alone: the gaps closed are answered as PX4 answers them (flight modes, hold, mission
  start / pause, GPS info, altitude, flight information) and the rest still works.
* PX4 beside ours (probed one after the other, ~70 s for PX4's part): PX4 answers every probe we assert
  for ours, and the differences the table keeps (with a reason) are still what they are —
  if one disappears, the table is out of date and this test says so.

PX4 runs on our simulator on an instance of 30-39, its links on ports of ours (never 14550),
stopped with px4-shutdown first. The PX4 test skips only when the PX4 directory is absent
(SAUCER_PX4_DIR, else ../shared/px4-sitl-v1.14.0 beside the repository).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from autopilot.controller import ControllerParams
from sitl.flight import gcs_table, gcs_vehicles

N_PARAMS = len(ControllerParams().parameter_table())

pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parents[1]
PX4_DIR = Path(os.environ.get("SAUCER_PX4_DIR") or ROOT.parent / "shared" / "px4-sitl-v1.14.0").resolve()


def ok(r: dict, *path) -> dict:
    s = r["mavsdk"]
    for k in path:
        s = s[k]
    assert s["ok"], (path, s)
    return s


def tel(r: dict, topic: str) -> dict:
    return r["mavsdk"]["telemetry"][topic]


def assert_answers_like_px4(r: dict) -> None:
    """What a ground-station user gets from PX4 and, since issue 19, from ours too."""
    m = r["mavsdk"]
    assert m["connected"], m
    for path in (("info", "version"), ("info", "identification"), ("info", "flight_information"),
                 ("param", "get_all"), ("param", "get"), ("param", "set"), ("param", "get_after_set"),
                 ("param", "set_back"), ("mission", "upload"), ("mission", "download"), ("action", "hold"),
                 ("action", "goto"), ("mission", "start"), ("mission", "progress"), ("mission", "pause")):
        ok(r, *path)
    assert ok(r, "param", "get_after_set")["value"] == pytest.approx(r["vehicle"]["param_value"])
    assert len(ok(r, "mission", "download")["value"]) == 2
    assert ok(r, "mission", "progress")["value"]["total"] == 2
    assert m["action"]["flight_mode_after_hold"] == "HOLD"
    assert m["action"]["flight_mode_after_mission_start"] == "MISSION"
    for topic in ("position", "home", "attitude_euler", "velocity_ned", "heading", "altitude", "fixedwing_metrics",
                  "flight_mode", "armed", "in_air", "landed_state", "health", "gps_info", "raw_gps", "battery"):
        assert tel(r, topic)["n"] > 0, topic
    assert tel(r, "gps_info")["last"]["fix_type"] == "FIX_3D"
    assert {"HOLD", "MISSION"} <= set(tel(r, "flight_mode")["seen"])
    p = r["mavproxy"]
    assert p["param_read"] is not None and p["param_set_then_fetch"] == pytest.approx(r["vehicle"]["param_value"])
    assert p["changealt_acks"] == ["DO_CHANGE_ALTITUDE: ACCEPTED"]
    assert p["request_AUTOPILOT_VERSION"] == "ACCEPTED"
    t = p["tlog"]
    for msg in ("HEARTBEAT", "SYS_STATUS", "EXTENDED_SYS_STATE", "HOME_POSITION", "GPS_RAW_INT", "ALTITUDE",
                "ATTITUDE", "GLOBAL_POSITION_INT", "VFR_HUD", "NAV_CONTROLLER_OUTPUT", "SERVO_OUTPUT_RAW",
                "AUTOPILOT_VERSION", "STATUSTEXT"):
        assert t["vehicle"].get(msg, {}).get("n", 0) > 0, msg
    assert t["GPS_RAW_INT"]["fix_type"] == 3 and t["HEARTBEAT"]["type"] == 1


@pytest.fixture(scope="module")
def ours(tmp_path_factory):
    """Our autopilot probed once for the module: real time at 0.25x, MAVSDK and MAVProxy at once, each on
    its own ground-station link (the vehicles are probed one after the other, never together:
    four real-time processes and four clients on two cores starve the clients)."""
    tmp = tmp_path_factory.mktemp("ours")
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    with gcs_vehicles.our_vehicle(tmp / "vehicle", env=env) as v:
        r = gcs_vehicles.probe_vehicle(v, tmp / "probe", env=env)
    (tmp / "ours.json").write_text(json.dumps(r, indent=1))
    return r


def test_our_autopilot_answers_the_probes_px4_answers(ours):
    r = ours
    assert_answers_like_px4(r)
    # ours in particular: the modes as PX4 encodes them, the kind kept in the low bits
    assert tel(r, "flight_mode")["seen"][0] == "POSCTL"                   # the scenario's schedule
    texts = " ".join(tel(r, "status_text").get("texts", []))
    assert "mission started at item 0" in texts and "mission paused (hold)" in texts
    assert "altitude target" in texts and "(hold)" in texts
    n = r["mavsdk"]["param"]["get_all"]["value"]
    assert r["mavproxy"]["params_received"] == n["n_float"] == N_PARAMS and n["n_int"] == 0   # all REAL32


def test_px4_and_ours_side_by_side(ours, tmp_path, env):
    """PX4 probed (~70 s: start, EKF2 ready, the probes), then compared with ``ours``."""
    if not (PX4_DIR / "bin" / "px4").exists():
        pytest.skip(f"PX4 SITL not found at {PX4_DIR} (set SAUCER_PX4_DIR)")
    # PX4 on the held plant is not always ready for every probe at once (seen once in four: its
    # navigator denied Mission mode): a PX4 whose answers fall short is started and probed again,
    # once, and the second must answer them all; both answers are kept
    for attempt in (1, 2):
        with gcs_vehicles.px4_vehicle(tmp_path / f"px4-{attempt}", PX4_DIR, env=env) as v:
            px4 = gcs_vehicles.probe_vehicle(v, tmp_path / f"probe-{attempt}", env=env)
        (tmp_path / f"px4-{attempt}.json").write_text(json.dumps(px4, indent=1))
        try:
            assert_answers_like_px4(px4)         # the probes are right: PX4 answers them all
            break
        except AssertionError:
            if attempt == 2:
                raise
    (tmp_path / "table.md").write_text(gcs_table.table_markdown(gcs_table.compare(px4, ours)))
    n = px4["mavsdk"]["param"]["get_all"]["value"]
    assert n["n_int"] > 100 and n["n_float"] > 300                     # PX4's own table, both types
    # the differences the table keeps, each with its reason there
    assert px4["mavproxy"]["tlog"]["HEARTBEAT"]["autopilot"] == 12 and \
        ours["mavproxy"]["tlog"]["HEARTBEAT"]["autopilot"] == 0        # MAV_AUTOPILOT_PX4 vs GENERIC
    assert "LOITER" in px4["mavproxy"]["modes"] and "FBWA" in ours["mavproxy"]["modes"]   # MAVProxy's tables
    # PX4 SITL's battery simulator drains while armed (SIM_BAT_DRAIN 60 s, floor SIM_BAT_MIN_PCT 50:
    # src/modules/simulation/battery_simulator/BatterySimulator.cpp), so its reading depends on how
    # long the probe has been armed (98 % on a loaded machine); ours has no battery at all
    assert 50.0 <= tel(px4, "battery")["last"]["remaining_percent"] <= 100.0 and \
        tel(ours, "battery")["last"]["remaining_percent"] == -1.0        # no battery in our plant
    assert tel(px4, "unix_epoch_time")["n"] > 0 and tel(ours, "unix_epoch_time")["n"] == 0   # SYSTEM_TIME
    assert tel(px4, "health")["last"]["is_magnetometer_calibration_ok"] and \
        not tel(ours, "health")["last"]["is_magnetometer_calibration_ok"]
    assert "BATTERY_STATUS" in px4["mavproxy"]["tlog"]["vehicle"] and \
        "BATTERY_STATUS" not in ours["mavproxy"]["tlog"]["vehicle"]
