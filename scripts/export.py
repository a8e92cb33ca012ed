"""``saucer-sitl export RUN_DIR --csv``: a run directory's histories (Parquet, with units in
the schema: :mod:`telemetry.rundir`) as the CSV files run directories held before —
``sim.csv``, ``autopilot.csv`` and, when the run has them, the autopilot rows' times
``autopilot_time.csv``; a header line of column names, then each value at ``repr`` precision
(read back bit for bit). Written into RUN_DIR unless ``--out DIR``.

Exit status: 0 written, 2 bad input (no run directory, no histories in it, an unreadable
file), with a message saying what to fix. ``--json``: one object on stdout.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", metavar="RUN_DIR", help="run directory of saucer-sitl fly --out (or a campaign's "
                                                      "histories/<id>)")
    fmt = p.add_mutually_exclusive_group(required=True)
    fmt.add_argument("--csv", action="store_true", help="CSV files, one per history (the only format so far)")
    p.add_argument("--out", metavar="DIR", help="directory to write the files to (default: RUN_DIR)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def run_cli(args) -> int:
    from scripts.common import EXIT_OK, UsageError
    from telemetry import rundir

    d = Path(args.run_dir)
    if not d.is_dir():
        raise UsageError(f"{d}: no such run directory (give the --out DIR of saucer-sitl fly)")
    missing = rundir.missing_histories(d)
    if missing:
        raise UsageError(f"{d}: not a run directory: missing {', '.join(missing)}")
    try:
        files = rundir.export_csv(d, args.out)
    except (OSError, ValueError) as exc:       # pyarrow's ArrowInvalid is a ValueError
        raise UsageError(f"{d}: cannot read its histories ({exc})") from None
    print(f"saucer-sitl export: {', '.join(str(f) for f in files)}", file=sys.stderr)
    if args.json:
        print(json.dumps({"run_dir": str(d), "files": [str(f) for f in files]}, sort_keys=True))
    return EXIT_OK
