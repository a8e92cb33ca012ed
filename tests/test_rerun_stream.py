"""telemetry.rerun_stream (and rerun_layout, rerun_read): an .rrd read back with rerun's own reader
holds every documented entity, one sample per control step, equal bit for bit to the run's time
histories; the blueprint mirrors Figures 3-9; telemetry never changes the flight (Drake rule)."""

from __future__ import annotations

import argparse
import dataclasses
import math
import signal
import time

import numpy as np
import pytest
from conftest import took

from autopilot import signals as sig
from autopilot.controller import ControllerParams
from autopilot.core import AutopilotCore
from sitl import scenario
from sitl.flight import in_process, launcher
from sitl.simulator import SimulatorCore
from telemetry import history as hc
from telemetry import rerun_layout as layout
from telemetry import rerun_read, rundir
from telemetry import rerun_stream as rs

COLUMNS = {"sim": hc.SIM_COLUMNS, "autopilot": sig.NAMES}


@pytest.fixture(autouse=True)
def _deadline():
    """Fail a test that runs longer than 90 s instead of hanging CI (no pytest-timeout here)."""
    def boom(*_):
        raise TimeoutError("test exceeded 90 s")
    old = signal.signal(signal.SIGALRM, boom)
    signal.alarm(90)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)


def short(duration_s: float = 3.0):
    return dataclasses.replace(scenario.load(), duration_s=duration_s)


def opts(**kw) -> argparse.Namespace:
    return argparse.Namespace(**({"rerun": "save", "rrd": None, "recording_id": None, "out": None} | kw))


def same_metrics(a: dict, b: dict) -> bool:
    if a.keys() != b.keys():
        return False
    for k in a:
        x, y = a[k], b[k]
        if isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y):
            continue
        if x != y:
            return False
    return True


def check_entities(data: dict, side: str, hist: np.ndarray, t_ns: np.ndarray) -> None:
    """Every entity of ``side``: one sample per row, sim_time exact, values bit-identical."""
    for e in layout.entities(side):
        assert e.path in data, f"{e.path} missing"
        got = data[e.path]
        assert got["value"].shape == (len(hist),), e.path
        assert np.array_equal(got["sim_time_ns"], t_ns), e.path
        assert np.array_equal(got["value"], hist[:, COLUMNS[side].index(e.column)]), e.path
        assert np.all(np.diff(got["wall_time_ns"]) >= 0), e.path


def sim_time_ns(sim: np.ndarray, period_us: int) -> np.ndarray:
    t_ns = np.arange(len(sim), dtype=np.int64) * period_us * 1000
    assert np.array_equal(np.round(sim[:, hc.C_T] * 1e6).astype(np.int64) * 1000, t_ns)
    return t_ns


def test_entity_table_covers_the_issue_and_the_blueprint_covers_figures_3_to_9():
    paths = [e.path for e in layout.ENTITIES]
    assert len(paths) == len(set(paths))
    sim_cols = {e.column for e in layout.entities("sim")}
    assert sim_cols == set(hc.SIM_COLUMNS) - {"t_s"}           # all ground truth
    ap_cols = {e.column for e in layout.entities("autopilot")}
    for c in ("h_d_m", "h_d_dot_m_s", "mu_r_rad", "theta_r_rad", "q_r_rad_s", "x_mu_r_rad_s",
              "x_theta_r_rad_s", "x_q_r_rad_s2", "d_mu_hat_rad_s", "d_q_hat_rad_s2", "z_h_m",
              "z_mu_rad", "z_theta_rad", "z_q_rad_s", "delta1_rad", "h_est_m", "mu_est_rad"):
        assert c in ap_cols
    origins = {v[2] for v in layout.VIEWS}
    assert {p.rsplit("/", 1)[0] for p in paths} == origins     # every entity is in a view
    figs = [v[1].split()[1] for v in layout.VIEWS if v[1].startswith("Fig.")]
    assert figs == ["3a", "3b", "4", "5", "6", "7", "8", "9a", "9b"]
    for e in layout.ENTITIES:                                       # the docstring documents each
        assert e.path in layout.__doc__ and e.column in layout.__doc__


