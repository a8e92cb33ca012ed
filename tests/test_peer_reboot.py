"""A peer that reboots (issue 24, item 4): the real-time simulator flies through an autopilot's
silence and reports it (sitl/peer_gaps.py), a signed peer that comes back from another
address is re-bound only with the flight's key (sitl/link/hil_link.py), and end to end
(e2e): an autopilot killed mid-flight and restarted by the launcher, and one that never
comes back, which the simulator's peer timeout ends."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from autopilot.controller import ControllerParams
from autopilot.core import AutopilotCore
from sitl import scenario
from sitl.flight import launcher
from sitl.link.hil_link import HilLinkGuard, LinkDrop
from sitl.link.signing import Signing
from sitl.peer_gaps import GAP_MIN_S, PeerGaps
from sitl.simulator import SimulatorCore

ROOT = Path(__file__).resolve().parent.parent
KEY = hashlib.sha256(b"reboot-test").digest()
OFFSET = 1_750_000_000.0
AP, AP_AGAIN, SPOOF = ("127.0.0.1", 40002), ("127.0.0.1", 40102), ("127.0.0.1", 40999)


def _sc(duration_s: float):
    return dataclasses.replace(scenario.load(), duration_s=duration_s)


def test_peer_gaps_record_silences_longer_than_the_minimum_and_one_left_open():
    g = PeerGaps(1000)                       # 1 kHz: a gap is >= 30 periods between actuators taken
    assert g.min_steps == round(GAP_MIN_S * 1000) == 30
    for k in range(50):                      # every period answered
        g.taken(k, 0)
    g.taken(78, 28)                          # 29 periods on: not a gap
    for k in range(79, 149):                 # every period answered again
        g.taken(k, 28)
    g.taken(400, 279)                        # 252 periods on, 251 of them held: a gap
    rep = g.report(401, 279)
    assert rep["peer_gaps_count"] == 1
    (gap,) = rep["peer_gaps"]
    assert gap == {"start_s": 0.148, "end_s": 0.4, "duration_s": pytest.approx(0.252), "held_steps": 251,
                   "open": False}
    rep = g.report(900, 778)                 # silent since step 400 when the flight ended
    assert rep["peer_gaps_count"] == 2 and rep["peer_gaps"][-1]["open"] is True
    assert rep["peer_gaps"][-1]["held_steps"] == 499


def test_the_real_time_core_flies_held_controls_through_a_silence_and_reports_the_gap():
    """Fake clock: the autopilot core answers every tick, then nothing for 0.3 s, then a fresh
    autopilot core (a restart) answers again; the simulator flew every tick, held 0.3 s of them,
    and reports one gap from the last actuator before to the first after."""
    sc = _sc(0.6)
    T = sc.period_us * 1e-6
    sim = SimulatorCore(sc, lockstep=False)
    ap = AutopilotCore(ControllerParams(), sc, lockstep=False)
    sim.start(0.0)
    now = 0.0
    for frame in sim.datagrams_to_send():
        sim.receive(ap.receive(frame, now), now)
    restarted = False
    while not sim.done:
        now = sim.get_timer()
        sim.handle_timer(now)
        silent = 0.2 <= sim.k * T < 0.5
        if sim.k * T >= 0.5 and not restarted:   # restarted: a fresh autopilot core
            ap, restarted = AutopilotCore(ControllerParams(), sc, lockstep=False), True
        for frame in sim.datagrams_to_send():    # the states (no TIMESYNC requests routed here)
            reply = None if silent else ap.receive(frame, now)
            if reply:
                sim.receive(reply, now)
    rep = sim.gaps.report(sim.k, sim.held)
    assert sim.k == sc.steps and not sim.diverged
    (gap,) = rep["peer_gaps"]
    assert gap["start_s"] == pytest.approx(0.199, abs=2 * T) and gap["end_s"] == pytest.approx(0.5, abs=2 * T)
    assert gap["held_steps"] >= 299 and not gap["open"]
    assert rep["peer_gaps_count"] == 1


def _guard(**kw) -> HilLinkGuard:
    return HilLinkGuard(signing=Signing(KEY, unix_offset_s=OFFSET), **kw)


def test_a_signed_peer_that_comes_back_from_another_address_is_re_bound_and_nothing_else_is():
    sim = _guard(rebind_after_s=1.0)
    ap1 = Signing(KEY, unix_offset_s=OFFSET)
    frame = a_reply()
    captured = ap1.sign_frame(with_flag(frame), 100.0, 1)
    assert sim.accept(captured, AP, 100.0) == frame
    assert sim.handshake(AP)
    # the peer dies at t = 100; a restarted one signs with the same key and its own (wall) clock
    ap2 = Signing(KEY, unix_offset_s=OFFSET)
    early = ap2.sign_frame(with_flag(frame), 100.5, 1)
    assert sim.accept(early, AP_AGAIN, 100.5) is None and sim.last_drop is LinkDrop.WRONG_PEER   # not silent long
    stranger = Signing(hashlib.sha256(b"other").digest(), unix_offset_s=OFFSET).sign_frame(with_flag(frame), 101.5, 1)
    assert sim.accept(stranger, SPOOF, 101.5) is None and sim.last_drop is LinkDrop.WRONG_PEER   # another key
    assert sim.accept(frame, SPOOF, 101.6) is None and sim.peer == AP                           # unsigned
    assert sim.accept(captured, SPOOF, 101.7) is None and sim.peer == AP   # a capture replayed: not newer
    back = ap2.sign_frame(with_flag(frame), 101.8, 1)
    assert sim.accept(back, AP_AGAIN, 101.8) == frame and sim.peer == AP_AGAIN
    assert sim.accept(ap1.sign_frame(with_flag(frame), 101.9, 1), AP, 101.9) is None   # the old address now
    assert sim.report()["rebound_to"] == ["127.0.0.1:40102"]
    # a launcher-chosen peer, or an unsigned link, never re-binds
    fixed = _guard(peer=AP, rebind_after_s=1.0)
    signed_anew = Signing(KEY, unix_offset_s=OFFSET).sign_frame(with_flag(frame), 50.0, 1)
    assert fixed.accept(signed_anew, AP_AGAIN, 50.0) is None
    plain = HilLinkGuard(rebind_after_s=1.0)
    plain.handshake(AP)
    assert plain.accept(frame, AP_AGAIN, 50.0) is None and plain.peer == AP


def a_reply() -> bytes:
    sc = _sc(0.01)
    sim = SimulatorCore(sc, lockstep=False)
    return AutopilotCore(ControllerParams(), sc, lockstep=False).receive(sim.state_frame(), 0.0)


def with_flag(frame: bytes) -> bytes:
    from sitl.link import hil

    return hil.with_signed_flag(frame)


# -- end to end: real processes, real UDP ----------------------------------------------------------

def _fly(tmp_path: Path, *args: str, timeout: float = 240.0) -> tuple[int, dict, str]:
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "scripts.cli", "fly", "--real-time", "--no-gcs", "--json", "--quiet",
           "--out", str(out), *args]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)))
    return p.returncode, json.loads(p.stdout), p.stderr


@pytest.mark.e2e
def test_an_autopilot_killed_mid_flight_and_restarted_by_the_launcher_re_engages(tmp_path):
    """Killed (SIGKILL) at t = 30 s of a 40 s real-time flight, its warm standby flies on: the
    flight reaches its end, the simulator reports the gap, the restarted autopilot's rows
    resume (joined in one run directory) and it tracks again: back within 5 cm of h_d for the
    last 5 s, and within the band right after re-engaging (0.53 m before it re-engaged on the
    elevator flown and the scheduled reference; docs/long-flights.md)."""
    from autopilot import signals as sig
    from telemetry import history as hc
    from telemetry import rundir

    status, s, err = _fly(tmp_path, "--duration", "40", "--kill-autopilot-at", "30", "--restart-autopilot", "1",
                          "--autopilot-standby")
    assert "fault injection: killing itself with SIGKILL" in err and "autopilot back after" in err, err[-3000:]
    assert s["autopilot_lives"][0]["ended"] == "killed by SIGKILL" and s["autopilot_lives"][0]["restarted"]
    # the restart's gap (58 ms on a quiet machine, 0.2 s at load 6-13); a loaded machine's own
    # silences of the peer may be listed beside it
    # (the kill's gap may start a little before 30 s: a stall of the loaded machine that runs
    # into the kill is one gap: a run at load 6 here found none starting within 10 ms of 30 s)
    near = [g for g in s["peer_gaps"] if 29.5 <= g["start_s"] <= 30.05 and g["end_s"] > 30.0]
    assert near, s["peer_gaps"]
    gap = max(near, key=lambda g: g["duration_s"])
    assert gap["duration_s"] > 0 and gap["held_steps"] > 0
    assert s["sim_seconds"] == pytest.approx(40.0), err[-3000:]
    assert status == 0 and not s["diverged"], err[-3000:]
    run = tmp_path / "run"
    assert (run / "autopilot-life-1" / "autopilot.arrows").exists()          # what the killed one flew
    assert not (run / "autopilot-life-1" / "autopilot_report.json").exists()   # killed: no report
    rep = json.loads((run / "sim_report.json").read_text())
    assert [g["held_steps"] for g in rep["peer_gaps"] if g["start_s"] == gap["start_s"]] == [gap["held_steps"]]
    _, sim = rundir.read_sim(run)
    _, ap, t_us = rundir.read_autopilot(run)          # both lives, joined by the launcher
    i_sim, i_ap = hc.pair_rows(len(sim), len(ap), t_us, 1000)
    t = sim[i_sim, hc.C_T]
    err_m = np.abs(sim[i_sim, hc.C_H] - ap[i_ap, sig.H_D])
    # rows of both lives (a loaded machine's real time answers fewer states: 19,885 of 30,000 at load 14)
    assert t[t < 30.0].size > 10_000 and t[t > gap["end_s"]].size > 2_500
    assert err_m[t > 35.0].max() < 0.05, err_m[t > 35.0].max()
    # the restarted one re-engaged on the elevator the simulator held and the scenario's
    # reference (autopilot/rejoin.py): within the paper's band from its first state on
    assert err_m[t > gap["end_s"]].max() < 0.2, err_m[t > gap["end_s"]].max()
    # replay: each life from its own journal, the killed one up to its cut, both bit for bit
    r = subprocess.run([sys.executable, "-m", "scripts.cli", "replay", str(run), "--json"], cwd=ROOT,
                       capture_output=True, text=True, timeout=240, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    rep = json.loads(r.stdout)
    assert r.returncode == 0 and rep["reproduced"], r.stderr[-2000:]
    assert [life["life"] for life in rep["lives"]] == [1, 2] and all(life["reproduced"] for life in rep["lives"])
    assert rep["lives"][0]["steps"] > 10_000 and rep["lives"][1]["steps"] > 2_500   # states each life answered
    assert "life 1 of 2" in r.stderr and "life 2 of 2" in r.stderr


@pytest.mark.e2e
def test_an_autopilot_that_never_comes_back_ends_the_flight_after_the_peer_timeout(tmp_path):
    status, s, err = _fly(tmp_path, "--duration", "30", "--kill-autopilot-at", "4", "--restart-autopilot", "0",
                          "--peer-timeout", "2")
    assert status == 1
    assert "no restart left" in err and "peer timeout: no HIL_ACTUATOR_CONTROLS" in err
    assert "Traceback" not in err
    assert "peer timeout" in s["sim_error"]
    (gap,) = s["peer_gaps_open"]
    assert gap["start_s"] == pytest.approx(4.0, abs=0.01)
    # flown on held controls for the timeout (wall clock) and no longer: well short of 30 s
    assert 5.0 <= s["sim_seconds"] < 12.0
    assert gap["end_s"] == pytest.approx(s["sim_seconds"], abs=0.01)
    assert np.isfinite(s["max_abs_error_m"])


@pytest.mark.e2e
def test_a_serial_device_unplugged_and_plugged_back_is_reopened_and_the_flight_goes_on(tmp_path):
    """A pty flight (921600 baud, 625 Hz: the highest rate the line carries signed) whose
    simulator end is closed (the relay closes the master and removes the device's stable name)
    at about t = 30 s of 35 s and back 0.5 s later: the simulator does not stop on the hang-up,
    reopens the device, flies through the gap on held controls and reports it; the autopilot,
    which lived on, re-engages after its stale stream and tracks again."""
    status, s, err = _fly(tmp_path, "--link", "pty", "--rate", "625", "--duration", "35",
                          "--replug-serial-at", "30", "--replug-down", "0.5")
    assert "hung up; waiting for the device" in err and "back after" in err and "reopened" in err
    assert "Traceback" not in err
    replug = s["relay_report"]["replugs"][0]
    assert replug["plugged_s"] - replug["unplugged_s"] >= 0.49     # each end on the relay's poll (0.4999 seen)
    (gap,) = [g for g in s["peer_gaps"] if 28.0 < g["start_s"] < 33.0]   # the replug's (not a stall's)
    assert gap["duration_s"] >= 0.45 and gap["held_steps"] > 0
    assert s["sim_report"]["serial"]["hung_up_times"] == 1
    assert s["sim_seconds"] == pytest.approx(35.0), err[-3000:]
    assert status == 0 and not s["diverged"], err[-3000:]


@pytest.mark.e2e
def test_the_autopilots_own_serial_device_unplugged_and_plugged_back_is_reopened(tmp_path):
    """The other end: the autopilot's device (a flight controller's USB) goes away at about
    t = 30 s of a 35 s pty flight and is back 0.5 s later: the autopilot does not stop on the
    hang-up (it did), it looks for its device again, reopens it and re-engages after its stale
    stream; the simulator flies the gap on held controls and the flight reaches its end."""
    status, s, err = _fly(tmp_path, "--link", "pty", "--rate", "625", "--duration", "35",
                          "--replug-serial-at", "30", "--replug-down", "0.5", "--replug-end", "autopilot")
    assert "autopilot: serial link" in err and "hung up; waiting for the device" in err, err[-3000:]
    assert "autopilot: serial device" in err and "reopened" in err and "states resumed" in err, err[-3000:]
    assert "Traceback" not in err
    replug = s["relay_report"]["replugs"][0]
    assert replug["plugged_s"] - replug["unplugged_s"] >= 0.49     # each end on the relay's poll (0.4999 seen)
    assert [g for g in s["peer_gaps"] if 28.0 < g["start_s"] < 33.0 and g["duration_s"] >= 0.45]
    ap = json.loads((tmp_path / "run" / "autopilot_report.json").read_text())
    assert ap["serial"]["hung_up_times"] == 1 and ap["serial"]["device"].endswith("autopilot-serial")
    assert s["sim_report"]["serial"]["hung_up_times"] == 0          # the simulator's end stayed
    assert s["sim_seconds"] == pytest.approx(35.0), err[-3000:]
    assert status == 0 and not s["diverged"], err[-3000:]


@pytest.mark.e2e
def test_an_autopilot_restarted_by_hand_with_the_same_key_is_taken_back_through_the_signed_link(tmp_path, procs):
    """``saucer-sitl sim`` and ``saucer-sitl autopilot`` by hand on a signed HIL link (a key file);
    the autopilot is SIGKILLed mid-flight and started again with the same command line: the
    simulator (real time at 0.25x, so a cold start is about a second of flight) flies through
    on held controls and takes the new process's actuators through the peer check and the
    signature check (its wall-clock timestamps continue the dead one's stream): no frame of
    it is refused, and the gap is reported closed."""
    import signal
    import time

    key = tmp_path / "hil.key"
    key.write_text("reboot-by-hand\n")
    key.chmod(0o600)
    port = launcher.free_udp_port()       # for the autopilot to bind once it has warmed up
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    cli = [sys.executable, "-m", "scripts.cli"]
    ap_cmd = cli + ["autopilot", "--hil", f"udpin:127.0.0.1:{port}", "--no-lockstep-flag", "--no-gcs",
                    "--duration", "8", "--hil-signing-key-file", str(key), "--idle-exit", "30"]
    sim_cmd = cli + ["sim", "--hil", f"udpout:127.0.0.1:{port}", "--real-time", "--speed", "0.25", "--duration", "8",
                     "--hil-signing-key-file", str(key), "--peer-timeout", "30", "--out", str(tmp_path / "run")]
    def start(cmd, name):     # conftest's procs terminates and reaps whatever is left
        with open(tmp_path / f"{name}.err", "w") as f:
            p = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=f)
        procs.append(p)
        return p

    ap1 = start(ap_cmd, "ap1")
    sim = start(sim_cmd, "sim")
    deadline = time.monotonic() + 180
    while "engaging" not in (tmp_path / "ap1.err").read_text():
        assert time.monotonic() < deadline and sim.poll() is None, (tmp_path / "sim.err").read_text()
        time.sleep(0.1)
    time.sleep(12.0)                       # about 3 s of flight at 0.25x
    ap1.send_signal(signal.SIGKILL)
    ap1.wait(timeout=10)
    start(ap_cmd, "ap2")
    sim.wait(timeout=180)
    err = (tmp_path / "sim.err").read_text()
    rep = json.loads((tmp_path / "run" / "sim_report.json").read_text())
    assert "autopilot back after" in err, err[-3000:]
    closed = [g for g in rep["peer_gaps"] if not g["open"] and g["duration_s"] > 0.2]   # the restart's
    assert closed and 1.5 < closed[0]["start_s"] < 6.0, rep["peer_gaps"]
    # taken back through the link guard: the same address, the same key, nothing refused
    assert rep["rejected"] == {} and rep["hil_link"]["peer"] == f"127.0.0.1:{port}", rep["rejected"]
    assert rep["replies"] > 0.5 * rep["steps"]
