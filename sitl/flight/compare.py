"""Tables of the flight-core acceptance: the proposed controller against both comparators
on one scenario, the proposed controller on all 64 sign corners of the ±15 % coefficient
uncertainty, and smoothness against the 10 µs-step reference.

Flights use the compiled loop with wire quantisation (bit-identical to the MAVLink byte
path, tested), spread over local processes.
"""

from __future__ import annotations

import itertools
import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor

from autopilot.controller import ControllerKind, ControllerParams
from sitl.aircraft import COEFFICIENTS
from sitl.flight.in_process import fly_compiled, reference_run
from sitl.scenario import Scenario

COLUMNS = ("max_abs_error_m", "max_abs_error_after_20s_m", "rms_error_m", "max_abs_elevator_deg",
           "elevator_total_variation_deg", "peak_abs_q_after_2s_deg_s", "diverged")
SHORT = {"max_abs_error_m": "max|e| m", "max_abs_error_after_20s_m": "max|e|>20s m", "rms_error_m": "rms e m",
         "max_abs_elevator_deg": "max|δ| deg", "elevator_total_variation_deg": "TV(δ) deg",
         "peak_abs_q_after_2s_deg_s": "max|q|>2s deg/s", "diverged": "diverged"}


def _fly(job):
    sc, law, signs = job
    if signs is not None:
        sc = sc.with_signs(signs)
    r = fly_compiled(sc, ControllerParams.for_controller(law))
    m = r.summary()
    m["signs"] = list(signs) if signs is not None else None
    return m


def _pool(jobs, workers):
    workers = workers or os.cpu_count() or 1
    if workers == 1 or len(jobs) == 1:
        return [_fly(j) for j in jobs]
    ctx = mp.get_context("fork") if hasattr(os, "fork") else mp.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as ex:
        return list(ex.map(_fly, jobs, chunksize=max(1, len(jobs) // (4 * workers))))


def controllers(sc: Scenario, workers: int | None = None, extra: tuple[str, ...] = ()) -> list[dict]:
    """The built-in laws, then each law of ``extra`` (``package.module:Name``, compiled), one row each."""
    return _pool([(sc, k.name.lower(), None) for k in ControllerKind] + [(sc, e, None) for e in extra], workers)


def corners(sc: Scenario, law: str = "eso", workers: int | None = None) -> list[dict]:
    jobs = [(sc, law, s) for s in itertools.product((1, -1), repeat=len(COEFFICIENTS))]
    return _pool(jobs, workers)


def _tv_on_grid(r, period_us: int) -> float:
    """Elevator total variation over t ≥ 2 s sampled every ``period_us`` (as the wire run is)."""
    import numpy as np

    from telemetry import history as hc

    every = max(1, int(round(period_us * 1e-6 / (r.sim[1, hc.C_T] - r.sim[0, hc.C_T]))))
    d = r.sim[::every, hc.C_D1]
    t = r.sim[::every, hc.C_T]
    return float(np.degrees(np.sum(np.abs(np.diff(d[t >= 2.0])))))


def smoothness(sc: Scenario) -> dict:
    """The wire run at the scenario rate next to the 10 µs explicit-Euler reference (the
    issue's stand-in for the continuous design; its native-rate TV includes 100 kHz chatter,
    so the TV sampled on the wire run's grid is given too)."""
    wire = fly_compiled(sc).metrics
    ref_run = reference_run(sc)
    ref = ref_run.metrics
    tv_grid = _tv_on_grid(ref_run, sc.period_us)
    return {"wire": wire, "reference_10us": ref, "reference_tv_on_wire_grid_deg": tv_grid,
            "tv_ratio": wire["elevator_total_variation_deg"] / ref["elevator_total_variation_deg"],
            "tv_ratio_on_wire_grid": wire["elevator_total_variation_deg"] / tv_grid,
            "peak_q_ratio": wire["peak_abs_q_after_2s_deg_s"] / ref["peak_abs_q_after_2s_deg_s"]}


def fmt(v) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def table(rows: list[dict], label_key: str) -> str:
    head = [label_key] + [SHORT[c] for c in COLUMNS]
    body = [[fmt(r[label_key])] + [fmt(r[c]) for c in COLUMNS] for r in rows]
    widths = [max(len(x) for x in col) for col in zip(head, *body, strict=True)]
    line = lambda cells: "| " + " | ".join(c.rjust(w) for c, w in zip(cells, widths, strict=True)) + " |"  # noqa: E731
    return "\n".join([line(head), "|" + "|".join("-" * (w + 2) for w in widths) + "|"] + [line(b) for b in body])


def worst(rows: list[dict]) -> dict:
    return max(rows, key=lambda r: (r["diverged"], r["max_abs_error_m"]))
