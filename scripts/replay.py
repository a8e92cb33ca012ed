"""``saucer-sitl replay RUN_DIR``: feed a recorded flight back into a fresh autopilot core and
check that every frame it computes equals the one the flight sent, bit for bit
(:mod:`sitl.flight.replay`, the recording :mod:`telemetry.journal`).

Exit status: 0 reproduced, 1 a frame differs (the first is named: step, signal, both
values), 2 bad input (no run directory, no journal, a journal cut short, an unknown
``--param``), with a message saying what to fix. ``--json``: one object on stdout.

A flight whose autopilot was restarted (``fly --restart-autopilot``) is replayed life by life:
each dead life's journal in ``RUN_DIR/autopilot-life-K/`` up to where it was killed, then the
directory's own (the last life's); ``reproduced`` only when every life is, and ``lives`` in the
JSON has each life's result (``--param`` applies to every life, STEP counted in its own steps).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", metavar="RUN_DIR", help="run directory of saucer-sitl fly --out or autopilot --out")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE[@STEP]",
                   help="replay with this parameter (MAVLink name, e.g. BS_K3=9) changed from control step STEP "
                        "on (default 0); repeatable. The report names the first step the law flies differently")
    p.add_argument("--partial", action="store_true",
                   help="replay a journal cut short (the autopilot was killed) up to the cut")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def run_cli(args) -> int:
    from scripts.common import EXIT_FAILED, EXIT_OK, UsageError
    from sitl.flight import replay as rp
    from sitl.flight.restarts import archived_lives, life_dir
    from sitl.parameters import ParameterError
    from telemetry import journal

    d = Path(args.run_dir)
    if not d.is_dir():
        raise UsageError(f"{d}: no such run directory (give the --out DIR of saucer-sitl fly)")
    path = d / journal.FILENAME
    if not path.exists():
        raise UsageError(f"{path}: no autopilot journal in this run directory; fly it again with this version "
                         "(saucer-sitl fly --out DIR, or saucer-sitl autopilot --out DIR, records one)")
    # a restarted flight (fly --restart-autopilot): every dead life's journal first, each from its
    # own fresh core, read up to its cut (it was killed); the directory's own journal is the last life's
    dead = archived_lives(d)
    lives = [(k, life_dir(d, k) / journal.FILENAME, True) for k in dead]
    lives = [life for life in lives if life[1].exists()] + [(max(dead, default=0) + 1, path, args.partial)]
    try:
        overrides = [rp.Override.parse(s) for s in args.param]
        read = [(k, p, journal.read(p, partial=partial)) for k, p, partial in lives]
        base = rp.build_core(read[-1][2][0]).params
        for o in overrides:       # an unknown name or a value out of bounds: exit 2, before replaying
            base.with_parameter(o.name, o.value)
    except (journal.JournalError, ValueError) as exc:   # ParameterError is a ValueError
        kind = "parameter" if isinstance(exc, ParameterError) else "input"
        raise UsageError(f"bad {kind}: {exc}") from None
    results = [(k, p, rp.replay(header, records, overrides)) for k, p, (header, records) in read]
    changed = "".join(f", {o.name}={o.value:g} from step {o.from_step}" for o in overrides)
    for k, p, res in results:
        life = f" life {k} of {len(results)}," if len(results) > 1 else ""
        head = (f"saucer-sitl replay: {p.parent}{life} ({res.mode}, {res.records} records, {res.steps} steps, "
                f"{res.param_changes} recorded parameter changes{changed})")
        tail = (f"reproduced: all {res.frames_compared} frames bit for bit" if res.reproduced
                else f"DIFFERS: {res.difference.line()}")
        print(f"{head}\n  {tail}", file=sys.stderr)
    reproduced = all(res.reproduced for _, _, res in results)
    if args.json:
        out = results[-1][2].to_json() | {"run_dir": str(d), "reproduced": reproduced}
        if len(results) > 1:
            out["lives"] = [res.to_json() | {"life": k, "journal": str(p)} for k, p, res in results]
        print(json.dumps(out, sort_keys=True, default=str))
    return EXIT_OK if reproduced else EXIT_FAILED
