"""``saucer-sitl replay``: a recorded flight fed back into a fresh autopilot core reproduces
every frame bit for bit (lockstep, and real time with ground-station parameter changes in
flight), a changed parameter is reported at the step where it first changes the output
(known from the reference history, not from the replay), and a journal cut short is bad
input (exit 2). The flights are real two-process runs (e2e)."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import threading
import time

import numpy as np
import pytest
from conftest import cli

from autopilot import signals as sig
from autopilot.controller import ControllerParams
from sitl import scenario
from sitl.flight import launcher
from sitl.flight import replay as rp
from sitl.link import hil
from telemetry import journal, rundir

pytestmark = pytest.mark.e2e


def short(duration_s: float):
    return dataclasses.replace(scenario.load(), duration_s=duration_s)


def replay_cli(env, run_dir, *args: str) -> tuple[int, dict | None, str]:
    p = subprocess.run(cli("replay", str(run_dir), "--json", *args), capture_output=True, text=True,
                       env=env, timeout=300)
    return p.returncode, (json.loads(p.stdout) if p.stdout.strip() else None), p.stderr


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory):
    sc = short(2.0)
    out = tmp_path_factory.mktemp("lockstep") / "run"
    summary, out, status = launcher.fly_two_process(sc, ControllerParams(), None, str(out), timeout_s=30.0,
                                                    autopilot_args=["--no-gcs"])
    assert status == 0
    return sc, out


class ParamClient:
    """A ground station on the autopilot's udpin link that keeps changing BS_K3 (8.0, 8.5, ...)
    and commands an altitude target, until stopped: the changes land before and during the flight."""

    def __init__(self, port: int) -> None:
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
        self.stop = threading.Event()
        self.sent = 0
        self.thread = threading.Thread(target=self.run, daemon=True)

    def run(self) -> None:
        mav = self.conn.mav
        while not self.stop.wait(0.2):
            mav.heartbeat_send(6, 8, 0, 0, 0)          # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID
            mav.param_set_send(1, 1, b"BS_K3", 8.0 + 0.5 * (self.sent % 2), 9)   # MAV_PARAM_TYPE_REAL32
            if self.sent % 5 == 4:     # the first that arrives sets it; the same target again is no event
                mav.command_long_send(1, 1, 186, 0, 352.0, 0, 0, 0, 0, 0, 0)   # MAV_CMD_DO_CHANGE_ALTITUDE
            self.sent += 1


@pytest.fixture(scope="module")
def realtime_run(tmp_path_factory):
    sc = short(4.0)
    out = tmp_path_factory.mktemp("realtime") / "run"
    port = launcher.free_udp_port()
    client = ParamClient(port)
    client.thread.start()
    try:
        summary, out, status = launcher.fly_two_process(
            sc, ControllerParams(), None, str(out), realtime=True, timeout_s=30.0,
            autopilot_args=["--gcs", f"udpin:127.0.0.1:{port}"])
    finally:
        client.stop.set()
        client.thread.join(timeout=5)
        client.conn.close()
    assert status in (0, 1)     # a loaded machine may fly it badly; the replay must still reproduce it
    return sc, out


def test_lockstep_run_replays_bit_for_bit(lockstep_run, env):
    sc, out = lockstep_run
    code, res, err = replay_cli(env, out)
    assert code == 0, err
    assert res["reproduced"] and res["mode"] == "lockstep"
    assert res["steps"] == sc.steps and res["frames_compared"] >= sc.steps
    assert "reproduced" in err


def test_real_time_run_with_parameter_changes_in_flight_replays_bit_for_bit(realtime_run, env):
    sc, out = realtime_run
    header, records = journal.read(out / journal.FILENAME)
    assert header["core"]["lockstep"] is False
    kinds = [r.kind for r in records]
    first_step = kinds.index(journal.Kind.RECEIVE)
    # the ground station changed BS_K3 while the law flew, and set an altitude target
    assert journal.Kind.PARAMS in kinds[first_step:]
    assert journal.Kind.ALTITUDE in kinds
    assert journal.Kind.SENT in kinds and journal.Kind.TIMER in kinds   # TIMESYNC requests, timer calls
    events = json.loads((out / "gcs_events.json").read_text())
    assert any(e["event"] == "param" and e["after_time_us"] >= 0 for e in events)
    code, res, err = replay_cli(env, out)
    assert code == 0, err
    assert res["reproduced"] and res["mode"] == "realtime"
    assert res["param_changes"] == sum(e["event"] == "param" for e in events) >= 1
    assert res["steps"] == len(rundir.read_ap_time(out))


def test_replay_of_the_real_time_run_without_the_recorded_clock_does_not_reproduce(realtime_run):
    """The journal's `now` is what makes real time exact: the same datagrams with another
    clock (each state at its own sim time) give other frames somewhere in the flight."""
    _, out = realtime_run
    header, records = journal.read(out / journal.FILENAME)
    shifted = [dataclasses.replace(r, now=r.now + 0.37) if r.kind == journal.Kind.SENT else
               dataclasses.replace(r, now=r.now * 1.001) for r in records]
    assert rp.replay(header, records).reproduced
    assert not rp.replay(header, shifted).reproduced


def test_changed_elevator_limit_is_reported_at_the_first_step_it_clips(lockstep_run, env):
    """BS_DE_LIM only matters once the law asks for more: the first differing step is the
    first k at which clipping the reference flight's δ1LR to the new limit changes its
    (float32) control on the wire, read from the autopilot's own history."""
    sc, out = lockstep_run
    _, ap, _ = rundir.read_autopilot(out)
    delta = ap[:, sig.DELTA1]
    mag = np.abs(delta)
    half = mag[:len(mag) // 2].max()          # the engagement transient is early; the climb peaks later
    assert mag.max() > half
    lim = float(0.5 * (half + mag.max()))
    elev_lim = hil.ChannelMap().elevator_limit_rad
    wire = (delta / elev_lim).astype(np.float32)
    clipped = (np.clip(delta, -lim, lim) / elev_lim).astype(np.float32)
    k = int(np.flatnonzero(wire != clipped)[0])
    assert k > len(mag) // 2     # a change that only matters late in the flight
    code, res, err = replay_cli(env, out, "--param", f"BS_DE_LIM={lim!r}")
    assert code == 1, err
    d = res["difference"]
    assert d["step"] == k and d["time_usec"] == k * sc.period_us
    assert d["signal"] == "controls[0] (elevator δ1LR)"
    assert d["recorded"] == float(wire[k]) and d["replayed"] == float(clipped[k])
    assert f"step {k}" in err and "DIFFERS" in err


def test_a_gain_changed_from_a_step_is_reported_at_that_step(lockstep_run, realtime_run, env):
    for (_, out) in (lockstep_run, realtime_run):
        times = rundir.read_ap_time(out)
        k = len(times) // 2                     # past the real-time engagement (0.12 s)
        code, res, err = replay_cli(env, out, "--param", f"BS_K4=11@{k}")
        assert code == 1, err
        d = res["difference"]
        rep = json.loads((out / "autopilot_report.json").read_text())["failsafe"]
        if rep["reinits"] or rep["stale_events"]:   # a loaded machine: k may fall in a hold after a re-init
            assert d["step"] >= k
        else:
            assert d["step"] == k
        assert d["time_usec"] == int(times[d["step"]])


def test_bad_input_exits_2_with_what_to_fix(lockstep_run, env, tmp_path):
    _, out = lockstep_run
    path = out / journal.FILENAME
    data = path.read_bytes()
    cut = tmp_path / "cut"
    shutil.copytree(out, cut)
    (cut / journal.FILENAME).write_bytes(data[:len(data) * 2 // 3])     # cut inside a record
    code, res, err = replay_cli(env, cut)
    assert code == 2 and res is None
    assert "cut short" in err and "--partial" in err
    code, res, err = replay_cli(env, cut, "--partial")                   # what is there replays
    assert code == 0, err
    assert 0 < res["records"] < len(journal.read(path)[1])
    header, records = journal.read(path)                                 # cut at a record boundary: no END
    end = len(data) - (13 + len(json.dumps({"records": len(records)})))
    (cut / journal.FILENAME).write_bytes(data[:end])
    code, _, err = replay_cli(env, cut)
    assert code == 2 and "no END record" in err
    (cut / journal.FILENAME).unlink()
    code, _, err = replay_cli(env, cut)
    assert code == 2 and "no autopilot journal" in err
    code, _, err = replay_cli(env, tmp_path / "nowhere")
    assert code == 2 and "no such run directory" in err
    code, _, err = replay_cli(env, out, "--param", "NO_SUCH=1")
    assert code == 2 and "NO_SUCH" in err
    code, _, err = replay_cli(env, out, "--param", "BS_K3")
    assert code == 2 and "NAME=VALUE" in err


def test_a_restarted_flight_replays_life_by_life(lockstep_run, env, tmp_path):
    """``fly --restart-autopilot`` leaves each dead life's journal in ``autopilot-life-K/``:
    replay replays every life from its own fresh core (a killed one up to its cut) and says
    reproduced only when every life is; a life that differs is named."""
    _, out = lockstep_run
    run = tmp_path / "run"
    shutil.copytree(out, run)
    data = (out / journal.FILENAME).read_bytes()
    life1 = run / "autopilot-life-1"
    life1.mkdir()
    (life1 / journal.FILENAME).write_bytes(data[:len(data) // 2])      # killed: cut inside a record
    code, res, err = replay_cli(env, run)
    assert code == 0, err
    assert res["reproduced"] and [life["life"] for life in res["lives"]] == [1, 2]
    assert 0 < res["lives"][0]["records"] < res["lives"][1]["records"] == res["records"]
    assert "life 1 of 2" in err and "life 2 of 2" in err
    header, records = journal.read(out / journal.FILENAME)
    k = next(i for i, r in enumerate(records) if i > 100 and r.kind == journal.Kind.RECEIVE and r.out)
    w = journal.JournalWriter(life1 / journal.FILENAME, header)       # life 1 recorded one reply otherwise
    for i, r in enumerate(records[:k + 1]):
        w._write(r.kind, r.now, r.data, r.out if i < k else r.out[:-3] + bytes(b ^ 0xFF for b in r.out[-3:]))
    w.close()
    code, res, err = replay_cli(env, run)
    assert code == 1 and not res["reproduced"], err
    assert not res["lives"][0]["reproduced"] and res["lives"][1]["reproduced"]
    assert res["lives"][0]["difference"]["record"] == k
    assert "life 1 of 2" in err and "DIFFERS" in err


def test_journal_round_trip_and_cost(tmp_path):
    """Records read back as written (now as the exact float64); writing one costs about as
    much as a tlog record (bound generous: a loaded machine)."""
    w = journal.JournalWriter(tmp_path / "j.bin", {"x": 1})
    frame = bytes(range(60))
    t0 = time.perf_counter()
    n = 20_000
    for i in range(n):
        w.receive(i * 1e-3 + 1 / 3, frame, frame[:40])
    per_us = (time.perf_counter() - t0) / n * 1e6
    w.timer(5.25, None)
    w.params(1.0, {"a": 0.1})
    w.close()
    header, recs = journal.read(tmp_path / "j.bin")
    assert header["x"] == 1 and len(recs) == n + 2
    assert recs[7].now == 7 * 1e-3 + 1 / 3 and recs[7].data == frame and recs[7].out == frame[:40]
    assert recs[-2].kind == journal.Kind.TIMER and recs[-2].out == b""
    assert per_us < 20.0
