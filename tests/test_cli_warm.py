"""``saucer-sitl warm`` (compile ahead) and what a first run prints: the simulator's waiting
line once, not once every few seconds while the autopilot compiles."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from sitl import numba_cache
from sitl.flight.warm import LAWS, parts_for

REPO = Path(__file__).resolve().parent.parent


def _cli(*argv: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "scripts.cli", *argv], cwd=REPO, capture_output=True, text=True, timeout=timeout
    )


def test_warm_help_names_its_choices():
    r = _cli("warm", "--help")
    assert r.returncode == 0, r.stderr
    for flag in ("--all", "--controller", "--protocol", "--real-time", "--link", "--jobs", "--json"):
        assert flag in r.stdout


def test_warm_all_with_a_choice_is_bad_usage():
    r = _cli("warm", "--all", "--protocol", "sensors", "--json")
    assert r.returncode == 2
    assert "--all warms every choice" in r.stderr and r.stdout == ""


def test_one_flights_parts_are_its_own_choices_and_all_covers_every_law():
    ap, sim = parts_for("acfb", "sensors", realtime=True, serial=False)
    assert (ap.who, ap.law, ap.protocol, ap.lockstep, ap.serial) == ("autopilot", "acfb", "sensors", False, False)
    assert (sim.who, sim.protocol, sim.lockstep) == ("simulator", "sensors", False)
    every = parts_for(everything=True)
    assert {p.law for p in every if p.who == "autopilot"} == set(LAWS)
    assert all(p.protocol is None and p.lockstep is None and p.serial for p in every if p.who != "in-process")


@pytest.mark.e2e
def test_warm_json_is_one_object_and_leaves_the_cache_warm():
    r = _cli("warm", "--json", timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout)
    assert [p["part"] for p in out["parts"]] == [
        "autopilot, eso, state mode, lockstep",
        "simulator, state mode, lockstep",
    ]
    assert all(p["signatures"] > 0 for p in out["parts"])
    assert not numba_cache.is_cold(out["cache_dir"])


@pytest.mark.e2e
def test_the_simulator_says_once_that_it_waits_for_its_autopilot(tmp_path):
    # no autopilot: the simulator waits until its startup timeout, 12 s (a line every 10 s
    # before the first reply was the old behaviour: two lines here), and gives up, exit 1
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # a port nobody reads: the states go nowhere
    r = _cli(
        "sim",
        "--hil",
        f"udpout:127.0.0.1:{port}",
        "--duration",
        "1",
        "--timeout",
        "1",
        "--startup-timeout",
        "12",
        timeout=300,
    )
    assert r.returncode == 1, r.stderr[-3000:]
    waiting = [ln for ln in r.stderr.splitlines() if "waiting for HIL_ACTUATOR_CONTROLS" in ln]
    assert len(waiting) == 1, r.stderr[-3000:]
    assert "first run compiles its kernels first" in waiting[0] and "giving up after 12 s" in waiting[0]
    assert "simulator gave up" in r.stderr
