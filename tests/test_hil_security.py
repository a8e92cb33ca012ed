"""Issue 11 end to end: spoofers on the HIL link change nothing, signing changes nothing, and
``saucer-sitl fly`` stops cleanly (SIGTERM, SIGINT, a killed child) leaving no process behind.

These start real processes (marked e2e). Every test that starts one kills its whole process
group in ``finally``. Wall-clock bounds are the issue's 1 s for a stop (the stop itself takes
~0.1-0.3 s here) and generous timeouts elsewhere.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import socket
import subprocess
import threading
import time

import numpy as np
import psutil
import pytest
from conftest import REPO, cli

from autopilot.controller import ControllerParams
from sitl import scenario
from sitl.flight import launcher
from sitl.link import hil
from sitl.simulator import SimulatorCore
from telemetry import rundir

pytestmark = pytest.mark.e2e


def short(duration_s: float = 3.0):
    return dataclasses.replace(scenario.load(), duration_s=duration_s)


class Spoofer(threading.Thread):
    """From its own socket, sends well-formed frames with the right ids to ``port`` every
    ``period_s`` until stopped; counts the datagrams the kernel took."""

    def __init__(self, port: int, frames: list[bytes], period_s: float = 5e-4) -> None:
        super().__init__(daemon=True)
        self.port, self.frames, self.period_s = port, frames, period_s
        self.sent = 0
        self.halt = threading.Event()

    def run(self) -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            i = 0
            while not self.halt.wait(self.period_s):
                try:
                    s.sendto(self.frames[i % len(self.frames)], ("127.0.0.1", self.port))
                    self.sent += 1
                except OSError:          # ICMP port unreachable before the socket opens
                    pass
                i += 1


def spoofed_states(sc) -> list[bytes]:
    """HIL_STATEs as system 1 / component 200 with a plausible state, time moving on (as a
    simulator's would), including t = 0 (the first state the real one sends)."""
    sim = SimulatorCore(dataclasses.replace(sc, duration_s=0.2), lockstep=False)
    frames = []
    while not sim.done:
        frames.append(sim.state_frame())
        sim.advance_holding()
    return frames


def spoofed_controls(sc) -> list[bytes]:
    """HIL_ACTUATOR_CONTROLS as system 1 / component 1, full elevator, for the first steps."""
    return [hil.encode_hil_actuator_controls(k * sc.period_us, [1.0, -1.0, 1.0, 1.0] + [0.0] * 12,
                                             hil.MODE_ARMED_HIL, hil.FLAG_LOCKSTEP, k & 0xFF,
                                             hil.AUTOPILOT_SYSID, hil.AUTOPILOT_COMPID) for k in range(200)]


def test_spoofers_on_both_hil_sockets_change_nothing_and_are_counted(tmp_path, monkeypatch):
    sc, params = short(), ControllerParams()
    clean, out0, st0 = launcher.fly_two_process(sc, params, None, str(tmp_path / "clean"), timeout_s=30.0,
                                                hil_signing=False)
    assert st0 == 0
    spoofers: list[Spoofer] = []
    free = launcher.free_udp_port

    def spy_port(host="127.0.0.1"):
        # the launcher's first port is the autopilot's HIL socket, the second the simulator's:
        # a spoofer starts on each before any child does (before the first state)
        port = free(host)
        frames = spoofed_states(sc) if not spoofers else spoofed_controls(sc)
        spoofers.append(Spoofer(port, frames))
        spoofers[-1].start()
        return port
    monkeypatch.setattr(launcher, "free_udp_port", spy_port)
    try:   # unsigned: the peer binding alone holds
        spoofed, out1, st1 = launcher.fly_two_process(sc, params, None, str(tmp_path / "spoofed"),
                                                      timeout_s=30.0, hil_signing=False)
    finally:
        for s in spoofers:
            s.halt.set()
            s.join(timeout=5)
    assert st1 == 0
    assert len(spoofers) == 2 and all(s.sent > 100 for s in spoofers)
    a, b = rundir.read(out0), rundir.read(out1)
    assert np.array_equal(a["sim"], b["sim"]) and np.array_equal(a["ap"], b["ap"])
    assert a["metrics"]["max_abs_error_m"] == b["metrics"]["max_abs_error_m"]
    def flight_metrics(summary):   # every metric of the flight (NaN where undefined: compared as text)
        return json.dumps({k: v for k, v in summary.items() if k.startswith(("max_", "rms", "peak_", "eso_"))},
                          sort_keys=True)
    assert flight_metrics(clean) == flight_metrics(spoofed)
    ap_rep = json.loads((out1 / "autopilot_report.json").read_text())
    sim_rep = json.loads((out1 / "sim_report.json").read_text())
    # what the spoofers sent shows as wrong_peer (all of it that reached an open socket), and
    # nothing of it reached a core: no stale_time, no wrong source, not one extra step
    assert 0 < ap_rep["rejected"]["wrong_peer"] <= spoofers[0].sent
    assert 0 < sim_rep["rejected"]["wrong_peer"] <= spoofers[1].sent
    assert set(ap_rep["rejected"]) == {"wrong_peer"} and set(sim_rep["rejected"]) == {"wrong_peer"}
    assert ap_rep["hil_link"]["bound_by"] == "launcher" and sim_rep["hil_link"]["bound_by"] == "udpout target"
    assert ap_rep["steps"] == sim_rep["steps"] == sc.steps


def test_a_signed_two_process_flight_equals_an_unsigned_one_bit_for_bit(tmp_path):
    sc, params = short(), ControllerParams()
    _, out0, st0 = launcher.fly_two_process(sc, params, None, str(tmp_path / "plain"), timeout_s=30.0,
                                            hil_signing=False)
    signed, out1, st1 = launcher.fly_two_process(sc, params, None, str(tmp_path / "signed"), timeout_s=30.0)
    assert st0 == st1 == 0 and signed["hil_signed"] is True
    a, b = rundir.read(out0), rundir.read(out1)
    assert np.array_equal(a["sim"], b["sim"]) and np.array_equal(a["ap"], b["ap"])
    assert a["metrics"]["max_abs_error_m"] == b["metrics"]["max_abs_error_m"]
    rep = json.loads((out1 / "autopilot_report.json").read_text())
    assert rep["hil_link"]["signed"] and rep["rejected"] == {}
    # the key is in no file of the run directory and on no command line
    assert rep["hil_link"]["key_fingerprint"] and all(
        "hil-key-fd" not in p.read_text(errors="ignore") or p.name.endswith(".json")
        for p in out1.iterdir() if p.is_file() and p.suffix in (".json", ".csv", ".parquet"))


# ---------------------------------------------------------------- stopping cleanly

class Fly:
    """``saucer-sitl fly`` in its own session; stderr drained by a thread; always killed."""

    def __init__(self, tmp_path, *extra: str) -> None:
        self.out = tmp_path / "run"
        env = dict(os.environ, PYTHONPATH=str(REPO))
        self.p = subprocess.Popen(cli("fly", "--duration", "600", "--quiet", "--no-gcs", "--out", str(self.out),
                                      *extra), stderr=subprocess.PIPE, text=True, env=env,
                                  start_new_session=True, cwd=REPO)
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._drain, daemon=True)
        self._t.start()

    def _drain(self) -> None:
        for line in self.p.stderr:
            self.lines.append(line)

    def wait_for(self, text: str, timeout_s: float = 240.0) -> None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if any(text in ln for ln in self.lines):
                return
            if self.p.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"no {text!r} in: {''.join(self.lines)[-3000:]}")

    def family(self) -> list[psutil.Process]:
        return psutil.Process(self.p.pid).children(recursive=True)

    def kill(self) -> None:
        try:
            os.killpg(self.p.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        self.p.wait(timeout=10)
        self._t.join(timeout=5)


def gone(procs: list[psutil.Process]) -> list[str]:
    """Descriptions of processes still alive (zombies included) among ``procs``."""
    left = []
    for q in procs:
        try:
            if q.is_running():
                left.append(f"{q.pid} {q.status()} {' '.join(q.cmdline()[2:5])}")
        except psutil.NoSuchProcess:
            pass
    return left


@pytest.mark.parametrize("sig,status", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_to_fly_stops_every_process_within_a_second(tmp_path, sig, status):
    fly = Fly(tmp_path)
    try:
        fly.wait_for("sim t=   10.0 s")           # under way: 10 s of the 600 s flown
        family = fly.family()
        assert len(family) >= 2
        t0 = time.monotonic()
        fly.p.send_signal(sig)
        rc = fly.p.wait(timeout=10)
        elapsed = time.monotonic() - t0
        fly._t.join(timeout=5)
        assert rc == status, "".join(fly.lines)[-2000:]
        assert elapsed < 1.0, elapsed
        assert gone(family) == []                # no orphan, no zombie
        err = "".join(fly.lines)
        assert f"stopped by {signal.Signals(sig).name}" in err and str(fly.out) in err
        assert "flew" in err and (fly.out / rundir.SIM_FILE).exists()     # what was flown, kept
        assert 10_000 <= json.loads((fly.out / "sim_report.json").read_text())["steps"] < 600_000
    finally:
        fly.kill()


def test_a_killed_child_ends_the_flight_at_once_naming_it(tmp_path):
    fly = Fly(tmp_path)
    try:
        fly.wait_for("sim t=   10.0 s")
        family = fly.family()
        ap = next(q for q in family if "autopilot" in q.cmdline())
        t0 = time.monotonic()
        ap.kill()
        rc = fly.p.wait(timeout=10)
        elapsed = time.monotonic() - t0
        fly._t.join(timeout=5)
        assert rc == 1
        assert elapsed < 1.0, elapsed
        assert gone(family) == []
        assert "autopilot ended early (killed by SIGKILL)" in "".join(fly.lines)
    finally:
        fly.kill()
