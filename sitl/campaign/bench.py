"""Campaign throughput: flights per minute in process with 1 and 2 workers, in one run."""

from __future__ import annotations

import dataclasses
import os
import tempfile

from sitl.campaign.executors import _warm_up
from sitl.campaign.expansion import plan
from sitl.campaign.runner import _cpu_seconds, run_campaign
from sitl.campaign.spec import load_campaign


def bench(n_flights: int = 12, worker_counts=(1, 2), duration_s: float | None = None, repeat: int = 1) -> dict:
    """Campaign throughput (flights/min, in-process) with each worker count, in one run.

    Flies ``n_flights`` cases spread evenly over the corners64 campaign (so all three
    controllers) through the real runner (pool, envelopes, resume log) into a temporary
    directory, for each worker count in turn, ``repeat`` times interleaved; the figure per
    worker count is the median. The machine is shared: compare within one run only.
    """
    import statistics

    c = load_campaign("corners64")
    if duration_s is not None:
        c = dataclasses.replace(c, grid=c.grid + (("duration_s", (float(duration_s),)),))
    cases = plan(c)
    step = max(1, len(cases) // n_flights)
    chosen = cases[::step][:n_flights]
    _warm_up()
    walls: dict[int, list[float]] = {w: [] for w in worker_counts}
    cpus: dict[int, list[float]] = {w: [] for w in worker_counts}
    load0 = os.getloadavg() if hasattr(os, "getloadavg") else None
    for _ in range(repeat):
        for w in worker_counts:
            cpu0 = _cpu_seconds()
            with tempfile.TemporaryDirectory(prefix="saucer-bench-") as tmp:
                r = run_campaign(c, tmp, workers=w, report=False, cases=chosen)
            assert r["flown"] == len(chosen)
            walls[w].append(r["flying_wall_seconds"])
            cpus[w].append(_cpu_seconds() - cpu0)     # pool workers are reaped by now
    runs = []
    for w in worker_counts:
        wall = statistics.median(walls[w])
        runs.append({"workers": w, "flights": len(chosen), "wall_seconds": wall, "all_wall_seconds": walls[w],
                     "flights_per_minute": len(chosen) / wall * 60,
                     # CPU seconds used per wall second: ~w on an idle machine, less when shared
                     "cores_used": statistics.median(cpus[w]) / wall})
    base = runs[0]["flights_per_minute"]
    for x in runs:
        x["speedup"] = x["flights_per_minute"] / base
    sc_dur = duration_s if duration_s is not None else c.scenario_doc.get("scenario", {}).get("duration_s", 100.0)
    return {"flights": len(chosen), "duration_s": float(sc_dur), "cpu_count": os.cpu_count(), "repeat": repeat,
            "load_average_before": load0,
            "controllers": sorted({k.factors.get("controller", "eso") for k in chosen}),
            "runs": runs, "scaling_ratio": runs[-1]["flights_per_minute"] / base}
