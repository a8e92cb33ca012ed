"""telemetry.tlog: .tlog files that pymavlink's own reader and mavlogdump.py read back."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import pymavlink
from conftest import took
from pymavlink import mavutil
from pymavlink.dialects.v10 import common as m1
from pymavlink.dialects.v20 import common as m2

from autopilot.controller import ControllerParams
from autopilot.core import AutopilotCore
from sitl import scenario
from sitl.simulator import SimulatorCore
from telemetry.tlog import MAX_RECORD, TlogWriter, frame_length, records

MAVLOGDUMP = Path(pymavlink.__file__).parent / "tools" / "mavlogdump.py"
T0_US = 1_700_000_000_000_000          # a wall-clock instant [µs since the epoch]


def hil_link(tmp_path: Path, steps: int = 50) -> tuple[Path, list[tuple[bytes, bytes]]]:
    """Fly ``steps`` in memory and log the HIL link as the simulator sees it."""
    sc = dataclasses.replace(scenario.load(), duration_s=steps * 1e-3)
    sim, ap = SimulatorCore(sc), AutopilotCore(ControllerParams(), sc)
    path = tmp_path / "hil.tlog"
    pairs = []
    with TlogWriter(path) as log:
        for k in range(steps):
            state = sim.state_frame()
            log.write(state, T0_US + 1000 * k)
            reply = ap.receive(state)
            log.write_datagram(reply, T0_US + 1000 * k + 400)
            assert took(sim, reply)
            pairs.append((state, reply))
        assert log.frames == 2 * steps
    return path, pairs


def test_pymavlink_reads_every_frame_with_its_timestamp(tmp_path):
    path, pairs = hil_link(tmp_path)
    conn = mavutil.mavlink_connection(str(path))
    got = []
    while (msg := conn.recv_match()) is not None:
        got.append(msg)
    assert [m.get_type() for m in got] == ["HIL_STATE", "HIL_ACTUATOR_CONTROLS"] * len(pairs)
    for k, (state, reply) in enumerate(pairs):
        s, a = got[2 * k], got[2 * k + 1]
        assert s.get_msgbuf() == state and a.get_msgbuf() == reply     # the bytes on the wire
        assert s.time_usec == a.time_usec == 1000 * k                   # simulation time inside
        assert round(s._timestamp * 1e6) == T0_US + 1000 * k           # wall clock of the record
        assert round(a._timestamp * 1e6) == T0_US + 1000 * k + 400


def test_mavlogdump_reads_it(tmp_path):
    path, pairs = hil_link(tmp_path, steps=20)
    out = subprocess.run([sys.executable, str(MAVLOGDUMP), "--types", "HIL_STATE", str(path)],
                         capture_output=True, text=True, timeout=60, check=True).stdout
    lines = [ln for ln in out.splitlines() if "HIL_STATE" in ln]
    assert len(lines) == len(pairs)
    assert "time_usec : 19000" in lines[-1]


def test_datagram_with_several_frames_and_garbage_is_split_at_frame_boundaries(tmp_path):
    mav2 = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    mav1 = m1.MAVLink(None, srcSystem=255, srcComponent=190)
    hb2 = mav2.heartbeat_encode(m2.MAV_TYPE_FIXED_WING, m2.MAV_AUTOPILOT_GENERIC, 0, 0, 0).pack(mav2)
    hb1 = mav1.heartbeat_encode(m1.MAV_TYPE_GCS, m1.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(mav1)
    signed = bytearray(hb2)
    signed[2] |= 0x01
    signed += bytes(13)                      # a signed MAVLink 2 frame is 13 bytes longer
    assert frame_length(hb2) == len(hb2) and frame_length(hb1) == len(hb1)
    assert frame_length(bytes(signed)) == len(signed)
    assert frame_length(hb2[:-1]) == 0 and frame_length(b"\x00\x01") == 0
    path = tmp_path / "gcs.tlog"
    with TlogWriter(path) as log:
        log.write_datagram(hb2 + b"\x00\x11\x22" + hb1, T0_US, link=1)
        assert log.frames == 2 and log.skipped_bytes == 3
    conn = mavutil.mavlink_connection(str(path))
    a, b = conn.recv_match(), conn.recv_match()
    assert conn.recv_match() is None
    assert (a.get_type(), a.get_srcSystem(), b.get_type(), b.get_srcSystem()) == ("HEARTBEAT", 1, "HEARTBEAT", 255)
    assert a._link == b._link == 1           # pymavlink's link number in the low bits


def test_refused_datagrams_are_written_up_to_the_budget_then_only_counted(tmp_path):
    path, pairs = hil_link(tmp_path, steps=5)
    state, reply = pairs[0]
    bad = bytearray(reply)
    bad[20] ^= 0x10                           # a bad CRC: still frame-shaped, so writable
    with TlogWriter(path, drop_budget=100) as log:
        for k in range(20_000):               # a flood of refused datagrams among good ones
            log.write_dropped(bytes(bad))
            log.write_dropped(b"\xfd\x05" + bytes(bad))          # not a frame: never written
            log.write_dropped(b"")
            if k % 1000 == 0:
                log.write(state)
        assert log.stats() == {"frames": 120, "skipped_bytes": 0, "dropped_logged": 100, "dropped_unlogged": 59_900}
    recs = records(path)
    assert len(recs) == 120 and sum(f == bytes(bad) for _, f in recs) == 100 and recs[0][1] == bytes(bad)
    assert path.stat().st_size <= 120 * MAX_RECORD       # bounded by the budget, not by the flood
