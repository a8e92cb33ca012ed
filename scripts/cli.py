"""``saucer-sitl``: the one console entry point (command-line contract: docs/command-line.md).

Exit status: 0 success, 1 a flight diverged or a check failed (or one of ``fly``'s processes
ended early), 2 bad usage or bad input, 130 / 143 ``fly`` or ``campaign`` stopped by SIGINT / SIGTERM.
With ``--json`` one JSON object goes to stdout; human text always goes to stderr.
"""

from __future__ import annotations

import argparse
import os
import sys

from scripts import (
    autopilot,
    bench,
    campaign,
    compare,
    export,
    faults,
    fly,
    gcs_probe,
    relay,
    replay,
    report,
    sim,
    warm,
)
from scripts.common import EXIT_FAILED, EXIT_OK, EXIT_USAGE, UsageError  # noqa: F401  (the exit codes, re-exported)

#: Every subcommand: (name, its module with ``add_arguments`` and ``run_cli``, one-line help).
SUBCOMMANDS = (
    ("fly", fly, "fly a scenario (default: two processes over UDP, lockstep)"),
    ("compare", compare, "tables: proposed vs comparators, 64 uncertainty corners, smoothness"),
    ("sim", sim, "the plant-simulator process on its own"),
    ("autopilot", autopilot, "the autopilot process on its own"),
    ("report", report, "PNG figures like the paper's Figures 3-10 and a metrics summary"),
    ("campaign", campaign, "Monte Carlo / sweep campaign of many flights (see sitl/campaign/)"),
    ("bench", bench, "benchmarks: real-time factors measured side by side in one run"),
    ("faults", faults, "table: tracking error vs link loss and delay (real time through a fault relay)"),
    ("replay", replay, "replay a recorded flight into a fresh autopilot core; check every frame bit for bit "
                       "(exit 1 names the first difference)"),
    ("export", export, "a run directory's histories as CSV files (--csv)"),
    ("relay", relay, "fault-injecting UDP relay: drop, delay, duplicate, reorder (seeded)"),
    ("warm", warm, "compile the numba kernels ahead (CI, campaigns): one flight's choices, or --all"),
    ("gcs-probe", gcs_probe, "MAVSDK and MAVProxy probes against a vehicle (ours, PX4 SITL, or any UDP endpoint)"),
)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="saucer-sitl", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    for name, module, help_ in SUBCOMMANDS:
        p = sub.add_parser(name, help=help_)
        module.add_arguments(p)
        p.set_defaults(func=module.run_cli)
    return ap


def main(argv: list[str] | None = None) -> int:
    from autopilot.core import AutopilotCore  # noqa: F401  (import errors surface as crashes, not usage)
    from sitl.link.endpoints import EndpointError
    from sitl.parameters import ParameterError
    from sitl.scenario import ScenarioError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        status = args.func(args)
    except (UsageError, ScenarioError, ParameterError, EndpointError) as exc:
        print(f"saucer-sitl {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if argv is None and _quick_exit(args):
        # Every file is written and closed; the interpreter's teardown (numba's and LLVM's)
        # took 0.5-0.7 s more (measured), which a stopped flight cannot spend: its 1 s is for
        # ending the processes. Not with rerun, whose recording may still flush at exit.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
    return status


def _quick_exit(args) -> bool:
    """The process ends without the interpreter's teardown (sim, autopilot, two-process fly,
    campaign: its store is fsync'ed and closed, its workers joined, when it returns)."""
    if args.command == "campaign":
        return True
    if args.command not in ("sim", "autopilot", "fly") or getattr(args, "rerun", "off") != "off":
        return False
    return not getattr(args, "in_process", False)


if __name__ == "__main__":
    sys.exit(main())
