"""A one-line progress bar for long flights: sim time, real-time factor, tracking error.

No dependency. On a TTY the line is redrawn in place (``\\r``) at most every
``tty_interval_s``; otherwise (CI logs, pipes) a plain line is printed at most every
``line_interval_s``, so logs stay short. :meth:`Progress.close` prints the final state.

    Progress(total_s=100.0).update(sim_s, err_m)     # err_m: h − h_d (or None)

The one progress bar of the package: a campaign's (cases done, flights/min, ETA) is this
class with its own :meth:`Progress.line` (:class:`sitl.campaign.runner.CampaignProgress`).

:func:`follow_lines` drives a bar from a child process's stderr: progress lines
``sim t=… s …`` (:mod:`sitl.process`) or ``autopilot t=… s … err=… m`` move the bar (``err=``
is optional on either), every other line is passed through above the bar.
"""

from __future__ import annotations

import re
import sys
import threading
import time

BAR_WIDTH = 24


def bar(frac: float, width: int = BAR_WIDTH, fill: int | None = None) -> str:
    """``[####....]``: ``fill`` (default: ``round(frac · width)``) of ``width`` cells done."""
    n = int(round(frac * width)) if fill is None else fill
    return f"[{'#' * n}{'.' * (width - n)}]"


class Progress:
    """Progress of one flight on ``stream`` (default stderr)."""

    def __init__(self, total_s: float, stream=None, label: str = "fly", tty: bool | None = None,
                 tty_interval_s: float = 0.1, line_interval_s: float = 10.0, clock=time.perf_counter) -> None:
        self.total_s = float(total_s)
        self.stream = stream if stream is not None else sys.stderr
        self.label = label
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)()) if tty is None else tty
        self.interval = tty_interval_s if self.tty else line_interval_s
        self.clock = clock
        self.t0 = clock()
        self.last_draw = -float("inf")
        self.sim_s = 0.0
        self.err_m: float | None = None
        self.first: tuple[float, float] | None = None    # (sim s, clock) at the first update
        self.t_last: float | None = None                   # clock at the latest update
        self.drawn = False
        self.closed = False
        self.lock = threading.Lock()     # several reader threads may drive one bar

    def rtf(self) -> float:
        """Simulated over wall time from the first to the latest update (so start-up, e.g.
        compiling or a child process starting, and shutdown do not count)."""
        if self.first is not None and self.sim_s > self.first[0]:
            sim0, wall0 = self.first
        else:
            sim0, wall0 = 0.0, self.t0
        wall = (self.t_last if self.t_last is not None else self.clock()) - wall0
        return (self.sim_s - sim0) / wall if wall > 0 else float("nan")

    def line(self) -> str:
        """The text of the bar (a read-out other than a flight's overrides this)."""
        frac = min(max(self.sim_s / self.total_s, 0.0), 1.0) if self.total_s > 0 else 1.0
        err = f"  error {self.err_m:+.4f} m" if self.err_m is not None else ""
        return (f"{self.label} {bar(frac)} {frac * 100:5.1f}%  "
                f"t={self.sim_s:7.1f}/{self.total_s:.0f} s  RTF {self.rtf():6.1f}{err}")

    def update(self, sim_s: float, err_m: float | None = None, force: bool = False) -> None:
        """Record progress; draws when the interval has passed (or ``force``)."""
        now = self.clock()
        if self.first is None:
            self.first = (float(sim_s), now)
        self.t_last = now
        self.sim_s = max(self.sim_s, float(sim_s))
        if err_m is not None:
            self.err_m = float(err_m)
        if force or now - self.last_draw >= self.interval:
            self.last_draw = now
            self._draw()

    def _draw(self) -> None:
        if self.tty:
            self.stream.write("\r" + self.line() + "\x1b[K")
        else:
            self.stream.write(self.line() + "\n")
        self.stream.flush()
        self.drawn = True

    def message(self, text: str) -> None:
        """Print a line of text without breaking the bar."""
        if self.tty and self.drawn:
            self.stream.write("\r\x1b[K")
        self.stream.write(text if text.endswith("\n") else text + "\n")
        if self.tty and self.drawn and not self.closed:
            self.stream.write(self.line())
        self.stream.flush()

    def close(self) -> None:
        """Draw the final state and end the line."""
        if self.closed:
            return
        self._draw()
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()
        self.closed = True


_LINE = re.compile(r"^(?:sim|autopilot):? t=\s*(?P<t>[-+0-9.eE]+) s\b(?:.*?\berr=\s*(?P<err>[-+0-9.eE]+))?")


def parse_line(line: str) -> tuple[float, float | None] | None:
    """(sim time [s], tracking error [m] or None) of a ``sim t=… s`` / ``autopilot t=… s``
    progress line; None for any other line."""
    m = _LINE.match(line)
    if m is None:
        return None
    err = m.group("err")
    return float(m.group("t")), (float(err) if err is not None else None)


def follow_lines(pipe, bar: Progress, out=None) -> threading.Thread:
    """Read a child's stderr ``pipe`` (text mode) on a daemon thread: progress lines move
    ``bar``, other lines go to ``out`` (default: the bar's stream) above the bar. Returns the
    thread; join it after the child exits (it ends at EOF)."""

    def run() -> None:
        try:
            for raw in pipe:
                parsed = parse_line(raw)
                with bar.lock:
                    if parsed is not None:
                        bar.update(*parsed)
                    elif out is None:
                        bar.message(raw.rstrip("\n"))
                    else:
                        out.write(raw)
                        out.flush()
        finally:
            pipe.close()

    th = threading.Thread(target=run, name="progress-follow", daemon=True)
    th.start()
    return th


__all__ = ["Progress", "bar", "follow_lines", "parse_line"]
