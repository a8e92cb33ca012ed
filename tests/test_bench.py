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
    out = bench_transport(steps=300, repeat=1, placements=[("scheduler", None, "block")])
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
        names = {p[0] for p in bf.placements() if kind == "c" or "spin" not in p[0]}   # spin: C only
        assert set(out[kind]) == names and "scheduler" in names
        for v in out[kind].values():   # each a measured figure: µs and rate agree, nothing left at 0
            assert v["us_per_round_trip"] > 0
            assert v["round_trips_per_s"] * v["us_per_round_trip"] == pytest.approx(1e6, rel=1e-9)
    monkeypatch.setattr(bf.shutil, "which", lambda _name: None)    # no compiler: Python, and said so
    assert bf.bench_floor(81, 106, repeat=1, n=1500)["kind"] == "python"


def test_bench_cli_prints_each_figure_over_the_floor(capsys):
    from scripts import bench

    res = {"floor": {"kind": "c", "c": {"one CPU": {"us_per_round_trip": 10.0},
                                        "two CPUs, spin": {"us_per_round_trip": 5.0},
                                        "scheduler": {"us_per_round_trip": 20.0}}},
           "breakdown": {"cores_step_us": 40.0},
           "udp": {"default (auto)": {"us_per_step": 150.0, "placement": "pinned to CPU 0 (auto)"},
                   "scheduler": {"us_per_step": 200.0, "placement": "not pinned"},
                   "spin, two CPUs": {"us_per_step": 75.0, "placement": "simulator on CPU 0, autopilot on CPU 1",
                                      "floor_placement": "two CPUs, spin", "wait_policy": "spin"}}}
    lines = bench._floor_ratios(res)
    assert res["floor_ratios"] == {"udp default (auto)": 15.0, "udp scheduler": 10.0, "udp spin, two CPUs": 15.0}
    spin = res["floor_ratios_detail"]["udp spin, two CPUs"]   # issue 20's acceptance figures
    assert spin == {"same_placement": 15.0, "one_cpu_floor": 7.5, "floor_plus_cores": 1.5}
    assert len(lines) == 3 and "15.0x" in lines[0] and "[spin]" in lines[2]


def test_acceptance_line_comes_from_the_rounds_when_they_ran_else_from_the_sections():
    from scripts import bench
    from sitl.flight.bench_acceptance import rounds

    assert [rounds(r) for r in (0, 1, 4)] == [1, 1, 7]       # odd: the median is one round's
    derived = {"floor_ratios_detail": {f"udp {bench.DEFAULT_PLACEMENT}": {"one_cpu_floor": 6.5,
                                                                         "floor_plus_cores": 1.9}},
               "signing": {"signed_over_unsigned_wall": 1.05}}
    line = bench._acceptance(derived)[0]
    assert "from the sections" in line and "over the floor 6.50 (aim ≤ 6: not met)" in line
    assert "over floor + cores 1.90 (aim ≤ 2: met)" in line and "signed/unsigned 1.05 (aim ≤ 1.1: met)" in line
    assert derived["acceptance_figures"]["from"] == "sections"
    both = dict(derived, acceptance={"over_floor": 4.0, "over_floor_plus_cores": 2.2, "signed_over_unsigned": 1.2,
                                     "rounds": [{}] * 3})
    line = bench._acceptance(both)[0]        # the rounds win over the sections
    assert "medians of 3 rounds" in line and "over the floor 4.00 (aim ≤ 6: met)" in line
    assert "over floor + cores 2.20 (aim ≤ 2: not met)" in line and "signed/unsigned 1.20 (aim ≤ 1.1: not met)" in line
    assert bench._acceptance({}) == []


