"""Log once per burst: at most one line per kind per interval, with the count since the last.

Sans-IO like the cores: the caller passes ``now`` (any monotonic clock, seconds) and prints
the lines it gets back, so a flood of bad datagrams costs a dictionary update per datagram
and at most one line per kind per ``interval_s`` instead of a log storm.

    burst = BurstLog("sim")
    line = burst.note("bad_crc", now)     # first of a burst: a line at once
    ...                                   # the rest of the burst: None, counted
    for line in burst.flush(now):         # from a periodic timer: one summary line per kind
        print(line, file=sys.stderr)
"""

from __future__ import annotations


class BurstLog:
    """Per-kind rate-limited log lines for receive paths (no I/O, no clock of its own)."""

    def __init__(self, who: str, interval_s: float = 1.0, what: str = "dropped datagram") -> None:
        self.who = who
        self.what = what
        self.interval_s = interval_s
        self.totals: dict[str, int] = {}
        self._pending: dict[str, int] = {}     # counted since the last line, per kind
        self._last_line: dict[str, float] = {}  # time of the last line, per kind

    def note(self, kind: str, now: float) -> str | None:
        """Count one event of ``kind``; a line when none was printed for it within the interval."""
        self.totals[kind] = self.totals.get(kind, 0) + 1
        last = self._last_line.get(kind)
        if last is None or now - last >= self.interval_s:
            n = self._pending.pop(kind, 0) + 1
            self._last_line[kind] = now
            return self._line(kind, n, now - last if last is not None else None)
        self._pending[kind] = self._pending.get(kind, 0) + 1
        return None

    def flush(self, now: float, force: bool = False) -> list[str]:
        """Summary lines for kinds with events not yet reported and due (all of them if ``force``)."""
        lines = []
        for kind in list(self._pending):
            last = self._last_line[kind]
            if force or now - last >= self.interval_s:
                n = self._pending.pop(kind)
                self._last_line[kind] = now
                lines.append(self._line(kind, n, now - last))
        return lines

    def _line(self, kind: str, n: int, span_s: float | None) -> str:
        total = self.totals[kind]
        if span_s is None:
            return f"{self.who}: {self.what} ({kind}); further ones are summarised at most every {self.interval_s:g} s"
        return f"{self.who}: {n} x {self.what} ({kind}) in the last {span_s:.1f} s (total {total})"