def test_rrd_read_back_equals_the_histories_and_telemetry_changes_nothing(tmp_path):
    sc = short(3.0)
    params = ControllerParams()
    o = opts(rrd=str(tmp_path / "flight.rrd"), recording_id="test-rrd")
    taps = []

    def keep(side):
        f = rs.taps_factory(side, o)
        return lambda core: taps.extend(f(core)) or taps[-1:]

    t_start = time.time_ns()
    on = in_process.fly(sc, params, sim_taps=keep("sim"), ap_taps=keep("autopilot"))
    t_end = time.time_ns()
    off = in_process.fly(sc, params)
    # Drake rule: telemetry is read out, never fed back
    assert np.array_equal(on.sim, off.sim) and np.array_equal(on.ap, off.ap)
    assert same_metrics(on.metrics, off.metrics)

    # batched columns, never per sample: at most one batch per 100 ms of simulation time
    for tap in taps:
        st = tap.stats()
        assert st["rows"] == sc.steps
        assert 1 <= st["batches"] <= sc.steps // tap.every + 1

    info, data = rerun_read.read_rrd(tmp_path / "flight.rrd")
    assert info["recording_id"] == "test-rrd" and info["application_id"] == rs.APP_ID
    assert set(data) == {e.path for e in layout.ENTITIES}          # one file holds both sides
    t_ns = sim_time_ns(on.sim, sc.period_us)
    check_entities(data, "sim", on.sim, t_ns)
    check_entities(data, "autopilot", on.ap, t_ns)
    for v in data.values():                                     # wall clock of the flight
        assert t_start <= v["wall_time_ns"][0] and v["wall_time_ns"][-1] <= t_end
    assert info["views"] == {name: origin for _, name, origin in layout.VIEWS}


def test_default_paths_and_one_recording_id_per_process(tmp_path):
    o = opts(out=str(tmp_path))
    assert rs.rrd_path("sim", o) == tmp_path / "sim.rrd"
    assert rs.rrd_path("autopilot", o) == tmp_path / "autopilot.rrd"
    assert rs.recording_id(o) == rs.recording_id(opts())        # generated once, shared
    assert rs.recording_id(opts(recording_id="X")) == "X"
    with pytest.raises(ValueError):
        rs.taps_factory("plant", o)

    sc = short(0.5)
    res = in_process.fly(sc, sim_taps=rs.taps_factory("sim", o), ap_taps=rs.taps_factory("autopilot", o))
    sim_info, sim_data = rerun_read.read_rrd(tmp_path / "sim.rrd")
    ap_info, ap_data = rerun_read.read_rrd(tmp_path / "autopilot.rrd")
    assert sim_info["recording_id"] == ap_info["recording_id"] == rs.recording_id(o)
    assert set(sim_data) == {e.path for e in layout.entities("sim")}
    assert set(ap_data) == {e.path for e in layout.entities("autopilot")}
    t_ns = sim_time_ns(res.sim, sc.period_us)
    check_entities(sim_data, "sim", res.sim, t_ns)
    check_entities(ap_data, "autopilot", res.ap, t_ns)


def test_autopilot_tap_ignores_repeated_states_and_sim_tap_reads_the_history(tmp_path):
    sc = short(0.3)
    o = opts(rrd=str(tmp_path / "repeat.rrd"), recording_id="repeat")
    sim, ap = SimulatorCore(sc), AutopilotCore(ControllerParams(), sc)
    (stap,), (atap,) = rs.taps_factory("sim", o)(sim), rs.taps_factory("autopilot", o)(ap)
    while not sim.done:
        frame = sim.state_frame()
        ap.receive(frame)
        atap.on_step(ap)
        reply = ap.receive(frame)          # the simulator re-sent the same state
        atap.on_step(ap)
        assert took(sim, reply)
        stap.on_step(sim)
    stap.close()
    atap.close()
    atap.close()                           # idempotent
    _, data = rerun_read.read_rrd(tmp_path / "repeat.rrd")
    t_ns = sim_time_ns(sim.flown(), sc.period_us)
    check_entities(data, "sim", sim.flown(), t_ns)
    check_entities(data, "autopilot", ap.history(), t_ns)


