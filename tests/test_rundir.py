"""telemetry.rundir: Parquet histories read back bit for bit, units in the schema, the CSV of
``saucer-sitl export --csv`` equal to the writer run directories used before, and older CSV
run directories still read."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from autopilot import signals as sig
from scripts import cli
from telemetry import history as hc
from telemetry import rundir


def _bits(rows: int, cols: int, seed: int) -> np.ndarray:
    """Every float64 bit pattern is fair: NaNs with payloads, ±inf, ±0.0, subnormals."""
    rng = np.random.default_rng(seed)
    a = rng.integers(0, 2**64, size=(rows, cols), dtype=np.uint64, endpoint=False).view(np.float64)
    a[0, :4] = (-0.0, np.inf, -np.inf, 5e-324)
    return a


def _old_csv(columns, data) -> str:
    """The run-directory CSV as written before Parquet (header, then repr of each value)."""
    return "".join([",".join(columns) + "\n"] + [",".join(repr(float(v)) for v in row) + "\n" for row in data])


@pytest.fixture
def run(tmp_path):
    sim, ap = _bits(257, hc.N_SIM, 1), _bits(250, sig.N_OUT, 2)
    t = np.arange(250, dtype=np.int64) * 1000 + 7
    d = rundir.write(tmp_path / "run", sim, ap, {"diverged": False}, {"label": "x"}, ap_time_us=t)
    return d, sim, ap, t


def test_round_trip_is_bit_exact(run):
    d, sim, ap, t = run
    assert sorted(p.name for p in d.iterdir()) == ["autopilot.parquet", "config.json", "metrics.json",
                                                   "sim.parquet"]       # no temporary file left
    r = rundir.read(d)
    assert r["sim_columns"] == list(hc.SIM_COLUMNS) and r["ap_columns"] == list(sig.NAMES)
    for got, want in ((r["sim"], sim), (r["ap"], ap)):
        assert got.dtype == np.float64 and got.shape == want.shape
        assert np.array_equal(got.view(np.uint64), want.view(np.uint64))    # every bit, NaN payloads too
    assert r["ap_time_us"].dtype == np.int64 and r["ap_time_us"].tolist() == t.tolist()
    assert rundir.read_ap_time(d).tolist() == t.tolist()
    assert r["metrics"] == {"diverged": False} and r["config"] == {"label": "x"}


def test_without_times_and_empty_histories(tmp_path):
    d = rundir.write(tmp_path, np.zeros((0, hc.N_SIM)), np.zeros((0, sig.N_OUT)), {}, {})
    r = rundir.read(d)
    assert r["sim"].shape == (0, hc.N_SIM) and r["ap"].shape == (0, sig.N_OUT)
    assert r["ap_time_us"] is None and rundir.read_ap_time(d) is None
    with pytest.raises(ValueError, match="columns"):
        rundir.write_sim(tmp_path, np.zeros((3, hc.N_SIM - 1)))


def test_units_are_in_the_schema_field_metadata(run):
    d = run[0]
    for name, table, history in ((rundir.SIM_FILE, hc.SIM_TABLE, b"sim"), (rundir.AP_FILE, sig.COLUMNS, b"autopilot")):
        schema = pq.read_schema(d / name)
        assert schema.metadata[b"history"] == history
        float_fields = [f for f in schema if f.name != rundir.AP_TIME]
        assert [(f.name, f.metadata[b"unit"].decode()) for f in float_fields] == list(table)
        assert all(str(f.type) == "double" and not f.nullable for f in float_fields)
    t = pq.read_schema(d / rundir.AP_FILE).field(rundir.AP_TIME)
    assert str(t.type) == "int64" and t.metadata == {b"unit": b"us"}
    # spot checks of the tables themselves
    assert hc.SIM_UNITS["q_rad_s"] == "rad/s" and sig.UNITS["x_q_r_rad_s2"] == "rad/s^2"
    assert sig.UNITS["fault"] == sig.UNITS["throttle"] == "1" and hc.SIM_UNITS["t_s"] == "s"


def test_a_killed_child_step_keeps_the_rows_with_a_time(tmp_path):
    ap = _bits(5, sig.N_OUT, 3)
    rundir.write_autopilot(tmp_path, ap, [0, 1000, 2000, 3000])     # one row, no time yet
    cols, got, t = rundir.read_autopilot(tmp_path)
    assert np.array_equal(got.view(np.uint64), ap[:4].view(np.uint64)) and t.tolist() == [0, 1000, 2000, 3000]


def test_export_csv_equals_the_old_writer(run, tmp_path):
    d, sim, ap, t = run
    files = rundir.export_csv(d, tmp_path / "csv")
    assert [f.name for f in files] == ["sim.csv", "autopilot.csv", "autopilot_time.csv"]
    assert (tmp_path / "csv" / "sim.csv").read_text() == _old_csv(hc.SIM_COLUMNS, sim)
    assert (tmp_path / "csv" / "autopilot.csv").read_text() == _old_csv(sig.NAMES, ap)
    assert (tmp_path / "csv" / "autopilot_time.csv").read_text() == "time_usec\n" + "".join(f"{v}\n" for v in t)
    # a literal line of the format: repr precision, signed zero, non-finite values
    rundir.write_csv(tmp_path / "x.csv", ("a", "b", "c", "d", "e"), np.array([[0.1, -0.0, np.nan, -np.inf, 1e-310]]))
    assert (tmp_path / "x.csv").read_text() == "a,b,c,d,e\n0.1,-0.0,nan,-inf,1e-310\n"


def test_export_cli_writes_into_the_run_directory_and_refuses_bad_input(run, tmp_path, capsys):
    d, sim, ap, _ = run
    assert cli.main(["export", str(d), "--csv", "--json"]) == cli.EXIT_OK
    out = json.loads(capsys.readouterr().out)
    assert out["files"] == [str(d / n) for n in ("sim.csv", "autopilot.csv", "autopilot_time.csv")]
    assert (d / "sim.csv").read_text() == _old_csv(hc.SIM_COLUMNS, sim)
    assert cli.main(["export", str(tmp_path / "nope"), "--csv"]) == cli.EXIT_USAGE
    (tmp_path / "empty").mkdir()
    assert cli.main(["export", str(tmp_path / "empty"), "--csv"]) == cli.EXIT_USAGE
    assert "missing sim.parquet (or sim.csv)" in capsys.readouterr().err
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "sim.parquet").write_bytes(b"PAR1 cut short")
    (tmp_path / "broken" / "autopilot.parquet").write_bytes(b"")
    assert cli.main(["export", str(tmp_path / "broken"), "--csv"]) == cli.EXIT_USAGE
    with pytest.raises(SystemExit) as e:                # a format must be named
        cli.main(["export", str(d)])
    assert e.value.code == 2


def test_an_older_csv_run_directory_still_reads(run, tmp_path):
    d, sim, ap, t = run
    old = tmp_path / "old"
    rundir.export_csv(d, old)
    for name in ("metrics.json", "config.json"):
        (old / name).write_bytes((d / name).read_bytes())
    r = rundir.read(old)
    assert r["sim_columns"] == list(hc.SIM_COLUMNS) and r["ap_columns"] == list(sig.NAMES)
    for got, want in ((r["sim"], sim), (r["ap"], ap)):   # CSV keeps every bit but a NaN's payload
        keep = ~np.isnan(want)
        assert np.array_equal(got[keep].view(np.uint64), want[keep].view(np.uint64))
        assert np.array_equal(np.isnan(got), ~keep)
    assert r["ap_time_us"].tolist() == t.tolist()
    assert rundir.read_ap_time(old).tolist() == t.tolist() and rundir.missing_histories(old) == []
