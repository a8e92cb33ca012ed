"""Campaigns (sitl/campaign/): expansion and seeding, the same results on the local
process pool, in this process and on a Dask LocalCluster, resume after an interrupt
without re-flying finished cases, bad input -> exit 2, and the faithful two-process mode
against the in-process one.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from conftest import cli

from autopilot.controller import ControllerParams
from scripts.cli import main as cli_main
from sitl import campaign as cp
from sitl.aircraft import COEFFICIENTS

TINY = """
[campaign]
name = "tiny"
seed = 3
envelope_bucket_s = 0.1

[grid]
controller = ["eso", "acfb", "pid"]
signs = [[1, 1, 1, 1, 1, 1], [-1, 1, -1, 1, -1, 1]]
duration_s = {duration}

[grid.pulse]
start_s = 1.0

[random]
draws = {draws}

[random.pulse]
moment_Nm = {{ uniform = [0.0, 20.0] }}
"""


def _tiny(tmp_path: Path, duration: float = 3.0, draws: int = 2, name: str = "tiny.toml") -> Path:
    p = tmp_path / name
    p.write_text(TINY.format(duration=duration, draws=draws))
    return p


def _result_rows(out: Path) -> dict[str, str]:
    """case id -> canonical JSON of its row without the timing fields (NaN-safe equality)."""
    rows = {}
    for line in (out / "results.jsonl").read_text().splitlines():
        r = json.loads(line)
        for k in cp.TIMING_FIELDS:
            r.pop(k)
        rows[r["case_id"]] = json.dumps(r, sort_keys=True)
    return rows


def _envelopes(out: Path) -> dict[str, dict]:
    env = {}
    for p in sorted((out / "envelopes").glob("*.npz")):
        with np.load(p) as z:
            env[p.stem] = {k: z[k].tobytes() for k in z.files}
    return env


# ----------------------------------------------------------------------------- expansion

def test_grid_times_draws_count_and_seeding():
    doc = {"campaign": {"seed": 11},
           "grid": {"controller": ["eso", "acfb", "pid"], "signs": "corners",
                    "pulse": {"moment_Nm": {"linspace": [0.0, 20.0, 5]}}},
           "random": {"draws": 4, "coef": {"uniform": [-0.15, 0.15]},
                      "initial": {"alpha_deg": {"normal": [3.41, 0.2]}}}}
    c = cp.from_dict(doc, "<test>")
    cases = cp.expand(c)
    assert len(cases) == 3 * 64 * 5 * 4
    assert [k.index for k in cases] == list(range(len(cases)))
    assert len({k.case_id for k in cases}) == len(cases)
    assert {tuple(k.factors["signs"]) for k in cases} == set(__import__("itertools").product((1, -1), repeat=6))
    assert sorted({k.factors["pulse.moment_Nm"] for k in cases}) == [0.0, 5.0, 10.0, 15.0, 20.0]
    # reproducible: a second expansion is identical, ids included
    again = cp.expand(cp.from_dict(doc, "<test>"))
    assert [(k.case_id, k.factors) for k in again] == [(k.case_id, k.factors) for k in cases]
    # draw d is the same at every grid point (common random numbers), and comes from the
    # documented stream numpy.random.default_rng([seed, d, crc32(factor)])
    for d in range(4):
        same = {json.dumps({n: v for n, v in k.factors.items() if n.startswith(("coef.", "initial."))})
                for k in cases if k.factors["draw"] == d}
        assert len(same) == 1
        k = next(k for k in cases if k.factors["draw"] == d)
        for name in COEFFICIENTS:
            rng = np.random.default_rng([11, d, zlib.crc32(f"coef.{name}".encode())])
            assert k.factors[f"coef.{name}"] == rng.uniform(-0.15, 0.15)
            assert -0.15 <= k.factors[f"coef.{name}"] <= 0.15
    per_draw = [next(k for k in cases if k.factors["draw"] == d).factors["coef.C_L0"] for d in range(4)]
    assert len(set(per_draw)) == 4
    # six coefficients are drawn independently
    assert len({cases[0].factors[f"coef.{n}"] for n in COEFFICIENTS}) == 6
    # another seed: other draws, same grid
    other = cp.expand(cp.from_dict({**doc, "campaign": {"seed": 12}}, "<test>"))
    assert [k.factors["signs"] for k in other] == [k.factors["signs"] for k in cases]
    assert other[0].factors["coef.C_L0"] != cases[0].factors["coef.C_L0"]


def test_random_corners_and_choice():
    c = cp.from_dict({"random": {"draws": 50, "signs": "corners", "controller": {"choice": ["eso", "pid"]}}})
    cases = cp.expand(c)
    assert len(cases) == 50
    assert all(len(k.factors["signs"]) == 6 and set(k.factors["signs"]) <= {-1, 1} for k in cases)
    assert len({tuple(k.factors["signs"]) for k in cases}) > 30
    assert {k.factors["controller"] for k in cases} == {"eso", "pid"}


def test_case_factors_reach_scenario_and_controller():
    c = cp.load_campaign("smoke")
    f = {"controller": "pid", "signs": [-1, 1, 1, 1, 1, 1], "coef.C_mq": 0.1, "pulse.moment_Nm": 20.0,
         "disturbance.q.1.amplitude": 6.0, "disturbance.mu.scale": 2.0, "initial.alpha_deg": 4.0,
         "rate_hz": 500.0, "duration_s": 7.0, "param.PID_K_P": 30.0}
    sc, params = cp.build_case(c.scenario_doc, f)
    nom = sc.nominal
    assert sc.aircraft.C_L0 == nom.C_L0 * (1 - 0.15)                 # sign corner
    assert sc.aircraft.C_m0 == nom.C_m0 * (1 + 0.15)
    assert sc.aircraft.C_mq == nom.C_mq * (1 + 0.1)                  # coef overrides the sign
    assert sc.disturbances.pulse_moment_Nm == 20.0
    assert sc.disturbances.d_q[1].amplitude == 6.0
    assert [s.amplitude for s in sc.disturbances.d_mu] == [1.0, 5.0]  # 0.5, 2.5 doubled
    assert math.isclose(sc.alpha0_rad, math.radians(4.0), rel_tol=1e-15)
    assert (sc.rate_hz, sc.duration_s) == (500.0, 7.0)
    assert params.kind.name == "PID"
    assert dict((r[0], r[1]) for r in params.parameter_table())["PID_K_P"] == 30.0
    # the base document is not changed by building a case
    assert c.scenario_doc["disturbance"]["q"][1]["amplitude"] == 12.0


# ----------------------------------------------------------------------------- executors

def test_pool_serial_and_dask_give_identical_results(tmp_path):
    from distributed import LocalCluster

    c = cp.load_campaign(str(_tiny(tmp_path)))
    every = cp.Histories.ALL
    pool = cp.run_campaign(c, tmp_path / "pool", workers=2, report=False, histories=every)
    serial = cp.run_campaign(c, tmp_path / "serial", workers=1, report=False)
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=True, dashboard_address=None,
                      silence_logs=40) as cluster:
        dask = cp.run_campaign(c, tmp_path / "dask", scheduler=cluster.scheduler_address, report=False,
                               histories=every)
    assert "Dask" in dask["executor"] and "local processes" in pool["executor"]
    for r in (pool, serial, dask):
        assert r["flown"] == 12 and r["finished"] == 12 and not r["interrupted"]
        assert r["status_counts"][cp.Status.ERROR.value] == 0
    ref = _result_rows(tmp_path / "pool")
    assert len(ref) == 12
    assert _result_rows(tmp_path / "serial") == ref
    assert _result_rows(tmp_path / "dask") == ref
    env = _envelopes(tmp_path / "pool")
    assert len(env) == 12 and _envelopes(tmp_path / "dask") == env == _envelopes(tmp_path / "serial")
    # the tidy tables are the same bytes once the timing columns are dropped
    def table(d):
        lines = (tmp_path / d / "results.csv").read_text().splitlines()
        head = lines[0].split(",")
        keep = [i for i, h in enumerate(head) if h not in cp.TIMING_FIELDS]
        return [[row.split(",")[i] for i in keep] for row in lines]
    assert table("dask") == table("pool")
    assert len(table("pool")) == 13
    # per-case time histories on request: written by the pool's workers, and by this
    # process for the cluster's (whose workers need not share a disk); the same bits
    from telemetry import rundir

    for cid in ref:
        a, b = rundir.read(tmp_path / "pool" / "histories" / cid), rundir.read(tmp_path / "dask" / "histories" / cid)
        assert a["sim"].shape == (3000, len(a["sim_columns"]))
        assert np.array_equal(a["sim"], b["sim"]) and np.array_equal(a["ap"], b["ap"])
        assert a["config"]["case"]["case_id"] == cid
    assert not any((tmp_path / "serial" / "histories").iterdir())


# ----------------------------------------------------------------------------- resume

def test_resume_after_a_stop_never_reflies_finished_cases(tmp_path):
    c = cp.load_campaign(str(_tiny(tmp_path)))
    out = tmp_path / "run"
    first = cp.run_campaign(c, out, workers=1, max_cases=5, report=False)
    assert first["flown"] == 5 and first["pending"] == 7
    log = (out / "results.jsonl").read_bytes()
    mtimes = {p.name: p.stat().st_mtime_ns for p in (out / "envelopes").glob("*.npz")}
    assert len(mtimes) == 5
    second = cp.run_campaign(c, out, workers=2, report=True)
    assert second["resumed"] == 5 and second["flown"] == 7 and second["pending"] == 0
    assert not set(first["flown_ids"]) & set(second["flown_ids"])
    assert (out / "results.jsonl").read_bytes().startswith(log)          # appended, not rewritten
    assert {p.name: p.stat().st_mtime_ns for p in (out / "envelopes").glob("*.npz")
            if p.name in mtimes} == mtimes
    assert len((out / "results.csv").read_text().splitlines()) == 13
    assert (out / "report" / "report.md").is_file()
    third = cp.run_campaign(c, out, workers=2, report=False)
    assert third["flown"] == 0 and third["resumed"] == 12


def test_torn_last_line_is_dropped_and_error_rows_are_flown_again(tmp_path, monkeypatch):
    c = cp.load_campaign(str(_tiny(tmp_path, duration=1.0, draws=1)))
    out = tmp_path / "run"
    from sitl.flight import in_process

    real = in_process.fly_compiled

    def flaky(sc, params=None, **kw):
        if params.kind.name == "ACFB":
            raise RuntimeError("injected failure")
        return real(sc, params, **kw)

    monkeypatch.setattr(in_process, "fly_compiled", flaky)
    r = cp.run_campaign(c, out, workers=1, report=False)          # in this process: the patch holds
    assert r["status_counts"] == {"ok": 4, "diverged": 0, "error": 2}
    assert {f["factors"]["controller"] for f in r["failed"]} == {"acfb"}
    monkeypatch.setattr(in_process, "fly_compiled", real)
    with open(out / "results.jsonl", "ab") as f:                    # a crash in mid-write
        f.write(b'{"case_id": "' + r["flown_ids"][0].encode() + b'", "sta')
    r2 = cp.run_campaign(c, out, workers=1, report=False)
    assert r2["dropped_torn_line"]
    assert r2["resumed"] == 4 and r2["flown"] == 2 and r2["status_counts"]["error"] == 0
    assert (out / "results.jsonl").read_bytes().endswith(b"\n")


def test_interrupt_guard_holds_a_signal_handled_inside_a_record_until_it_is_complete():
    # Python runs a signal's handler at a later bytecode boundary: a SIGTERM caught just before a
    # record starts is handled inside it. The guard must finish the record and raise after it.
    steps = []
    with cp.InterruptGuard() as guard:
        handler = signal.getsignal(signal.SIGTERM)
        with pytest.raises(KeyboardInterrupt):
            with guard.critical():
                steps.append("row written")
                handler(signal.SIGTERM, None)       # the late-run handler, inside the record
                steps.append("row counted")
        assert steps == ["row written", "row counted"]
        with pytest.raises(KeyboardInterrupt):      # outside a record it interrupts at once
            handler(signal.SIGINT, None)
    assert signal.getsignal(signal.SIGTERM) is not handler      # the previous handlers are back


def test_interrupted_campaign_resumes_where_it_stopped(tmp_path, env, procs):
    # 384 flights: enough that the interrupt lands mid-campaign, wherever the first rows
    # appear (it lands a few flights after the third row; the 5 s flights, each past the
    # scenario's pulse at 1 s, take seconds in all where 15 s ones took a minute to resume)
    spec = _tiny(tmp_path, duration=5.0, draws=64)
    n = 384
    out = tmp_path / "run"
    p = subprocess.Popen(cli("campaign", str(spec), "--out", str(out), "--workers", "2", "--quiet",
                             "--no-report"), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    procs.append(p)
    log = out / "results.jsonl"
    deadline = time.monotonic() + 400   # first use compiles the kernels (slow on a busy machine)
    while time.monotonic() < deadline and p.poll() is None:
        if log.exists() and log.read_bytes().count(b"\n") >= 3:
            break
        time.sleep(0.02)
    assert p.poll() is None, p.stderr.read().decode()[-2000:]
    p.send_signal(signal.SIGTERM)   # SIGINT is ignored in background jobs of a non-interactive shell
    assert p.wait(timeout=60) == 143, p.stderr.read().decode()[-2000:]   # 128 + SIGTERM, as fly
    assert "interrupted" in p.stderr.read().decode()
    before = log.read_bytes()
    done = [json.loads(x)["case_id"] for x in before.splitlines()]
    assert 3 <= len(done) < n and len(set(done)) == len(done)     # none recorded twice
    mtimes = {cid: (out / "envelopes" / f"{cid}.npz").stat().st_mtime_ns for cid in done}
    r = cp.run_campaign(cp.load_campaign(str(spec)), out, workers=2, report=False)
    assert r["resumed"] == len(done) and r["flown"] == n - len(done)
    assert not set(done) & set(r["flown_ids"])
    assert log.read_bytes().startswith(before)
    assert {cid: (out / "envelopes" / f"{cid}.npz").stat().st_mtime_ns for cid in done} == mtimes
    assert len((out / "results.csv").read_text().splitlines()) == n + 1


def test_bench_flies_the_same_flights_on_one_and_two_workers():
    r = cp.bench(n_flights=6, worker_counts=(1, 2), duration_s=1.0)
    assert r["flights"] == 6 and r["controllers"] == ["acfb", "eso", "pid"]
    assert [x["workers"] for x in r["runs"]] == [1, 2]
    assert all(x["flights"] == 6 and x["flights_per_minute"] > 0 for x in r["runs"])
    assert r["scaling_ratio"] == r["runs"][1]["flights_per_minute"] / r["runs"][0]["flights_per_minute"]


# ----------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("text, message", [
    ("[grid]\nsigns = [1, 1]\n", "signs must be six"),
    ("[grid]\ncontroller = ['eso', 'lqr']\n", "controller must be one of"),
    ("[grid]\nwind_m_s = [1.0]\n", "unknown factor 'wind_m_s'"),
    ("[grid]\nrate_hz = [1000.0, 333.0]\n", "case 1 (rate_hz=333)"),
    ("[grid.param]\nNO_SUCH = [1.0]\n", "no parameter named 'NO_SUCH'"),
    ("[random]\ndraws = 3\n", "no random factor"),
    ("[random]\ndraws = 2\n[random.pulse]\nmoment_Nm = { beta = [1, 2] }\n", "uniform = [lo, hi]"),
    ("[campaign]\nmode = 'cloud'\n", "mode"),
    ("[campaign]\nmode = 'two-process'\n[grid.coef]\nC_L0 = [0.1]\n", "cannot be flown two-process"),
    ("[grid\n", "not valid TOML"),
])
def test_bad_campaign_exits_2_with_a_clear_message(tmp_path, capsys, text, message):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    assert cli_main(["campaign", str(p), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "saucer-sitl campaign: error:" in err and message in err
    assert not (tmp_path / "out" / "results.jsonl").exists()


def test_missing_campaign_names_the_shipped_ones(capsys):
    assert cli_main(["campaign", "no-such-campaign"]) == 2
    err = capsys.readouterr().err
    assert "no shipped campaign" in err and "corners64" in err and "smoke" in err


def test_shipped_corners64_is_the_192_flight_acceptance_campaign(capsys):
    assert cli_main(["campaign", "corners64", "--list", "--json"]) == 0
    cases = json.loads(capsys.readouterr().out)["cases"]
    assert len(cases) == 192
    assert [k["factors"]["controller"] for k in cases[::64]] == ["eso", "acfb", "pid"]
    assert len({tuple(k["factors"]["signs"]) for k in cases}) == 64


# ----------------------------------------------------------------------------- faithful mode

@pytest.mark.e2e
def test_two_process_mode_matches_in_process(tmp_path):
    doc = {"campaign": {"name": "faithful", "envelope_bucket_s": 0.1},
           "grid": {"controller": "eso", "signs": [[1, -1, 1, -1, 1, -1]], "duration_s": 1.0,
                    "pulse": {"start_s": 0.5, "moment_Nm": 15.0}}}
    inproc = cp.from_dict(doc, "<test>")
    faithful = cp.from_dict({**doc, "campaign": {**doc["campaign"], "mode": "two-process"}}, "<test>")
    a = cp.run_campaign(inproc, tmp_path / "a", workers=1, report=False)
    b = cp.run_campaign(faithful, tmp_path / "b", workers=1, report=False)
    assert a["status_counts"]["ok"] == b["status_counts"]["ok"] == 1, b
    ra = json.loads((tmp_path / "a" / "results.jsonl").read_text())
    rb = json.loads((tmp_path / "b" / "results.jsonl").read_text())
    assert rb["mode"] == "two-process" and ra["factors"] == rb["factors"]
    assert json.dumps(ra["metrics"], sort_keys=True) == json.dumps(rb["metrics"], sort_keys=True)
    ea, eb = _envelopes(tmp_path / "a"), _envelopes(tmp_path / "b")
    assert list(ea.values()) == list(eb.values())


@pytest.mark.e2e
def test_a_two_process_case_whose_flight_stopped_early_is_an_error_row_not_a_result(tmp_path, monkeypatch):
    """A child that ends early (killed, crashed) stops the flight (sitl.flight.stopped): the
    histories it left are cut short, so the case is an error row saying why, never ok or
    diverged on part of a flight. The flight here is real; only its end is reported stopped."""
    from sitl.flight import launcher
    from telemetry import rundir

    real = launcher.fly_two_process

    def stopped_early(*a, **k):
        summary, out, _ = real(*a, **k)
        assert not rundir.missing_histories(out)    # the histories are there: read, they would pass
        return ({"interrupted": None, "stopped": "autopilot ended early (killed by SIGKILL)", "completed": False,
                 "diverged": False, "sim_seconds": summary["sim_seconds"]}, out, 1)

    monkeypatch.setattr(launcher, "fly_two_process", stopped_early)
    doc = {"campaign": {"name": "stopped", "envelope_bucket_s": 0.1, "mode": "two-process"},
           "grid": {"controller": "eso", "duration_s": 1.0}}
    res = cp.run_campaign(cp.from_dict(doc, "<test>"), tmp_path / "c", workers=1, report=False)
    row = json.loads((tmp_path / "c" / "results.jsonl").read_text())
    assert res["status_counts"]["error"] == 1 and sum(res["status_counts"].values()) == 1, res
    assert row["status"] == "error" and "autopilot ended early (killed by SIGKILL)" in row["error"], row


@pytest.mark.e2e
def test_a_changed_gain_flies_the_same_in_process_and_over_udp(tmp_path):
    """param.* in two-process mode: the launcher hands the autopilot child exactly the parameters
    resolved in the parent (issue 14), so each gain gives the in-process flight, and the gains
    are not the defaults (the two cases differ)."""
    doc = {"campaign": {"name": "gains", "envelope_bucket_s": 0.1},
           "grid": {"controller": "eso", "signs": [[1, -1, 1, -1, 1, -1]], "duration_s": 1.0,
                    "param": {"BS_K3": [6.0, 11.0]}}}
    inproc = cp.from_dict(doc, "<test>")
    faithful = cp.from_dict({**doc, "campaign": {**doc["campaign"], "mode": "two-process"}}, "<test>")
    a = cp.run_campaign(inproc, tmp_path / "a", workers=1, report=False)
    b = cp.run_campaign(faithful, tmp_path / "b", workers=1, report=False)
    assert a["status_counts"]["ok"] == b["status_counts"]["ok"] == 2, b
    ra = [json.loads(ln) for ln in (tmp_path / "a" / "results.jsonl").read_text().splitlines()]
    rb = [json.loads(ln) for ln in (tmp_path / "b" / "results.jsonl").read_text().splitlines()]
    key = lambda r: r["factors"]["param.BS_K3"]          # noqa: E731
    ra, rb = sorted(ra, key=key), sorted(rb, key=key)
    assert [key(r) for r in ra] == [key(r) for r in rb] == [6.0, 11.0]
    for x, y in zip(ra, rb, strict=True):
        assert json.dumps(x["metrics"], sort_keys=True) == json.dumps(y["metrics"], sort_keys=True)
    assert ra[0]["metrics"] != ra[1]["metrics"]           # the gain flew


@pytest.mark.e2e
def test_a_campaign_flies_from_sensors_in_process_and_over_udp_alike(tmp_path):
    """protocol = "sensors" (issue 13): each case flies the raw-sensor link (HIL_SENSOR +
    HIL_GPS into the INS), the same in process and over UDP, and not the HIL_STATE flight."""
    doc = {"campaign": {"name": "sens", "envelope_bucket_s": 0.1, "protocol": "sensors"},
           "grid": {"controller": "eso", "signs": [[1, -1, 1, -1, 1, -1]], "duration_s": 2.5}}
    rows = {}
    for tag, meta in (("state", {"protocol": "state"}), ("sensors", {}), ("udp", {"mode": "two-process"})):
        c = cp.from_dict({**doc, "campaign": {**doc["campaign"], **meta}}, "<test>")
        res = cp.run_campaign(c, tmp_path / tag, workers=1, report=False)
        assert res["status_counts"]["ok"] == 1, res
        rows[tag] = json.loads((tmp_path / tag / "results.jsonl").read_text())["metrics"]
    assert json.dumps(rows["sensors"], sort_keys=True) == json.dumps(rows["udp"], sort_keys=True)
    assert rows["sensors"]["max_abs_error_m"] != rows["state"]["max_abs_error_m"]
    assert math.isfinite(rows["sensors"]["est_theta_max_abs_error_after_2s_rad"])


def test_the_campaign_protocols_are_the_wire_contracts():
    from sitl.link import hil

    assert cp.spec.PROTOCOLS == tuple(p.value for p in hil.Protocol)
    doc = {"campaign": {"name": "x"}, "grid": {"controller": ["eso", "pid"]}}
    state = [k.case_id for k in cp.expand(cp.from_dict(doc, "<test>"))]
    sensors = [k.case_id for k in cp.expand(cp.from_dict(
        {**doc, "campaign": {"name": "x", "protocol": "sensors"}}, "<test>"))]
    assert not set(state) & set(sensors)       # a resume never takes one for the other
    assert state == [k.case_id for k in cp.expand(cp.from_dict(
        {**doc, "campaign": {"name": "x", "protocol": "state"}}, "<test>"))]
    with pytest.raises(cp.CampaignError, match="protocol: state | sensors"):
        cp.from_dict({"campaign": {"name": "x", "protocol": "raw"}, "grid": {"controller": "eso"}}, "<test>")


def test_the_launcher_hands_the_autopilot_the_resolved_parameters(tmp_path):
    from autopilot.controller import ControllerKind
    from autopilot.ground_station import apply_param_file
    from sitl.flight import launcher

    assert launcher._param_file_args(ControllerParams(kind=ControllerKind.ACFB), tmp_path) == []   # defaults
    changed = ControllerParams().with_parameter("BS_K3", 9.123456789).with_parameter("EMU_W1", 6.5)
    args = launcher._param_file_args(changed, tmp_path)
    assert args == ["--param-file", str(tmp_path / "params.parm")]
    assert apply_param_file(ControllerParams(), (tmp_path / "params.parm").read_text()) == changed


# ----------------------------------------------------------------------------- stopping

# Two-process cases: two of 1 s (finished before the stop: kept), then two of 600 s (both
# workers mid-flight when the signal comes: each flight's autopilot and simulator must end).
STOPPABLE = """
[campaign]
name = "stoppable"
mode = "two-process"
envelope_bucket_s = 0.1

