"""One case flown in a worker: its flight (in process or two processes), metrics, envelope."""

from __future__ import annotations

import functools
import os
import shutil
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sitl.aircraft import R2D
from sitl.campaign.expansion import build_case, case_document, is_px4, px4_params
from sitl.campaign.spec import Case, Histories, Mode, Status
from sitl.numba_cache import source_digest

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


@dataclass(frozen=True)
class CaseSpec:
    """Everything a worker needs to fly one case (picklable, small)."""

    case: Case
    scenario_doc: dict
    mode: str
    bucket_s: float
    histories: str
    history_dir: str | None     # the worker writes kept histories here; None: it returns them
    protocol: str = "state"     # sitl.link.hil.Protocol value
    px4_dir: str | None = None  # autopilot = "px4": the PX4 SITL directory (None: the default)


_FLIGHT_CODE = ("sitl", "sitl/link", "autopilot", "autopilot/process", "sitl/flight/in_process.py",
                "sitl/flight/launcher.py", "telemetry/metrics.py", "sitl/history.py", "sitl/flight/px4_flight.py",
                "sitl/px4")


@functools.cache
def code_digest() -> str:
    """SHA-1 (12 hex) of the flight code this process runs: recorded with every result."""
    return source_digest(_FLIGHT_CODE)[:12]


def envelope(sim: np.ndarray, ap: np.ndarray, bucket_s: float) -> dict[str, np.ndarray]:
    """Per time bucket [k·bucket_s, (k+1)·bucket_s): min/max of h − h_d [m] and δ1 [deg]."""
    from autopilot import signals as sig
    from telemetry import history as hc

    n = min(len(sim), len(ap))
    t = sim[:n, hc.C_T]
    e = sim[:n, hc.C_H] - ap[:n, sig.H_D]
    d1 = sim[:n, hc.C_D1] * R2D
    b = np.floor(t / bucket_s + 1e-9).astype(np.int64) if n else np.zeros(0, np.int64)
    size = int(b[-1]) + 1 if n else 0
    out = {k: np.full(size, np.nan) for k in ("e_min_m", "e_max_m", "d1_min_deg", "d1_max_deg")}
    if n:
        starts = np.flatnonzero(np.r_[True, b[1:] != b[:-1]])
        idx = b[starts]
        out["e_min_m"][idx] = np.minimum.reduceat(e, starts)
        out["e_max_m"][idx] = np.maximum.reduceat(e, starts)
        out["d1_min_deg"][idx] = np.minimum.reduceat(d1, starts)
        out["d1_max_deg"][idx] = np.maximum.reduceat(d1, starts)
    out["bucket_s"] = np.array(bucket_s)
    return out


def _scenario_text(spec: CaseSpec) -> str:
    """The case's scenario as a TOML file's text (what the child processes load)."""
    import tomli_w

    doc = case_document(spec.scenario_doc, spec.case.factors)
    text = tomli_w.dumps(doc)
    if tomllib.loads(text) != doc:      # the child processes must load exactly this scenario
        raise RuntimeError("case scenario does not round-trip through TOML")
    return text


def _fly_px4(spec: CaseSpec, sc) -> tuple[np.ndarray, np.ndarray, bool, dict]:
    """A PX4 case (:func:`sitl.flight.px4_flight.fly_px4`): its own PX4 instance (the first free
    one, claimed with a lock: two workers never take the same), its own run directory in a
    temporary directory (PX4's working directory and ULog go with it), the campaign's stop event
    watched (PX4 stopped first). Returns the histories, diverged, and PX4's facts for the row."""
    from sitl.campaign import executors
    from sitl.flight import px4_flight
    from telemetry import rundir

    with tempfile.TemporaryDirectory(prefix=f"saucer-case-{spec.case.case_id}-") as tmp:
        path = Path(tmp) / "scenario.toml"
        path.write_text(_scenario_text(spec))
        summary, out, status = px4_flight.fly_px4(sc, str(path), str(Path(tmp) / "run"), px4_dir=spec.px4_dir,
                                                  px4_params=px4_params(spec.case.factors) or None,
                                                  stop_grace_s=0.0, stop_event=executors.worker_stop_event(),
                                                  reraise=True)
        px = summary.get("px4", {})
        if "stopped" in summary or rundir.missing_histories(out):   # PX4 or the simulator failed (an error row)
            raise RuntimeError(f"PX4 flight failed (exit {status}): {summary.get('stopped')}")
        _, sim = rundir.read_sim(out)
        _, ap, _ = rundir.read_autopilot(out)
    ekf = px.get("ekf2") or {}
    facts = {"px4_armed_after_s": px.get("armed_after_s"), "px4_aligned_after_s": px.get("aligned_after_s"),
             "px4_mode": px.get("mode"), "px4_instance": px.get("instance"), "px4_stopped_by": px.get("px4_stopped_by"),
             "px4_exit_status": status, "px4_alive_unix": px.get("alive_unix"),
             "ekf2_altitude_about_mean_rms_m": (ekf.get("altitude_about_mean_m") or {}).get("rms"),
             "ekf2_pitch_max_abs_deg": (ekf.get("pitch_deg") or {}).get("max_abs")}
    return sim, ap, bool(summary["diverged"]), facts


