"""``saucer-sitl campaign``: Monte Carlo and sweep campaigns of many flights (:mod:`sitl.campaign`)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from scripts.common import EXIT_FAILED, EXIT_OK, UsageError, emit
from sitl.campaign import (
    CampaignError,
    Case,
    Histories,
    Mode,
    bench,
    load_campaign,
    plan,
    run_campaign,
    with_controllers,
    with_duration,
)


def _int_at_least(low: int):
    """argparse type: an integer >= ``low``."""
    def conv(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{s!r} is not an integer") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"{s!r} must be >= {low}")
        return v
    return conv


_positive_int, _count = _int_at_least(1), _int_at_least(0)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="CAMPAIGN", nargs="?",
                   help="campaign TOML, or the name of a shipped one (corners64, smoke)")
    p.add_argument("--out", metavar="DIR", help="campaign directory (default: ./campaign-<name>); "
                                                "an existing one is resumed")
    p.add_argument("--workers", type=_positive_int, metavar="N", help="local processes (default: all cores)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="fly on the workers of this Dask scheduler (e.g. tcp://10.0.0.5:8786)")
    p.add_argument("--mode", choices=[m.value for m in Mode], help="override the campaign's mode")
    p.add_argument("--histories", choices=[h.value for h in Histories],
                   help="keep per-case time histories (run directories) for none, failed or all cases")
    p.add_argument("--px4", metavar="DIR",
                   help="PX4 SITL directory for the autopilot = \"px4\" cases (default $SAUCER_PX4_DIR, else "
                        "../shared/px4-sitl-v1.14.0 beside the repo; see docs/px4.md)")
    p.add_argument("--duration", type=float, metavar="S",
                   help="every case flies S seconds (a duration_s factor replacing the file's: the cases get ids "
                        "of their own, never taken for the full-length ones)")
    p.add_argument("--controller", action="append", metavar="LAW",
                   help="fly these laws instead of the campaign's controller axis (repeatable): eso, acfb, "
                        "pid or package.module:Name, e.g. --controller eso --controller examples.lqr:Law")
    p.add_argument("--max-cases", type=_count, metavar="N", help="fly at most N unfinished cases, then stop")
    p.add_argument("--fresh", action="store_true", help="discard the results already in the directory")
    p.add_argument("--list", action="store_true", help="print the expanded cases and exit")
    p.add_argument("--no-report", action="store_true", help="skip the campaign report")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--bench", action="store_true",
                   help="benchmark: flights/min in-process with 1 and 2 workers (no CAMPAIGN needed)")
    p.add_argument("--bench-flights", type=_positive_int, default=12, metavar="N")
    p.add_argument("--bench-duration", type=float, default=None, metavar="S",
                   help="simulated seconds per benchmark flight (default: the scenario's, 100)")
    p.add_argument("--bench-repeat", type=_positive_int, default=1, metavar="N",
                   help="interleaved repetitions per worker count (median)")


def _cli_bench(args) -> int:
    r = bench(args.bench_flights, (1, 2), args.bench_duration, args.bench_repeat)
    lines = [f"saucer-sitl campaign --bench: {r['flights']} in-process flights of {r['duration_s']:g} s "
             f"({', '.join(r['controllers'])}), {r['cpu_count']} CPUs, median of {r['repeat']}"]
    for x in r["runs"]:
        lines.append(f"  {x['workers']} worker(s): {x['flights_per_minute']:7.1f} flights/min "
                     f"({x['wall_seconds']:.1f} s, {x['cores_used']:.2f} cores busy)")
    lines.append(f"  scaling ratio 2 vs 1: {r['scaling_ratio']:.2f}"
                 + (f"  (load average before: {r['load_average_before'][0]:.2f}; the machine is shared)"
                    if r["load_average_before"] else ""))
    emit(r, args.json, "\n".join(lines))
    return EXIT_OK


def run_cli(args) -> int:
    if args.bench:
        return _cli_bench(args)
    if not args.file:
        raise UsageError("name a campaign file or a shipped campaign (corners64, smoke), or pass --bench")
    if args.workers and args.scheduler:
        raise UsageError("--workers and --scheduler exclude each other (the cluster sizes itself)")
    try:
        c = load_campaign(args.file)
        if args.mode:
            c = dataclasses.replace(c, mode=Mode(args.mode))
        if args.duration is not None:
            c = with_duration(c, args.duration)
        if args.controller:
            c = with_controllers(c, args.controller)
        if args.list:
            cases = plan(c)
            names = list(dict.fromkeys(n for k in cases for n in k.factors))
            human = [f"campaign {c.name}: {len(cases)} cases ({c.mode.value}; scenario {c.scenario_source})"]
            human += [f"  {k.index:5d}  {k.case_id}  {k.label(names)}" for k in cases]
            emit({"campaign": c.name, "cases": [{"index": k.index, "case_id": k.case_id, "factors": k.factors}
                                                 for k in cases]}, args.json, "\n".join(human))
            return EXIT_OK
        r = run_campaign(c, args.out, workers=args.workers, scheduler=args.scheduler,
                         histories=Histories(args.histories) if args.histories else None,
                         max_cases=args.max_cases, fresh=args.fresh, progress=not args.quiet,
                         report=not args.no_report, px4_dir=args.px4)
    except CampaignError as exc:
        raise UsageError(str(exc)) from None
    human = [f"saucer-sitl campaign {c.name}: {r['finished']}/{r['cases']} cases finished in {r['out_dir']} "
             f"({r['flown']} flown now on {r['executor']}, {r['resumed']} resumed, {r['pending']} pending)"]
    if r["flights_per_minute"]:
        human.append(f"  {r['flown']} flights in {r['flying_wall_seconds']:.1f} s = "
                     f"{r['flights_per_minute']:.1f} flights/min")
    if r["resumed_from_other_code"]:
        human.append(f"  note: {r['resumed_from_other_code']} resumed case(s) were flown with other flight code "
                     f"than now ({r['code_digest']}); --fresh re-flies everything")
    if r["interrupted"]:
        human.append(f"  interrupted ({r['stopped_by']}): {r['flown']} case(s) flown and recorded now"
                     + (f" ({', '.join(r['flown_ids'])})" if 0 < len(r["flown_ids"]) <= 10 else "")
                     + (f"; stopped mid-flight, not recorded: {', '.join(r['stopped_mid_flight'])}"
                        if r["stopped_mid_flight"] else "")
                     + "; run the same command again to continue")
    for f in r["failed"]:
        human.append(f"  {f['status']}: case {f['index']} {f['case_id']} "
                     f"{Case(f['index'], f['case_id'], f['factors']).label()}")
    if "report" in r:
        human += ["", Path(r["report"]["report_md"]).read_text()]
    human.append(f"table: {', '.join(r['tables'].values())}")
    emit(r, args.json, "\n".join(human))
    if r["interrupted"]:
        return r["exit_status"]     # 130 / 143: stopped by SIGINT / SIGTERM, as fly
    return EXIT_FAILED if r["failed"] else EXIT_OK
