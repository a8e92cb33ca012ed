"""Histories streamed to disk as a flight goes (telemetry.history_stream): the same Parquet
files at a clean end, every complete chunk after a SIGKILL, and the launcher's one line when
a child is killed outright (issue 24)."""

import json
import os
import signal
import subprocess
import time

import numpy as np
import psutil
import pyarrow.parquet as pq
import pytest
from conftest import REPO, cli

from autopilot import signals as sig
from autopilot.controller import ControllerParams
from autopilot.core import AutopilotCore
from sitl import history as hc
from sitl import scenario
from telemetry import history_stream as hs
from telemetry import rundir


def _rows(n: int, m: int, seed: int = 0) -> np.ndarray:
    a = np.random.default_rng(seed).standard_normal((n, m))
    a[3, 1], a[4, 2] = np.nan, -0.0           # kept bit for bit, as the Parquet files keep them
    return a


def test_a_streamed_history_consolidates_into_the_file_rundir_writes(tmp_path):
    sim, ap = _rows(2300, hc.N_SIM), _rows(2300, sig.N_OUT, 1)
    t = np.arange(2300, dtype=np.int64) * 1000
    ref = rundir.write(tmp_path / "ref", sim, ap, {}, {}, ap_time_us=t)
    d = tmp_path / "streamed"
    s_sim, s_ap = rundir.open_stream(d, "sim"), rundir.open_stream(d, "autopilot")
    for i in range(0, 2300, 500):             # chunks, the last one short
        s_sim.write(sim[i:i + 500])
        s_ap.write(ap[i:i + 500], t[i:i + 500])
    assert rundir.missing_histories(d) == []  # readable while the flight goes on
    assert np.array_equal(rundir.read_sim(d)[1].view(np.uint64), sim.view(np.uint64))
    rundir.finish_stream(s_sim)
    rundir.finish_stream(s_ap)
    assert sorted(p.name for p in d.iterdir()) == [rundir.AP_FILE, rundir.SIM_FILE]   # streams removed
    for f in (rundir.SIM_FILE, rundir.AP_FILE):
        assert pq.read_schema(d / f).equals(pq.read_schema(ref / f), check_metadata=True)   # units too
    a, b = rundir.read_autopilot(d), rundir.read_autopilot(ref)
    assert a[0] == b[0] and np.array_equal(a[1].view(np.uint64), b[1].view(np.uint64))
    assert np.array_equal(a[2], b[2]) and np.array_equal(rundir.read_ap_time(d), t)
    assert np.array_equal(rundir.read_sim(d)[1].view(np.uint64), sim.view(np.uint64))


@pytest.mark.parametrize("cut", ["empty", "in_schema", "in_third_chunk", "no_end_marker", "complete"])
def test_a_stream_cut_anywhere_reads_back_every_complete_chunk(tmp_path, cut):
    ap = _rows(1000, sig.N_OUT)
    t = np.arange(1000, dtype=np.int64) * 1000
    s = rundir.open_stream(tmp_path, "autopilot")
    sizes = []                                # the file's size after each chunk
    for i in range(0, 1000, 250):
        s.write(ap[i:i + 250], t[i:i + 250])
        sizes.append(s.path.stat().st_size)
    s.close()
    data = s.path.read_bytes()
    keep = {"empty": 0, "in_schema": 5, "in_third_chunk": sizes[1] + 100, "no_end_marker": sizes[-1],
            "complete": len(data)}[cut]
    s.path.write_bytes(data[:keep])           # what a writer killed at that byte leaves
    whole = sum(1 for z in sizes if z <= keep) * 250
    rows, last, where = rundir.history_extent(tmp_path, "autopilot")
    assert rows == whole
    assert where == ("stream" if cut == "complete" else "stream, cut short")
    if whole:
        cols, got, times = rundir.read_autopilot(tmp_path)
        assert np.array_equal(got.view(np.uint64), ap[:whole].view(np.uint64)) and last == t[whole - 1]
        assert np.array_equal(times, t[:whole])


