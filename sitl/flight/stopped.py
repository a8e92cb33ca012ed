"""What a stopped two-process flight kept, and the one line the launcher says about it.

A flight stops early when the launcher gets SIGINT or SIGTERM, or when a child ends before
the simulator has finished: killed outright (the OOM killer, ``kill -9``) or exiting. The
histories are then left as the children wrote them, not merged (re-reading and re-writing
them could take longer than the 1 s a stop may take): each child streams its history to
disk a chunk at a time (:mod:`telemetry.history_stream`), so a child killed with SIGKILL
leaves every chunk it had written, and the readers of :mod:`telemetry.rundir` read them.
The launcher adds ``metrics.json`` (this summary) and ``config.json``, so ``saucer-sitl
report`` draws what was flown and ``saucer-sitl replay --partial`` replays the journal up to
the cut.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

from sitl.scenario import Scenario
from telemetry import journal, rundir


def exit_reason(returncode: int) -> str:
    """How a child ended, for a message: ``killed by SIGKILL`` or ``exit status 1``."""
    if returncode < 0:
        try:
            return f"killed by {signal.Signals(-returncode).name}"
        except ValueError:
            return f"killed by signal {-returncode}"
    return f"exit status {returncode}"


def kept(out: Path, period_us: int) -> tuple[dict, str]:
    """({history or file: facts}, a short text) of what RUN_DIR holds after a stop."""
    facts, parts = {}, []
    for name, label in (("sim", "simulator history"), ("autopilot", "autopilot history")):
        rows, last_us, where = rundir.history_extent(out, name)
        seconds = rows * period_us * 1e-6 if last_us is None else (last_us + period_us) * 1e-6
        facts[name] = {"rows": rows, "seconds": seconds, "form": where}
        parts.append(f"{label} {seconds:.3f} s ({rows} rows, {where})" if rows or where != "absent"
                     else f"no {label}")
    files = [f for f in ("hil.tlog", "gcs.tlog", journal.FILENAME) if (out / f).is_file()]
    facts["files"] = files
    if files:
        parts.append(", ".join(files))
    return facts, "; ".join(parts)


def stopped_summary(out: Path, sc: Scenario, interrupted: str | None, early, names: dict, wall: float,
                    config: dict, killed: list[subprocess.Popen]) -> dict:
    """Say in one line why the flight stopped, what it flew and what the run directory kept;
    write metrics.json (this summary) and config.json beside the histories; return the summary."""
    try:
        rep = json.loads((out / rundir.SIM_REPORT_FILE).read_text())
    except (OSError, ValueError):
        rep = {}
    facts, text = kept(out, sc.period_us)
    steps = int(rep.get("steps") or facts["sim"]["rows"])
    if interrupted:
        why = f"stopped by {interrupted}"
    elif killed or early is not None:
        why = "; ".join(f"{names[p.pid]} ended early ({exit_reason(p.returncode)})"
                        for p in (killed or [early]))
    else:
        why = f"the processes left no histories ({', '.join(rundir.missing_histories(out))})"
    print(f"launcher: {why}: flew {steps} of {sc.steps} steps ({steps * sc.period_us * 1e-6:.3f} of "
          f"{sc.duration_s:g} s simulated) in {wall:.1f} s; kept {text}; run directory as the processes "
          f"left it: {out}", file=sys.stderr, flush=True)
    # not a finished flight ("completed": false, and fly's status not 0), but no divergence
    # either unless the simulator saw one before the stop
    summary = {"interrupted": interrupted, "stopped": why, "completed": False,
               "diverged": bool(rep.get("diverged", False)), "steps": steps,
               "sim_seconds": steps * sc.period_us * 1e-6, "wall_seconds": wall, "run_dir": str(out),
               "sim_report": rep, "mode": "two processes", "processes": 2, "kept": facts,
               "killed": [names[p.pid] for p in killed]}
    if not rundir.missing_histories(out):
        rundir.write_facts(out, summary, config)
    return summary
