"""``saucer-sitl warm``: compile the numba kernels ahead (:mod:`sitl.flight.warm`), for CI and
campaigns; a flight afterwards loads them from the cache in seconds."""

from __future__ import annotations

import argparse
import sys

from scripts.common import EXIT_OK, UsageError, emit, positive


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--all",
        action="store_true",
        help="every built-in law (eso, acfb, pid), both HIL protocols, lockstep and real time, the "
        "serial parser, and the in-process flight of campaigns",
    )
    p.add_argument(
        "--controller",
        default="eso",
        metavar="LAW",
        help="without --all: the law the flights will fly (eso, acfb, pid or package.module:Name)",
    )
    p.add_argument("--protocol", choices=("state", "sensors"), default="state", help="without --all: as fly's")
    p.add_argument("--real-time", action="store_true", help="without --all: real-time flights (as fly's)")
    p.add_argument(
        "--link",
        choices=("udp", "pty"),
        default="udp",
        help="without --all: the HIL link (pty: the serial stream parser too)",
    )
    p.add_argument(
        "--jobs", type=positive(int), metavar="N", help="worker processes compiling side by side (default: one per CPU)"
    )
    p.add_argument("--json", action="store_true")


def run_cli(args) -> int:
    from autopilot.law import LawError
    from sitl.flight.warm import parts_for, warm

    if args.all and (args.controller != "eso" or args.protocol != "state" or args.real_time or args.link != "udp"):
        raise UsageError("--all warms every choice: leave out --controller, --protocol, --real-time and --link")
    parts = parts_for(args.controller, args.protocol, args.real_time, args.link == "pty", everything=args.all)
    print(
        f"saucer-sitl warm: compiling {len(parts)} parts (once for this code: later runs load them from the cache)",
        file=sys.stderr,
        flush=True,
    )
    try:
        res = warm(
            parts,
            args.jobs,
            progress=lambda r: print(f"  {r['part']}: {r['seconds']:.1f} s", file=sys.stderr, flush=True),
        )
    except LawError as exc:
        raise UsageError(str(exc)) from None
    emit(
        res,
        args.json,
        f"saucer-sitl warm: {len(parts)} parts in {res['seconds']:.1f} s with {res['jobs']} "
        f"workers; cache {res['cache_dir']}",
    )
    return EXIT_OK
