"""The benchmark's transport ping-pong runs the real process shells around stand-in cores.

Its stand-in simulator core had drifted from the shell's interface (``suite``, ``frames``,
``protocol``), so ``saucer-sitl bench --what transport`` ended in a traceback and no test ran
it: this one does (a few hundred round trips; speed is not asserted, only that it ran).
"""

from __future__ import annotations

import pytest

from sitl.flight.bench import bench_transport


@pytest.mark.e2e
def test_transport_pingpong_runs_through_both_real_shells():
    out = bench_transport(steps=300, repeat=1, placements=[("scheduler", None)])
    r = out["scheduler"]
    assert r["round_trips_per_s"] > 0
    assert r["us_per_round_trip"] > 0


def test_floor_is_a_real_two_process_ping_pong_in_c_and_in_python(monkeypatch):
    import shutil

    from sitl.flight import bench_floor as bf

    out = bf.bench_floor(81, 106, repeat=1, n=3000, python_too=True)
    kinds = ["c", "python"] if shutil.which("cc") or shutil.which("gcc") else ["python"]
    assert out["kind"] == kinds[0] and out["round_trips"] == 2000 and out["frame_bytes"] == [81, 106]
    for kind in kinds:
        names = {p[0] for p in bf.placements()}
        assert set(out[kind]) == names and "scheduler" in names
        for v in out[kind].values():   # each a measured figure: µs and rate agree, nothing left at 0
            assert v["us_per_round_trip"] > 0
            assert v["round_trips_per_s"] * v["us_per_round_trip"] == pytest.approx(1e6, rel=1e-9)
    monkeypatch.setattr(bf.shutil, "which", lambda _name: None)    # no compiler: Python, and said so
    assert bf.bench_floor(81, 106, repeat=1, n=1500)["kind"] == "python"


def test_bench_cli_prints_each_figure_over_the_floor(capsys):
    from scripts import bench

    res = {"floor": {"kind": "c", "c": {"one CPU": {"us_per_round_trip": 10.0},
                                        "scheduler": {"us_per_round_trip": 20.0}}},
           "udp": {"default (auto)": {"us_per_step": 150.0, "placement": "pinned to CPU 0 (auto)"},
                   "scheduler": {"us_per_step": 200.0, "placement": "not pinned"}}}
    lines = bench._floor_ratios(res)
    assert res["floor_ratios"] == {"udp default (auto)": 15.0, "udp scheduler": 10.0}
    assert len(lines) == 2 and "15.0x" in lines[0]
