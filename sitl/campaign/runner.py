"""Run a campaign: fly its unfinished cases on an executor, record each, write table and report."""

from __future__ import annotations

import math
import os
import signal
import time
from pathlib import Path

from sitl.campaign.case import CaseSpec, code_digest, fly_case, write_history
from sitl.campaign.executors import DaskExecutor, PoolExecutor, SerialExecutor
from sitl.campaign.expansion import is_px4, plan
from sitl.campaign.interrupt import InterruptGuard
from sitl.campaign.spec import Campaign, CampaignError, Case, Histories, Status
from sitl.campaign.store import Store
from telemetry.progress import Progress, bar


class CampaignProgress(Progress):
    """The campaign's line on the package's progress bar: cases done of total (and resumed),
    flights per minute, ETA, failures. Redrawn on a terminal at every case; off one (CI logs)
    a line at the start, every twentieth of the cases to fly, and the last one at close."""

    WIDTH = 30

    def __init__(self, name: str, total: int, resumed: int, stream=None) -> None:
        super().__init__(total, stream, label=f"campaign {name}:", tty_interval_s=0.0,
                         line_interval_s=math.inf, clock=time.monotonic)
        self.total, self.done, self.resumed, self.failed = total, resumed, resumed, 0
        self._every = max(1, (total - resumed) // 20)
        self.update(resumed, force=True)

    def case_done(self, status: str) -> None:
        """One more case recorded, with its :class:`Status` value."""
        self.done += 1
        self.failed += status != Status.OK.value
        flown = self.done - self.resumed
        self.update(self.done, force=flown % self._every == 0 and self.done < self.total)   # close() draws the last

    def line(self) -> str:
        flown = self.done - self.resumed
        dt = self.clock() - self.t0
        rate = flown / dt * 60 if dt > 0 and flown else 0.0     # flights/min
        eta = (self.total - self.done) / (rate / 60) if rate else float("nan")
        fill = int(self.WIDTH * self.done / self.total) if self.total else self.WIDTH
        return (f"{self.label} {bar(0.0, self.WIDTH, fill)} {self.done}/{self.total}"
                + (f" ({self.resumed} resumed)" if self.resumed else "")
                + f"  {rate:.1f} flights/min  ETA {eta:.0f} s" * bool(rate) + f"  failed {self.failed}")


def _cpu_seconds() -> float:
    """CPU time of this process and its reaped children (user + system) [s]; NaN off POSIX."""
    try:
        import resource
    except ImportError:  # pragma: no cover - not POSIX
        return float("nan")
    return sum(u.ru_utime + u.ru_stime for u in (resource.getrusage(resource.RUSAGE_SELF),
                                                  resource.getrusage(resource.RUSAGE_CHILDREN)))


def default_out(c: Campaign) -> Path:
    return Path(f"campaign-{c.name}")


def _autopilots(cases: list[Case]) -> list[str]:
    """Who flies the cases, in order of first appearance ("ours", "px4")."""
    return list(dict.fromkeys("px4" if is_px4(k.factors) else "ours" for k in cases))


def _manifest(c: Campaign, cases: list[Case], px4_dir: str | None = None) -> dict:
    return {"name": c.name, "autopilots": _autopilots(cases), "px4_dir": px4_dir, "description": c.description,
            "source": c.source,
            "scenario_source": c.scenario_source, "seed": c.seed, "mode": c.mode.value,
            "protocol": c.protocol, "histories": c.histories.value, "envelope_bucket_s": c.bucket_s, "draws": c.draws,
            "grid": [[n, list(v)] for n, v in c.grid],
            "random": [[n, d.kind, list(d.args)] for n, d in c.random],
            "scenario": c.scenario_doc,
            "cases": [{"index": k.index, "case_id": k.case_id, "factors": k.factors} for k in cases]}


def _pulse(doc: dict, cases: list[Case]):
    """(start, duration) [s] of the pitch-moment pulse when every case has the same one."""
    p = doc.get("disturbance", {}).get("pulse", {})
    seen = {(k.factors.get("pulse.start_s", p.get("start_s", 0.0)),
             k.factors.get("pulse.duration_s", p.get("duration_s", 0.0))) for k in cases
            if k.factors.get("pulse.moment_Nm", p.get("moment_Nm", 0.0))}
    if len(seen) == 1:
        start, duration = seen.pop()
        return (float(start), float(duration)) if duration else None
    return None


def run_campaign(c: Campaign, out_dir: str | Path | None = None, *, workers: int | None = None,
                 scheduler: str | None = None, histories: Histories | None = None,
                 max_cases: int | None = None, fresh: bool = False, progress: bool = False,
                 report: bool = True, cases: list[Case] | None = None, px4_dir: str | None = None) -> dict:
    """Fly every unfinished case of ``c`` and write the table (and the report).

    Resumable: finished cases (in ``out_dir/results.jsonl``) are never flown again. An
    interrupt (SIGINT or SIGTERM, see :class:`InterruptGuard`) stops at once: nothing more is
    submitted, the flights under way are stopped (local workers get SIGTERM; a two-process
    flight's launcher ends both children's process groups within 1 s) and flown again on
    resume, every case finished before is kept, and the table is written; the result has
    ``interrupted``, ``stopped_by`` (the signal), ``stopped_mid_flight`` and ``exit_status``
    (128 + the signal). ``cases`` restricts the run to some of the cases. ``px4_dir``: the PX4
    SITL directory the ``autopilot = "px4"`` cases fly (None: ``$SAUCER_PX4_DIR``, else
    ``../shared/px4-sitl-v1.14.0``; checked before anything flies).
    """
    all_cases = plan(c)
    cases = all_cases if cases is None else cases
    out = Path(out_dir) if out_dir is not None else default_out(c)
    hist = histories or c.histories
    if any(is_px4(k.factors) for k in cases):
        from sitl.px4 import instance as px4i

        try:
            px4_dir = str(px4i.resolve_px4_dir(px4_dir))
        except px4i.Px4Error as exc:
            raise CampaignError(f"autopilot = \"px4\" cases: {exc}") from None
    with Store(out) as store, InterruptGuard() as guard:
        if fresh:
            store.clear()
        store.write_json("campaign.json", _manifest(c, all_cases, px4_dir))
        ids = {k.case_id for k in cases}
        done = store.finished(ids)
        resumed = len(done)
        stale = sum(1 for r in done.values() if r.get("code_digest") != code_digest())
        todo = [k for k in cases if k.case_id not in done]
        if max_cases is not None:
            todo = todo[:max_cases]
        by_id = {k.case_id: k for k in cases}
        flown: list[str] = []
        timing: dict = {}           # where the time went [s]: result["timing"] (docs/campaigns.md)
        stopped: list[str] = []       # cases whose flight the stop cut short (flown again on resume)
        interrupted = False
        progress_line = CampaignProgress(c.name, len(done) + len(todo), resumed) if progress else None
        t0 = time.perf_counter()

        def commit(res: dict) -> None:
            with guard.critical():      # a Ctrl-C lands between two cases, never inside one's record
                _commit(res)

        def _commit(res: dict) -> None:
            case = by_id[res["case_id"]]
            if res["envelope"] is not None:
                store.write_envelope(case.case_id, res["envelope"])
            if res.get("histories") is not None:
                write_history(out / "histories", case, *res["histories"], res["metrics"])
            px4 = is_px4(case.factors)
            row = {"case_id": case.case_id, "index": case.index, "campaign": c.name, "mode": c.mode.value,
                   "autopilot": "px4" if px4 else "ours",
                   # a PX4 case flies raw sensors whatever the campaign's protocol (docs/px4.md)
                   "protocol": "sensors" if px4 else c.protocol, "status": res["status"], "factors": case.factors,
                   "metrics": res["metrics"],
                   "error": res["error"], "wall_seconds": res["wall_seconds"], "code_digest": res["code_digest"]}
            store.append(row)
            if row["status"] != Status.ERROR.value:
                done[case.case_id] = row
            flown.append(case.case_id)
            for k, v in (res.get("timing") or {}).items():
                timing[f"flights_{k}"] = timing.get(f"flights_{k}", 0.0) + v
            if progress_line:
                progress_line.case_done(row["status"])

        def failed_future(case: Case, exc: BaseException) -> dict:
            return {"case_id": case.case_id, "envelope": None, "status": Status.ERROR.value, "metrics": {},
                    "error": f"{type(exc).__name__}: {exc}", "wall_seconds": 0.0, "code_digest": code_digest()}

        executor = None
        cpu0 = _cpu_seconds()
        try:
            if todo:
                local = not scheduler
                specs = {k.case_id: CaseSpec(k, c.scenario_doc, c.mode.value, c.bucket_s, hist.value,
                                             str(out / "histories") if local else None, c.protocol,
                                             px4_dir) for k in todo}
                if scheduler:
                    executor = DaskExecutor(scheduler)
                else:
                    n = workers or os.cpu_count() or 1
                    n = min(n, len(todo))
                    executor = SerialExecutor() if n == 1 else PoolExecutor(n, specs.values())
                (out / "histories").mkdir(exist_ok=True)
                timing["start_cpu_s"] = _cpu_seconds() - cpu0     # imports done before; warm-up, fork
                t0 = time.perf_counter()
                futs = {executor.submit(fly_case, s): by_id[cid] for cid, s in specs.items()}
                try:
                    for f in executor.as_completed(list(futs)):
                        try:
                            res = f.result()
                        except Exception as exc:  # noqa: BLE001 - a lost worker: an error row, re-flown later
                            res = failed_future(futs[f], exc)
                        commit(res)
                except KeyboardInterrupt as exc:
                    interrupted = True
                    guard.stop(getattr(exc, "signum", None))
                    executor.cancel(list(futs))
                    recorded = set(flown)     # filled inside commit's deferred-signal block
                    for f, case in futs.items():        # flights that ended meanwhile are kept
                        if case.case_id in recorded:
                            continue
                        if executor.finished_ok(f):
                            commit(f.result())
                        elif executor.stopped_mid_flight(f):
                            stopped.append(case.case_id)
        except KeyboardInterrupt as exc:
            interrupted = True
            guard.stop(getattr(exc, "signum", None))
        finally:
            if executor is not None:
                executor.close()
            if progress_line:
                progress_line.close()
        flying_s = time.perf_counter() - t0
        timing["flying_cpu_s"] = _cpu_seconds() - cpu0 - timing.get("start_cpu_s", 0.0)   # pool reaped by now
        rows = [done[k.case_id] for k in all_cases if k.case_id in done]
        tables = store.write_table(rows)
        counts = {s.value: sum(1 for r in rows if r["status"] == s.value) for s in Status}
        errors = [cid for cid in flown if cid not in done]
        counts[Status.ERROR.value] = len(errors)
        result = {"campaign": c.name, "out_dir": str(out), "mode": c.mode.value, "protocol": c.protocol,
                  "autopilots": _autopilots(cases), "px4_dir": px4_dir,
                  "executor": executor.description if executor else "none (nothing to fly)",
                  "cases": len(all_cases), "selected": len(cases), "finished": len(rows),
                  "resumed": resumed, "flown": len(flown), "flown_ids": flown,
                  "pending": len(cases) - sum(1 for k in cases if k.case_id in done),
                  "status_counts": counts, "interrupted": interrupted,
                  "stopped_by": signal.Signals(guard.signum).name if interrupted else None,
                  "exit_status": 128 + guard.signum if interrupted else None,
                  "stopped_mid_flight": stopped,
                  "failed": [{"index": r["index"], "case_id": r["case_id"], "status": r["status"],
                              "factors": r["factors"]} for r in rows if r["status"] != Status.OK.value]
                  + [{"index": by_id[cid].index, "case_id": cid, "status": Status.ERROR.value,
                      "factors": by_id[cid].factors} for cid in errors],
                  "flying_wall_seconds": flying_s,
                  "flights_per_minute": len(flown) / flying_s * 60 if flown and flying_s > 0 else None,
                  "resumed_from_other_code": stale, "code_digest": code_digest(),
                  "dropped_torn_line": store.dropped_torn_line,
                  "tables": {k: str(v) for k, v in tables.items()}}
        result["timing"] = timing
        if report and not interrupted and rows:
            from telemetry import campaign_report

            r0, rc0 = time.perf_counter(), _cpu_seconds()
            rep = campaign_report.make_report(rows, store.read_envelope, out / "report",
                                              title=f"Campaign {c.name}", description=c.description,
                                              pulse=_pulse(c.scenario_doc, cases))
            result["report"] = {k: (str(v) if isinstance(v, Path) else [str(x) for x in v])
                                for k, v in rep.items() if k != "summary"}
            result["summary"] = rep["summary"]
            timing["report_wall_s"], timing["report_cpu_s"] = time.perf_counter() - r0, _cpu_seconds() - rc0
    return result
