"""``saucer-sitl report``: PNG figures like the paper's Figures 3-9, Figure 10 (estimation) and a metrics summary
(:mod:`telemetry.report`)."""

from __future__ import annotations

import argparse

from scripts.common import EXIT_OK, UsageError, emit


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="one or more run directories (overlaid)")
    p.add_argument("--out", metavar="DIR", help="output directory (default: RUN_DIR/report)")
    p.add_argument("--labels", help="comma-separated labels, one per run")
    p.add_argument("--json", action="store_true")


def run_cli(args) -> int:
    from pathlib import Path

    from telemetry import report

    out = args.out or str(Path(args.run_dirs[0]) / "report")
    labels = args.labels.split(",") if args.labels else None
    try:
        res = report.make_report(args.run_dirs, out, labels)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    result = {"figures": [str(p) for p in res["figures"]], "summary_md": str(res["summary_md"]),
              "summary_json": str(res["summary_json"])}
    emit(result, args.json, f"saucer-sitl report: {len(res['figures'])} figures and a summary in {out}\n"
                             + Path(res["summary_md"]).read_text())
    return EXIT_OK
