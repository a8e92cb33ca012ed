"""telemetry.report: figures, summaries and input validation on two short real flights."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
from matplotlib import image as mpimg

from autopilot.controller import ControllerKind, ControllerParams
from sitl import scenario
from sitl.flight.in_process import fly_compiled
from telemetry import report, report_plot, report_runs, rundir

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def run_dirs(tmp_path_factory):
    """Two 10 s flights (ESO and PID) written as run directories."""
    base = tmp_path_factory.mktemp("runs")
    sc = dataclasses.replace(scenario.load(), duration_s=10.0)
    dirs = []
    for kind in (ControllerKind.ESO, ControllerKind.PID):
        params = ControllerParams(kind=kind)
        r = fly_compiled(sc, params)
        d = base / f"run_{kind.name.lower()}"
        rundir.write(d, r.sim, r.ap, r.summary(),
                     {"scenario": rundir.jsonable(sc), "controller": rundir.jsonable(params)})
        dirs.append(d)
    return dirs


@pytest.fixture(scope="module")
def built(run_dirs, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    return out, report.make_report(run_dirs, out)


def test_every_figure_is_a_readable_png(built):
    out, res = built
    assert [p.name for p in res["figures"]] == list(report.FIGURES)
    for p in res["figures"]:
        assert p.parent == out and p.is_file()
        assert p.read_bytes()[:8] == PNG_SIGNATURE
        img = mpimg.imread(p)
        h, w = img.shape[:2]
        assert 400 <= w <= 4000 and 300 <= h <= 4000, (p.name, img.shape)
        assert float(np.std(img[..., :3])) > 0.01, f"{p.name} looks blank"


def test_summaries_name_both_runs(built):
    _, res = built
    md = res["summary_md"].read_text(encoding="utf-8")
    for label in ("eso", "pid"):
        assert f"**{label}**" in md               # run list
    header = next(line for line in md.splitlines() if line.startswith("| Metric"))
    assert "eso" in header and "pid" in header
    data = json.loads(res["summary_json"].read_text(encoding="utf-8"))
    assert [d["label"] for d in data] == ["eso", "pid"]
    assert data[0]["metrics"]["controller"] == "eso"
    assert data[0]["metrics"]["sim_seconds"] == pytest.approx(10.0)
    assert data[0]["checks"]["within_0.2m_after_20s"] is None     # 10 s run: not applicable


def test_custom_labels_and_duplicates(run_dirs, tmp_path):
    res = report.make_report(run_dirs, tmp_path / "a", labels=["proposed", "comparator"])
    md = res["summary_md"].read_text(encoding="utf-8")
    assert "proposed" in md and "comparator" in md
    data = json.loads(res["summary_json"].read_text())
    assert [d["label"] for d in data] == ["proposed", "comparator"]
    # the same run twice still gets two distinct labels (checked without drawing figures)
    labels = [r.label for r in report_runs._runs([run_dirs[0], run_dirs[0]], None)]
    assert len(set(labels)) == 2 and all(lb.startswith("eso") for lb in labels)
    with pytest.raises(ValueError, match="labels"):
        report.make_report(run_dirs, tmp_path / "c", labels=["only-one"])


def test_short_diverged_run_is_reported(run_dirs, tmp_path):
    """A run that stopped after a few steps (as a diverging one does) still gets figures."""
    d = tmp_path / "short"
    shutil.copytree(run_dirs[1], d)
    r = rundir.read(d)
    m = dict(r["metrics"], diverged=True, controller="acfb", sim_seconds=0.005,
             max_abs_error_after_20s_m=float("nan"))
    sim, ap = r["sim"][:5].copy(), r["ap"][:5].copy()
    sim[-1, 1] = np.nan                                 # the blow-up row
    rundir.write(d, sim, ap, m, r["config"])
    res = report.make_report([run_dirs[0], d], tmp_path / "out")
    assert all(p.read_bytes()[:8] == PNG_SIGNATURE for p in res["figures"])
    data = json.loads(res["summary_json"].read_text())
    assert data[1]["metrics"]["diverged"] is True
    assert data[1]["metrics"]["max_abs_error_after_20s_m"] is None   # NaN -> null
    assert "diverged" in res["summary_md"].read_text(encoding="utf-8")


def test_histories_are_parquet_and_an_older_csv_run_reports_the_same(run_dirs, tmp_path):
    """The run directories are Parquet; a run directory of the CSV files written before Parquet
    (as ``saucer-sitl export --csv`` writes them) still reports, with the same summary."""
    assert (run_dirs[0] / rundir.SIM_FILE).is_file() and (run_dirs[0] / rundir.AP_FILE).is_file()
    assert not list(run_dirs[0].glob("*.csv"))
    old = tmp_path / "run_eso"
    old.mkdir()
    rundir.export_csv(run_dirs[0], old)
    for name in ("metrics.json", "config.json"):
        shutil.copy(run_dirs[0] / name, old / name)
    new_runs, old_runs = report_runs._runs([run_dirs[0]], None), report_runs._runs([old], None)
    assert all(np.array_equal(new_runs[0].col(c), old_runs[0].col(c)) for c in ("t_s", "h_m", "h_d_m", "delta1_rad"))
    a = json.loads(report.make_report([run_dirs[0]], tmp_path / "a")["summary_json"].read_text())
    b = json.loads(report.make_report([old], tmp_path / "b")["summary_json"].read_text())
    assert [dict(r, run_dir=None) for r in a] == [dict(r, run_dir=None) for r in b]


def test_plot_decimation_keeps_extremes():
    t = np.linspace(0.0, 100.0, 100_001)
    y = np.sin(t)
    y[12_345] = 50.0
    tt, yy = report_plot.decimate_min_max(t, y, 1000)
    assert yy.size <= 1100 and yy.max() == 50.0 and yy.min() == pytest.approx(-1.0, abs=1e-3)
    assert np.all(np.diff(tt) > 0)


def test_invalid_run_dirs_raise_value_error(run_dirs, tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        report.make_report([tmp_path / "nope"], tmp_path / "out")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="missing"):
        report.make_report([run_dirs[0], empty], tmp_path / "out")
    broken = tmp_path / "broken"
    shutil.copytree(run_dirs[0], broken)
    (broken / "metrics.json").write_text("{not json")
    with pytest.raises(ValueError, match="invalid run directory"):
        report.make_report([broken], tmp_path / "out")
    with pytest.raises(ValueError):
        report.make_report([], tmp_path / "out")


def test_comparison_table_and_figure11_on_two_runs(built):
    out, res = built
    md = res["summary_md"].read_text(encoding="utf-8")
    table = md.split("## Comparison", 1)[1].split("## Figures", 1)[0]
    rows = [ln for ln in table.splitlines() if ln.startswith("| eso") or ln.startswith("| pid")]
    assert len(rows) == 2 and all(" ours | 1000 |" in r for r in rows)
    data = json.loads(res["summary_json"].read_text(encoding="utf-8"))
    c = data[0]["comparison"]
    assert c["max_abs_error_m"] == pytest.approx(data[0]["metrics"]["max_abs_error_m"])
    assert c["pulse_settle_s"] is None          # 10 s flights: no pulse (at 60 s) to settle from
    assert (out / "fig11_error_comparison.png").is_file()


def test_pulse_settling_is_the_time_until_the_error_stays_within_twice_its_pre_pulse_band():
    from telemetry.metrics import pulse_response

    t = np.arange(0.0, 80.0, 0.01)
    e = np.where(t < 60.0, 0.01 * np.sin(t), 0.01 * np.sin(t) + 0.5 * np.exp(-(t - 60.0)))
    r = pulse_response(t, e, np.zeros_like(t), 60.0)
    assert r["before_max_abs_m"] == pytest.approx(0.01, rel=1e-3)
    # |e| <= 2 * 0.01 from t_p + ln(0.5 / (0.02 - 0.01 |sin|)) at the latest: between 3.2 and 3.9 s
    assert 3.2 < r["settle_s"] < 3.95
    assert pulse_response(t, np.where(t < 60, 0.01, 0.001), np.zeros_like(t), 60.0)["settle_s"] == 0.0
    assert np.isnan(pulse_response(t, np.where(t < 60, 0.01, 0.05), np.zeros_like(t), 60.0)["settle_s"])