@pytest.mark.e2e
def test_two_processes_write_one_recording_in_two_files(tmp_path):
    sc = short(3.0)
    summary, out, status = launcher.fly_two_process(
        sc, ControllerParams(), None, str(tmp_path / "run"), timeout_s=20.0,
        child_args=["--rerun", "save", "--recording-id", "X"])
    assert status == 0
    run = rundir.read(out)
    sim_info, sim_data = rerun_read.read_rrd(out / "sim.rrd")
    ap_info, ap_data = rerun_read.read_rrd(out / "autopilot.rrd")
    assert sim_info["recording_id"] == ap_info["recording_id"] == "X"
    assert set(sim_data) == {e.path for e in layout.entities("sim")}
    assert set(ap_data) == {e.path for e in layout.entities("autopilot")}
    t_ns = sim_time_ns(run["sim"], sc.period_us)
    check_entities(sim_data, "sim", run["sim"], t_ns)             # equal to the run directory
    check_entities(ap_data, "autopilot", run["ap"], t_ns)
    assert sim_info["views"] == ap_info["views"] == {name: origin for _, name, origin in layout.VIEWS}


# ----------------------------------------------------------------------------- progress bar
# (telemetry.progress: the other live read-out of a flight; kept with the live telemetry tests)

def test_progress_bar_lines_rtf_and_child_progress_lines():
    import io

    from telemetry.progress import Progress, follow_lines, parse_line

    now = [100.0]
    out = io.StringIO()
    bar = Progress(100.0, stream=out, tty=False, line_interval_s=10.0, clock=lambda: now[0])
    now[0] = 102.0                       # start-up (compiling, children starting) does not count
    bar.update(1.0, 0.25)
    now[0] = 104.0
    bar.update(41.0, -0.125)            # within the line interval: not drawn
    assert bar.rtf() == 20.0            # (41 - 1) s simulated in 2 s of wall time
    now[0] = 112.5
    bar.update(100.0, 0.01)
    bar.close()
    lines = out.getvalue().splitlines()
    assert len(lines) == 3 and "\r" not in out.getvalue()
    assert "t=    1.0/100 s" in lines[0] and "error +0.2500 m" in lines[0]
    assert "100.0%" in lines[-1] and "RTF    9.4" in lines[-1] and "error +0.0100 m" in lines[-1]

    tty = io.StringIO()
    bar = Progress(10.0, stream=tty, tty=True, tty_interval_s=0.0, clock=lambda: now[0])
    bar.update(5.0)
    bar.message("sim: something happened")
    bar.close()
    assert tty.getvalue().startswith("\rfly [") and "\r\x1b[Ksim: something happened\n" in tty.getvalue()
    assert tty.getvalue().endswith("\n")

    assert parse_line("sim t=   10.0 s  h= 450.123 m\n") == (10.0, None)
    assert parse_line("autopilot t=12.5 s err=-0.0312 m") == (12.5, -0.0312)
    assert parse_line("sim: HIL link udpout:127.0.0.1:1 (loopback)") is None

    r, w = io.StringIO("sim: starting\nsim t=   10.0 s  h= 1.0 m\nsim t=   20.0 s  h= 1.0 m\n"), io.StringIO()
    bar = Progress(20.0, stream=io.StringIO(), tty=False, clock=lambda: now[0])
    follow_lines(r, bar, out=w).join(timeout=10)
    assert w.getvalue() == "sim: starting\n" and bar.sim_s == 20.0


def test_autopilot_progress_line_feeds_the_bar_its_tracking_error(capsys):
    # the shell's line every 10 s of sim time, from a real core flying in memory
    import dataclasses

    from autopilot import signals as sig
    from autopilot.controller import ControllerParams
    from autopilot.core import AutopilotCore
    from autopilot.process import AutopilotShell
    from sitl import scenario
    from sitl.link import endpoints
    from sitl.simulator import SimulatorCore
    from telemetry.progress import parse_line

    sc = dataclasses.replace(scenario.load(), duration_s=0.45)
    sim, ap = SimulatorCore(sc), AutopilotCore(ControllerParams(), sc)
    shell = AutopilotShell(ap, endpoints.parse("udpin:127.0.0.1:0"))
    shell.progress_us = 200_000
    shell.next_progress_us = 200_000
    lines = []
    while not sim.done:
        assert took(sim, ap.receive(sim.state_frame(), 0.0))
        if ap.last_time_usec >= shell.next_progress_us:
            shell.progress_line()
            lines.append(capsys.readouterr().err)
    assert len(lines) == 2                      # at 0.2 and 0.4 s
    t, err = parse_line(lines[0])
    row = ap.rows[200]
    assert t == 0.2 and err == pytest.approx(row[sig.H_EST] - row[sig.H_D], abs=1e-4)
