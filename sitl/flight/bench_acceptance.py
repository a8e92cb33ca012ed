"""Issue 20's acceptance figures measured round by round (``saucer-sitl bench --what acceptance``).

Each round measures, back to back: the C floor (a blocking UDP ping-pong of two processes on
one CPU, :mod:`sitl.flight.bench_floor`), both cores' lockstep step in memory (the simulator's
and the autopilot's ``receive`` on MAVLink frames, as ``bench --what breakdown``'s
``cores_step``), and two lockstep flights of ``fly``'s default through the two real processes,
signed and unsigned (their order alternated), at the waiting policy ``--wait auto`` chose at the
round's start. Each round gives the three ratios (the signed flight over the floor, over the
floor plus the cores, over the unsigned flight); the figures are their medians over
:func:`rounds` rounds.

Why rounds: on this shared machine the same flight runs up to 2x faster or slower from one
launch to the next, and the floor and the cores move with the host too (docs/performance.md:
in one ``bench`` run the floor was 14.4 µs, in the next 20.6). A ratio of two figures measured
minutes apart in separate sections carries both drifts; a ratio of figures measured seconds
apart carries less, and the median of several rounds sheds an outlier round.

Each median comes with a distribution-free interval (:func:`median_interval`, exact coverage
from the binomial) and a verdict against its aim (:func:`verdict`): met, not met, or
undecided when the interval straddles the aim. Why: six runs of the same build in ten minutes
gave signed/unsigned 1.03-1.25 and over floor + cores 1.75-2.17 (round ratios 0.85-1.35),
so a median alone on one side of an aim 5-10 % away says little (docs/performance.md).
"""

from __future__ import annotations

import dataclasses
import json
import math
import statistics
import subprocess
import tempfile
import timeit
from pathlib import Path

#: Round trips of each round's floor (after bench_floor's warm-up).
FLOOR_ROUND_TRIPS = 10_000
#: Lockstep steps of each round's in-memory timing of the cores (median of CORE_REPEATS).
CORE_STEPS = 2000
CORE_REPEATS = 3
#: The ratios each round gives, aim for each (issue 20): ``bench``'s acceptance line.
RATIOS = {"over_floor_plus_cores": 2.0, "over_floor": 6.0, "signed_over_unsigned": 1.1}


#: The least coverage of :func:`median_interval` (an order-statistic interval's is exact).
MIN_COVERAGE = 0.75


