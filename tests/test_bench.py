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