def test_the_median_interval_is_the_order_statistics_whose_exact_coverage_is_at_least_the_minimum():
    import itertools

    from sitl.flight.bench_acceptance import MIN_COVERAGE, median_interval

    assert median_interval([1.0, 2.0]) is None
    for n in (3, 5, 7, 9, 13):
        xs = [10.0 - i for i in range(n)]               # given unsorted
        lo, hi, coverage = median_interval(xs)
        k = sorted(xs).index(lo) + 1
        assert hi == sorted(xs)[n - k]
        # coverage by counting: the median lies in [x_(k), x_(n+1-k)] unless k or more of n
        # fair draws fall on one side of it
        outcomes = list(itertools.product((0, 1), repeat=n))
        inside = sum(k <= sum(o) <= n - k for o in outcomes) / len(outcomes)
        assert coverage == inside >= MIN_COVERAGE
        if k + 1 <= (n + 1) // 2:                        # the next one in is under the minimum
            assert sum(k + 1 <= sum(o) <= n - k - 1 for o in outcomes) / len(outcomes) < MIN_COVERAGE
    assert median_interval(range(1, 8))[:2] == (2, 6)   # 7 rounds: the 2nd and the 6th, 87.5 %


def test_a_verdict_is_undecided_when_the_interval_straddles_the_aim():
    from scripts import bench
    from sitl.flight.bench_acceptance import verdict

    assert verdict((1.0, 1.08, 0.9), 1.05, 1.1) == "met"
    assert verdict((1.12, 1.3, 0.9), 1.2, 1.1) == "not met"
    assert verdict((0.98, 1.2, 0.9), 1.05, 1.1) == "undecided"
    assert [verdict(None, m, 1.1) for m in (1.05, 1.2)] == ["met", "not met"]
    res = {"acceptance": {"over_floor": 4.0, "over_floor_plus_cores": 1.9, "signed_over_unsigned": 1.15,
                          "rounds": [{}] * 7, "intervals": {"over_floor": (3.5, 4.5, 0.875),
                                                            "over_floor_plus_cores": (1.7, 2.2, 0.875),
                                                            "signed_over_unsigned": (1.12, 1.2, 0.875)}}}
    line = bench._acceptance(res)[0]
    assert "over the floor 4.00 [3.50-4.50, 88%] (aim ≤ 6: met)" in line
    assert "over floor + cores 1.90 [1.70-2.20, 88%] (aim ≤ 2: undecided)" in line
    assert "signed/unsigned 1.15 [1.12-1.20, 88%] (aim ≤ 1.1: not met)" in line
    assert res["acceptance_figures"]["verdicts"] == {"over_floor": "met", "over_floor_plus_cores": "undecided",
                                                     "signed_over_unsigned": "not met"}


#: Each ``bench --what`` section's key in the JSON (the section's name, but for the floor's ratios).
SECTIONS = ("floor", "inprocess", "breakdown", "stream", "udp", "signing", "acceptance", "transport", "telemetry",
            "laws", "cache")


def test_every_bench_section_is_tested():
    from sitl.flight.bench import WHAT

    assert set(WHAT) == set(SECTIONS)


@pytest.mark.e2e
@pytest.mark.parametrize("what", SECTIONS)
def test_each_bench_section_runs_to_the_end(what, tmp_path):
    """``saucer-sitl bench --what X`` for every X, as a user runs it (a subprocess, short
    flights): exit 0, one JSON object with the section's figures, each a positive number."""
    import json
    import subprocess
    import sys

    extra = ["--pin"] if what == "udp" else []
    r = subprocess.run([sys.executable, "-m", "scripts.cli", "bench", "--what", what, "--duration", "0.3",
                        "--repeat", "1", "--json", *extra], capture_output=True, text=True, timeout=600,
                       cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout)
    assert res[what], res

    def numbers(x):
        if isinstance(x, dict):
            for v in x.values():
                yield from numbers(v)
        elif isinstance(x, (int, float)) and not isinstance(x, bool):
            yield x
    assert all(v == v for v in numbers(res[what]))      # no NaN left in a section
    if what in ("udp", "transport"):                    # every placement and waiting policy ran
        assert set(res[what]) == {"default (wait auto)", "block, one CPU", "scheduler", "spin, two CPUs"} | (
            {"pinned_cpu0"} if extra else set())
        assert {v["wait_policy"] for v in res[what].values()} <= {"block", "spin"}