def test_the_simulator_core_gives_back_rows_it_has_streamed():
    store = hc.RowStore(100_000, hc.N_SIM)
    store.rows[:] = 1.0
    store.release(50_000)
    assert not store.rows[:49_000].any()                      # whole pages below the mark: zero
    assert (store.rows[50_000:] == 1.0).all()                  # the rest untouched
    assert store.rows.flags.c_contiguous and store.rows.flags.writeable


def test_the_autopilot_core_hands_over_all_but_its_newest_row():
    sc = scenario.load()
    core = AutopilotCore(ControllerParams(), sc)
    core.rows = [np.full(sig.N_OUT, float(i)) for i in range(10)]
    core.times_us = [i * 1000 for i in range(10)]
    rows, t = core.take_rows(100)
    assert rows.shape == (9, sig.N_OUT) and t.tolist() == [i * 1000 for i in range(9)]
    assert len(core.rows) == 1 and core.rows[0][0] == 9.0 and core.states_answered == 10


def _stream_rows(path) -> int:
    return hs.stream_rows(path) if path.exists() else 0


@pytest.mark.e2e
def test_both_children_killed_outright_leave_histories_report_and_one_line(tmp_path):
    """SIGKILL to both children 8 s into a 20 s real-time flight: fly exits 1 with one line
    naming them and what was kept (no traceback), the histories read back to at least 7 s,
    and report and replay --partial work on the run directory."""
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    p = subprocess.Popen(cli("fly", "--real-time", "--duration", "20", "--quiet", "--no-gcs", "--out", str(out)),
                         stderr=subprocess.PIPE, text=True, env=env, cwd=REPO, start_new_session=True)
    try:
        end = time.monotonic() + 400                    # a cold numba cache compiles first
        while _stream_rows(out / "sim.arrows") < 8000 and p.poll() is None and time.monotonic() < end:
            time.sleep(0.1)
        assert p.poll() is None, p.stderr.read()[-3000:]
        kids = psutil.Process(p.pid).children()
        assert sorted(k.cmdline()[3] for k in kids) == ["autopilot", "sim"]
        for k in kids:
            k.kill()
        err = p.stderr.read()
        rc = p.wait(timeout=60)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=10)
    assert rc == 1, err[-3000:]
    assert "Traceback" not in err, err[-3000:]
    lines = [ln for ln in err.splitlines() if ln.startswith("launcher:")]
    assert len(lines) == 1 and "killed by SIGKILL" in lines[0] and "kept simulator history" in lines[0], err[-3000:]
    assert "simulator ended early (killed by SIGKILL)" in lines[0] or "autopilot ended early" in lines[0]
    sim = rundir.read_sim(out)[1]
    _, ap, t = rundir.read_autopilot(out)
    assert len(sim) >= 7000 and sim[-1, hc.C_T] >= 7.0 - 1e-9            # at least 7 s of both
    assert t[-1] >= 7_000_000 - 1000 and len(ap) == len(t)
    assert np.array_equal(np.round(sim[:, hc.C_T] * 1e3), np.arange(len(sim)))   # every row, in order
    facts = json.loads((out / "metrics.json").read_text())    # stopped, not diverged: it flew in band
    assert facts["completed"] is False and facts["diverged"] is False and "ended early" in facts["stopped"]
    r = subprocess.run(cli("report", str(out), "--out", str(tmp_path / "rep")), env=env, cwd=REPO,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert (tmp_path / "rep" / "fig3_altitude.png").is_file()
    r = subprocess.run(cli("replay", str(out), "--partial"), env=env, cwd=REPO, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0 and "reproduced" in r.stderr, r.stderr[-3000:]


def test_a_history_without_a_row_consolidates_into_an_empty_file(tmp_path):
    """A flight that never started (the simulator gave up waiting for the autopilot): each
    process still leaves its history, of no rows, and the readers read it."""
    for name in ("sim", "autopilot"):
        rundir.finish_stream(rundir.open_stream(tmp_path, name))
    assert rundir.read_sim(tmp_path)[1].shape == (0, hc.N_SIM)
    cols, ap, t = rundir.read_autopilot(tmp_path)
    assert ap.shape == (0, sig.N_OUT) and t.shape == (0,) and rundir.missing_histories(tmp_path) == []
