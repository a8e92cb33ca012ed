"""The lockstep waiting policy (sitl/link/wait.py, issue 20): the bounded spin on a real
socket, the launcher's placement and ``--wait auto``'s choice, and flights that are
bit-identical whichever policy waits (the policy changes when a datagram is read, never what
is computed). No timing is asserted: which policy is faster is the benchmark's to say."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import pyarrow.parquet as pq
import pytest

from sitl.flight import wait_probe
from sitl.flight.wait_probe import resolve_wait
from sitl.link.wait import ADAPT_WAITS, Spinner, Wait


@pytest.fixture
def pair():
    a, b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    a.bind(("127.0.0.1", 0))
    b.bind(("127.0.0.1", 0))
    a.connect(b.getsockname())
    b.setblocking(False)
    yield a, b
    a.close()
    b.close()


def test_spinner_finds_a_datagram_and_runs_out_without_one(pair):
    a, b = pair
    sp = Spinner(spin_s=2e-3, turn_s=1.0)
    sp.begin()
    a.send(b"state")
    assert sp.recvfrom(b, 2048)[0] == b"state"
    with pytest.raises(BlockingIOError):  # nothing comes: back to the loop after spin_s
        sp.recvfrom(b, 2048)
    assert (sp.hits, sp.misses, sp.turns_cut) == (1, 1, 0)
    sp.turn_end = 0.0  # the loop's turn is due: no spin at all
    a.send(b"next")
    with pytest.raises(BlockingIOError):
        sp.recvfrom(b, 2048)
    assert sp.turns_cut == 1
    assert b.recvfrom(2048)[0] == b"next"  # still there for the loop's read


def test_adaptive_spinner_blocks_when_its_spins_run_out(pair):
    _, b = pair
    sp = Spinner(spin_s=1e-6, turn_s=1.0, adaptive=True)
    sp.begin()
    for _ in range(ADAPT_WAITS):
        with pytest.raises(BlockingIOError):
            sp.recvfrom(b, 2048)
    assert sp.chose == "block" and not sp.on
    assert sp.report()["spin_misses"] == ADAPT_WAITS


def test_placement_of_each_policy(monkeypatch):
    block = resolve_wait("block", "auto", False, (81, 106))
    assert block.policy is Wait.BLOCK and block.sim_cpu == block.ap_cpu is not None
    rt = resolve_wait("spin", "auto", True, (81, 106))
    assert rt.policy is Wait.BLOCK and "real time" in rt.note and rt.sim_cpu is None
    one = resolve_wait("spin", 0, False, (81, 106))  # both on CPU 0: spinning would hold it
    assert one.policy is Wait.BLOCK and one.sim_cpu == one.ap_cpu == 0 and "blocking" in one.note
    relayed = resolve_wait("spin", "auto", False, (81, 106), relayed=True)  # a relay shares the sim's CPU
    assert relayed.policy is Wait.BLOCK and "relay" in relayed.note
    free = resolve_wait("spin", "none", False, (81, 106))
    assert free.policy is Wait.SPIN and free.sim_cpu is None is free.ap_cpu
    spin = resolve_wait("spin", "auto", False, (81, 106))
    if len(os.sched_getaffinity(0)) >= 2:
        assert spin.policy is Wait.SPIN and None is not spin.sim_cpu != spin.ap_cpu is not None
    else:
        assert spin.policy is Wait.BLOCK and "two CPUs" in spin.note
    seen = []

    def fake(chose):
        def probe(block_cpus, spin_cpus, *sizes):
            seen.append((block_cpus, spin_cpus, sizes))
            return {"block_us": 2.0, "spin_us": 1.0, "chose": chose, "probe_seconds": 0.0}

        return probe

    if len(os.sched_getaffinity(0)) >= 2:
        s = resolve_wait("auto", "auto", False, (81, 106), probe=fake("spin"))
        b = resolve_wait("auto", "auto", False, (81, 106), probe=fake("block"))
        assert s.policy is Wait.SPIN and s.sim_cpu != s.ap_cpu and s.probe["chose"] == "spin"
        assert b.policy is Wait.BLOCK and b.sim_cpu == b.ap_cpu
        (bc, sc, sizes), _ = seen  # block measured on one CPU, spin on two, the link's frames
        assert bc[0] == bc[1] and sc[0] != sc[1] and sizes == (81, 106)

    def silent(*_args):
        raise TimeoutError("wait probe: the other side went silent")

    failed = resolve_wait("auto", "auto", False, (81, 106), probe=silent)  # never hangs a launch: today's policy
    assert failed.policy is Wait.BLOCK and "probe failed" in failed.note or len(os.sched_getaffinity(0)) < 2


@pytest.mark.skipif(not hasattr(os, "fork"), reason="the probe forks")
def test_auto_probe_measures_both_policies_with_real_sockets():
    cpus = sorted(os.sched_getaffinity(0))
    r = wait_probe.choose((cpus[0], cpus[0]), (cpus[0], cpus[-1]), 81, 106, n=200, rounds=1)
    assert r["chose"] in ("block", "spin") and r["block_us"] > 0 and r["spin_us"] > 0
    assert r["chose"] == ("spin" if r["spin_us"] < r["block_us"] else "block")


def _fly(tmp_path, name: str, *extra: str) -> tuple[dict, dict]:
    out = tmp_path / name
    r = subprocess.run(
        [sys.executable, "-m", "scripts.cli", "fly", "--duration", "2", "--json", "--quiet", "--out", str(out), *extra],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads(r.stdout)
    tables = {f: pq.read_table(out / f) for f in ("sim.parquet", "autopilot.parquet")}
    reports = {
        "summary": summary,
        "sim": json.loads((out / "sim_report.json").read_text()),
        "autopilot": json.loads((out / "autopilot_report.json").read_text()),
    }
    return tables, reports


@pytest.mark.e2e
def test_a_spinning_flight_is_bit_identical_to_a_blocking_one(tmp_path):
    ref, rb = _fly(tmp_path, "block", "--no-gcs", "--wait", "block")
    spun, rs = _fly(tmp_path, "spin", "--wait", "spin")  # ground-station links on: the spin yields to them
    auto, ra = _fly(tmp_path, "auto", "--no-gcs")  # fly's default: --wait auto
    assert rb["summary"]["wait_policy"] == "block" and rb["sim"]["wait"] == {"policy": "block"}
    two = len(os.sched_getaffinity(0)) >= 2
    assert rs["summary"]["wait_policy"] == ("spin" if two else "block")
    if two:
        for side in ("sim", "autopilot"):  # both children spun (hit, ran out or yielded)
            w = rs[side]["wait"]
            assert w["policy"] == "spin" and w["spin_hits"] + w["spin_misses"] + w["turns_cut"] > 0
        assert rs["autopilot"]["gcs"]["turn_ms"]["n"] > 0  # ground-station turns ran meanwhile
        assert ra["summary"]["wait"]["probe"]["chose"] == ra["summary"]["wait_policy"]   # the default probed
    for tables in (spun, auto):
        for f, t in tables.items():
            assert t.column_names == ref[f].column_names
            for c in t.column_names:  # raw bytes, column by column
                assert t.column(c).to_numpy().tobytes() == ref[f].column(c).to_numpy().tobytes(), (f, c)
