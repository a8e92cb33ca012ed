"""An autopilot child that dies mid-flight and is started again (issue 24, the launcher's side).

``fly --restart-autopilot N``: when the autopilot child ends before the simulator, the
launcher starts it again with the same command line (same HIL port, the same flight key
through a new pipe; :mod:`sitl.flight.launcher`), up to N times, while the real-time
simulator flies the plant on held controls (:mod:`sitl.reconnect`). Each life writes the
run directory's autopilot files; before the next life starts, the dead one's are moved to
``RUN_DIR/autopilot-life-K/`` (K = 1, 2, …), so nothing it flew is overwritten. At the end
the lives' histories are joined on the time of the states they answered
(:func:`joined_autopilot`) and the metrics are those of the whole flight, plus the error
after each reconnection (:func:`reconnections`).
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

import numpy as np

from autopilot import signals as sig
from telemetry import history as hc
from telemetry import rundir

#: The files an autopilot life writes into the run directory (moved aside before the next one).
LIFE_FILES = ("autopilot.arrows", "autopilot.parquet", "autopilot_report.json", "autopilot_journal.bin", "gcs.tlog")


def life_dir(out: Path, life: int) -> Path:
    return out / f"autopilot-life-{life}"


def archived_lives(out: Path) -> list[int]:
    """Numbers K of the ``autopilot-life-K`` directories in ``out``, in order (none: one life)."""
    ks = [d.name.removeprefix("autopilot-life-") for d in out.glob("autopilot-life-*") if d.is_dir()]
    return sorted(int(k) for k in ks if k.isdigit())


def archive_life(out: Path, life: int) -> list[str]:
    """Move the files of the autopilot life ``life`` (dead, reaped) into :func:`life_dir`;
    returns the names moved."""
    d = life_dir(out, life)
    d.mkdir(exist_ok=True)
    moved = []
    for name in LIFE_FILES:
        if (out / name).exists():
            shutil.move(str(out / name), str(d / name))
            moved.append(name)
    return moved


def joined_autopilot(out: Path, lives: int) -> tuple[np.ndarray, np.ndarray | None]:
    """(rows, time_usec) of every autopilot life in time order: the archived lives 1..``lives``
    (those with a history), then the one in ``out``."""
    parts, times = [], []
    for d in [life_dir(out, k) for k in range(1, lives + 1)] + [out]:
        if d != out and not any((d / n).exists() for n in LIFE_FILES[:2]):
            continue  # a life that died before writing a chunk
        _, ap, t = rundir.read_autopilot(d)
        parts.append(ap)
        times.append(t)
    ap = np.concatenate(parts) if parts else np.zeros((0, sig.N_OUT))
    t = None if any(x is None for x in times) else np.concatenate(times).astype(np.int64)
    if t is not None and t.size:
        order = np.argsort(t, kind="stable")
        ap, t = ap[order], t[order]
    return ap, t


def reconnections(gaps: list[dict], sim: np.ndarray, ap: np.ndarray) -> list[dict]:
    """Each closed gap with max |h − h_d| from its end to the next gap's start (or the end of
    the flight) over the paired rows ``sim``/``ap`` (the autopilot's h_d: a restarted
    autopilot's reference starts again at the measured altitude, as after a stale stream)."""
    t = sim[:, hc.C_T]
    err = np.abs(sim[:, hc.C_H] - ap[:, sig.H_D])
    out = []
    closed = [g for g in gaps if not g.get("open")]
    for i, g in enumerate(closed):
        end = closed[i + 1]["start_s"] if i + 1 < len(closed) else np.inf
        m = (t >= g["end_s"]) & (t < end)
        out.append(
            dict(
                g,
                max_abs_error_after_m=float(err[m].max()) if m.any() else float("nan"),
                seconds_after=float(t[m][-1] - g["end_s"]) if m.any() else 0.0,
            )
        )
    return out


#: With a cold kernel cache the spare is started once the first life has written this much
#: history (a first chunk: it flies, and it compiled the kernels alone, not twice at once);
#: with a warm one at once, while the simulator still waits for the first reply [bytes].
FLYING_BYTES = 32 * 1024


class AutopilotLives:
    """The launcher's restarts of its autopilot child (module docstring).

    ``start(name, fds)`` starts an autopilot child with the flight's command line (and
    ``--standby-fd fds[0]`` for a spare) and returns it; ``follow(p)`` follows its stderr
    (the progress bar) or is None; ``names`` the launcher's pid → name table; ``cold``: the
    kernel cache was cold at launch (:data:`FLYING_BYTES`).
    """

    def __init__(self, out: Path, restarts: int, standby: bool, start, follow, names: dict, cold: bool = False) -> None:
        self.out, self.restarts, self.want_standby = out, restarts, standby and restarts > 0
        self.start, self.follow, self.names = start, follow, names
        self.cold = cold  # the kernel cache was cold at launch: the spare waits for a first chunk
        self.lives: list[dict] = []  # lives that ended: {life, ended, wall_s, restarted}
        self.archived = 0  # lives whose files were moved to life_dir
        self.spare = None  # [process, write end of its go pipe]

    def poll(self) -> None:
        """Start the spare, if one is wanted and none runs (:data:`FLYING_BYTES`)."""
        if self.want_standby and self.spare is None and len(self.lives) < self.restarts:
            try:
                flying = (self.out / "autopilot.arrows").stat().st_size >= FLYING_BYTES
            except OSError:
                flying = (self.out / "autopilot.parquet").exists()
            if flying or not self.cold:
                self._start_spare()

    def _start_spare(self) -> None:
        r, w = os.pipe()
        try:
            p = self.start("autopilot standby", (r,))
        finally:
            os.close(r)
        self.spare = [p, w]
        if self.follow:
            self.follow(p)

    def ended(self, p, procs: list, wall_s: float) -> bool:
        """``p`` ended while the simulator flies: True when it was an autopilot life (restarted,
        or left to the simulator's peer timeout) or the spare; False: not ours to handle."""
        from sitl.flight.stopped import exit_reason

        name = self.names[p.pid]
        if name == "autopilot standby":
            procs.remove(p)
            os.close(self.spare[1])
            self.spare = None
            print(f"launcher: the autopilot standby ended ({exit_reason(p.returncode)})", file=sys.stderr, flush=True)
            return True
        if name != "autopilot":
            return False
        procs.remove(p)
        again = len(self.lives) < self.restarts
        self.lives.append(
            {
                "life": len(self.lives) + 1,
                "ended": exit_reason(p.returncode),
                "wall_s": wall_s,
                "restarted": again,
                "standby": again and self.spare is not None,
            }
        )
        if again:
            archive_life(self.out, len(self.lives))
            self.archived = len(self.lives)
            self._next_life()
            print(
                f"launcher: autopilot ended ({self.lives[-1]['ended']}) while the simulator was flying: "
                f"{'its warm standby flies' if self.lives[-1]['standby'] else 'restarted'} ({len(self.lives)} of "
                f"{self.restarts}; what it flew is in {life_dir(self.out, len(self.lives))})",
                file=sys.stderr,
                flush=True,
            )
        else:
            print(
                f"launcher: autopilot ended ({self.lives[-1]['ended']}) while the simulator was flying: no restart "
                f"left ({self.restarts}): the simulator flies on held controls until its peer timeout",
                file=sys.stderr,
                flush=True,
            )
        return True

    def _next_life(self) -> None:
        if self.spare is not None:  # the spare flies: a byte on its pipe
            p, w = self.spare
            self.spare = None
            try:
                os.write(w, b"g")
            finally:
                os.close(w)
            self.names[p.pid] = "autopilot"
        else:
            p = self.start("autopilot")
            if self.follow:
                self.follow(p)

    def close(self) -> None:
        """End of file on the spare's go pipe: it exits 0 without flying."""
        if self.spare is not None:
            os.close(self.spare[1])
            self.spare = None


__all__ = ["LIFE_FILES", "AutopilotLives", "archive_life", "archived_lives", "joined_autopilot", "life_dir",
           "reconnections"]