def _fly_two_process(spec: CaseSpec, sc, params):
    from sitl.campaign import executors
    from sitl.flight import launcher
    from telemetry import rundir

    text = _scenario_text(spec)
    with tempfile.TemporaryDirectory(prefix=f"saucer-case-{spec.case.case_id}-") as tmp:
        path = Path(tmp) / "scenario.toml"
        path.write_text(text)
        # not pinned: cases run in parallel, and each would pick the same "idlest" CPU. A
        # stopped case is flown again on resume and its run directory is this temporary one:
        # its children have nothing to write, so a stop kills them at once (measured: two
        # flights writing 10 s of histories each at once took the launchers 0.7 s of the 1 s)
        summary, out, _ = launcher.fly_two_process(sc, params, str(path), str(Path(tmp) / "run"),
                                                   pin_cpu=None, stop_grace_s=0.0,
                                                   child_args=(["--protocol", spec.protocol]
                                                               if spec.protocol != "state" else None),
                                                   stop_event=executors.worker_stop_event())
        if "stopped" in summary:           # a child ended early: an error row, not a divergence
            raise RuntimeError(f"two-process flight stopped: {summary['stopped']}")
        _, sim = rundir.read_sim(out)
        _, ap, _ = rundir.read_autopilot(out)
    return sim, ap, bool(summary["diverged"])


def fly_case(spec: CaseSpec) -> dict:
    """Fly one case (in a worker). Never raises for the case's own failures: they are rows."""
    from telemetry import metrics as tm

    t0, c0 = time.perf_counter(), time.process_time()
    res: dict = {"case_id": spec.case.case_id, "index": spec.case.index, "metrics": {}, "envelope": None,
                 "error": None, "histories": None, "code_digest": code_digest()}
    sim = ap = None
    extra: dict = {}
    metrics = None      # the compiled path's, computed once by fly_compiled on the same arrays
    parts: dict = {}    # where the worker's time went [s]: res["timing"], summed by the runner
    try:
        sc, params = build_case(spec.scenario_doc, spec.case.factors, f"<case {spec.case.case_id}>")
        if is_px4(spec.case.factors):
            sim, ap, div, extra = _fly_px4(spec, sc)
        elif spec.mode == Mode.TWO_PROCESS.value:
            sim, ap, div = _fly_two_process(spec, sc, params)
        elif spec.protocol != "state":     # from sensors: the cores' byte path (no compiled loop)
            from sitl.flight.in_process import fly

            r = fly(sc, params, protocol=spec.protocol)
            sim, ap, div = r.sim, r.ap, bool(r.metrics["diverged"])
        else:
            from sitl.flight.in_process import fly_compiled

            r = fly_compiled(sc, params)
            sim, ap, div = r.sim, r.ap, bool(r.metrics["diverged"])
            metrics = dict(r.metrics)       # the loop's two histories have one length: no cut below
            parts["loop_cpu_s"], parts["loop_wall_s"] = r.cpu_seconds, r.wall_seconds
        c1 = time.process_time()
        parts["fly_cpu_s"] = c1 - c0
        n = min(len(sim), len(ap))
        sim, ap = sim[:n], ap[:n]
        if metrics is None:
            metrics = tm.compute(sim, ap, div, sc.duration_s, sc.disturbances.pulse_start_s)
        res["metrics"] = metrics
        res["metrics"].update(tm.pulse_metrics(sim, ap, sc.disturbances.pulse_start_s))
        res["metrics"].update(extra)
        c2 = time.process_time()
        res["envelope"] = envelope(sim, ap, spec.bucket_s)
        parts["metrics_cpu_s"], parts["envelope_cpu_s"] = c2 - c1, time.process_time() - c2
        res["status"] = Status.DIVERGED.value if div else Status.OK.value
    except Exception as exc:  # noqa: BLE001 - a failing case is a result of the campaign, not its end
        tb = traceback.format_exception(type(exc), exc, exc.__traceback__)
        res["status"] = Status.ERROR.value
        res["error"] = f"{type(exc).__name__}: {exc} | {''.join(tb[-3:]).strip()[-600:]}"
    keep = spec.histories == Histories.ALL.value or (spec.histories == Histories.FAILED.value
                                                     and res["status"] != Status.OK.value)
    if keep and sim is not None:
        if spec.history_dir:
            write_history(Path(spec.history_dir), spec.case, sim, ap, res["metrics"])
            res["history_written"] = True
        else:
            res["histories"] = (sim, ap)
    res["wall_seconds"] = time.perf_counter() - t0
    parts["cpu_s"] = time.process_time() - c0
    res["timing"] = parts
    return res


def write_history(hist_dir: Path, case: Case, sim, ap, metrics: dict) -> Path:
    """histories/<id>/ as a run directory (telemetry.rundir), renamed into place when complete."""
    from telemetry import rundir

    final = hist_dir / case.case_id
    part = hist_dir / f"{case.case_id}.partial-{os.getpid()}"
    rundir.write(part, sim, ap, metrics, {"case": {"index": case.index, "case_id": case.case_id,
                                                   "factors": case.factors}})
    if final.exists():
        shutil.rmtree(final)
    os.replace(part, final)
    return final