def median_interval(values) -> tuple[float, float, float] | None:
    """A distribution-free confidence interval for the median of the population ``values``
    were drawn from: (x_(k), x_(n+1-k), coverage) of the sorted values, with the largest k
    whose coverage 1 - 2 P(Binomial(n, 1/2) < k) is at least :data:`MIN_COVERAGE` (7 rounds:
    the 2nd and 6th, 87.5 %). None for fewer than 3 values. No assumption on the spread's
    shape: a flight here is up to 2x slower from one launch to the next, one-sidedly."""
    xs = sorted(values)
    n = len(xs)
    best = None
    for k in range(1, (n + 1) // 2 + 1):
        below = sum(math.comb(n, i) for i in range(k)) / 2 ** n     # P(B < k)
        coverage = 1.0 - 2.0 * below
        if coverage < MIN_COVERAGE:
            break
        best = (xs[k - 1], xs[n - k], coverage)
    return best


def verdict(interval: tuple[float, float, float] | None, median: float, aim: float) -> str:
    """The verdict on a median against ``aim``: "met" (its interval at or under the aim), "not
    met" (over it) or "undecided" (straddling it: this run cannot tell); without an interval,
    the median's own side."""
    lo, hi = (median, median) if interval is None else interval[:2]
    return "met" if hi <= aim else ("not met" if lo > aim else "undecided")


def rounds(repeat: int) -> int:
    """Rounds for ``--repeat``: 2 × repeat − 1 (an odd count: the median is a round's; one
    for ``--repeat 1``, as every section runs once then); also the signed/unsigned pairs of
    ``bench --what signing``."""
    return 2 * max(repeat, 1) - 1


def _floor_us(exe: Path | None, sizes: tuple[int, int]) -> float:
    """µs per round trip of the blocking one-CPU ping-pong (C; Python without a compiler)."""
    from sitl.flight.bench_floor import WARM, _python_pingpong, placements

    _, ca, cb = placements()[0]            # "one CPU"
    n = FLOOR_ROUND_TRIPS + WARM
    if exe is None:
        w = _python_pingpong(n, *sizes, ca, cb)
    else:
        r = subprocess.run([str(exe), str(n), str(sizes[0]), str(sizes[1]), str(ca), str(cb), "0"],
                           capture_output=True, text=True, timeout=120)
        if r.returncode != 0:
            raise RuntimeError(f"C floor failed: {r.stderr[-300:]}")
        w = float(r.stdout.strip())
    return w / FLOOR_ROUND_TRIPS * 1e6


def bench_acceptance(sc, repeat: int) -> dict:
    """The rounds (module docstring) and the medians of their ratios: ``over_floor`` (aim ≤ 6),
    ``over_floor_plus_cores`` (aim ≤ 2), ``signed_over_unsigned`` (aim ≤ 1.1)."""
    from autopilot.controller import ControllerParams
    from autopilot.core import AutopilotCore
    from sitl.flight.bench import _wire_frames
    from sitl.flight.bench_floor import compile_floor
    from sitl.flight.launcher import fly_two_process
    from sitl.flight.wait_probe import resolve_wait
    from sitl.link.framing import SIGNATURE_LEN
    from sitl.link.serial_link import hil_step_bytes
    from sitl.simulator import SimulatorCore

    state, reply = _wire_frames()
    sizes = (len(state) + SIGNATURE_LEN, len(reply) + SIGNATURE_LEN)   # signed, as fly sends them
    probe_sizes = hil_step_bytes(True)
    n_rounds = rounds(repeat)
    long = dataclasses.replace(sc, duration_s=(n_rounds * (CORE_REPEATS + 1) * CORE_STEPS + 400) * sc.period_us * 1e-6)
    sim, ap = SimulatorCore(long), AutopilotCore(ControllerParams(), long)
    for _ in range(200):
        sim.receive(ap.receive(sim.state_frame()))

    def cores_us() -> float:
        runs = timeit.repeat(lambda: sim.receive(ap.receive(sim.state_frame())), number=CORE_STEPS,
                             repeat=CORE_REPEATS)
        return statistics.median(runs) / CORE_STEPS * 1e6

    def flight_us(signed: bool, policy: str) -> float:
        with tempfile.TemporaryDirectory() as d:
            summary, _, status = fly_two_process(sc, ControllerParams(), None, d, hil_signing=signed, wait=policy)
            ap_rep = json.loads((Path(d) / "autopilot_report.json").read_text())
        if status != 0 or ap_rep["hil_link"]["signed"] != signed:
            raise RuntimeError(f"two-process run failed ({'signed' if signed else 'unsigned'})")
        return summary["wall_seconds"] / sc.steps * 1e6

    out_rounds = []
    with tempfile.TemporaryDirectory() as d:
        exe = compile_floor(Path(d))
        for i in range(n_rounds):
            floor = _floor_us(exe, sizes)
            cores = cores_us()
            plan = resolve_wait("auto", "auto", False, (probe_sizes["state"], probe_sizes["controls"]))
            policy = plan.policy.value
            flights = {}
            for signed in ((True, False) if i % 2 == 0 else (False, True)):
                flights[signed] = flight_us(signed, policy)
            out_rounds.append({
                "floor_us": floor, "cores_us": cores, "wait_policy": policy,
                "probe_us": None if plan.probe is None else {k: plan.probe[k] for k in ("block_us", "spin_us")},
                "signed_us_per_step": flights[True], "unsigned_us_per_step": flights[False],
                "over_floor": flights[True] / floor, "over_floor_plus_cores": flights[True] / (floor + cores),
                "signed_over_unsigned": flights[True] / flights[False],
            })
    keys = ("over_floor", "over_floor_plus_cores", "signed_over_unsigned", "floor_us", "cores_us",
            "signed_us_per_step", "unsigned_us_per_step")
    out: dict = {k: statistics.median(r[k] for r in out_rounds) for k in keys}
    out["intervals"] = {k: median_interval([r[k] for r in out_rounds]) for k in RATIOS}
    out["floor_kind"] = "c" if exe is not None else "python"
    out["rounds"] = out_rounds
    return out


__all__ = ["CORE_REPEATS", "CORE_STEPS", "FLOOR_ROUND_TRIPS", "MIN_COVERAGE", "RATIOS", "bench_acceptance",
           "median_interval", "rounds", "verdict"]