[grid]
duration_s = [1.0, 600.0]
controller = ["eso", "pid"]
"""


@pytest.mark.e2e
@pytest.mark.parametrize("sig,to_group,status", [(signal.SIGTERM, False, 143), (signal.SIGINT, True, 130)])
def test_a_signal_stops_a_two_process_campaign_within_a_second(tmp_path, env, procs, sig, to_group, status):
    # SIGTERM to the runner alone (kill PID); SIGINT to its whole process group, as Ctrl-C in
    # a terminal sends it to the runner and its workers (the flights' children have groups
    # of their own)
    import threading

    import psutil

    spec = tmp_path / "stoppable.toml"
    spec.write_text(STOPPABLE)
    out = tmp_path / "run"
    p = subprocess.Popen(cli("campaign", str(spec), "--out", str(out), "--workers", "2", "--quiet"),
                         env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    procs.append(p)
    lines: list[str] = []
    drain = threading.Thread(target=lambda: lines.extend(p.stderr), daemon=True)
    drain.start()
    try:
        deadline = time.monotonic() + 400   # first use compiles the kernels (slow on a busy machine)
        while time.monotonic() < deadline and p.poll() is None:
            if sum("sim t=   10.0 s" in ln for ln in list(lines)) >= 2:   # both long flights under way
                break
            time.sleep(0.05)
        assert p.poll() is None, "".join(lines)[-3000:]
        family = psutil.Process(p.pid).children(recursive=True)
        flights = [q for q in family if {"sim", "autopilot"} & set(q.cmdline())]
        assert len(flights) == 4, [q.cmdline() for q in family]     # two flights, two processes each
        t0 = time.monotonic()
        if to_group:
            os.killpg(p.pid, sig)
        else:
            p.send_signal(sig)
        for q in flights:       # every flight's children end within the issue's 1 s
            try:
                q.wait(timeout=5)
            except psutil.NoSuchProcess:
                pass
        children_s = time.monotonic() - t0
        rc = p.wait(timeout=30)
        elapsed = time.monotonic() - t0
        drain.join(timeout=5)
        err = "".join(lines)
        assert rc == status, err[-3000:]
        assert children_s < 1.0, (children_s, err[-2000:])
        assert elapsed < 1.5, (elapsed, err[-2000:])           # the runner too, its table written
        left = []
        for q in family:                                         # no orphan, no zombie
            try:
                if q.is_running():
                    left.append(f"{q.pid} {q.status()} {' '.join(q.cmdline()[:6])}")
            except psutil.NoSuchProcess:
                pass
        assert left == []
        rows = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
        assert sorted(r["factors"]["duration_s"] for r in rows) == [1.0, 1.0]   # finished ones kept
        assert {r["status"] for r in rows} == {"ok"}
        assert len((out / "results.csv").read_text().splitlines()) == 3
        assert f"interrupted ({signal.Signals(sig).name})" in err and "stopped mid-flight" in err
    finally:
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
