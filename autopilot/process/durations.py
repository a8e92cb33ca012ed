"""Duration and garbage-collector logs of the autopilot process (its report's latency,
turn and ``gc`` figures): cheap enough for the hot path, summarised at the end."""

from __future__ import annotations

import array
import gc
import time

import numpy as np

_clock = time.perf_counter


class DurationLog:
    """Durations [s] kept in a preallocated array (one indexed store per sample on the hot
    path; doubled when full); :meth:`summary` gives percentiles in ms."""

    def __init__(self, capacity: int = 1 << 16) -> None:
        self.cap = max(capacity, 16)
        self.buf = array.array("d", bytes(8 * self.cap))
        self.n = 0

    def add(self, dt_s: float) -> None:
        n = self.n
        if n == self.cap:
            self.buf.extend(array.array("d", bytes(8 * n)))
            self.cap *= 2
        self.buf[n] = dt_s
        self.n = n + 1

    def summary(self) -> dict:
        """{"n", "p50", "p99", "p99.9", "max"} [ms] (only "n" when empty)."""
        if not self.n:
            return {"n": 0}
        ms = np.frombuffer(self.buf, np.float64, self.n) * 1e3
        p50, p99, p999 = np.percentile(ms, (50, 99, 99.9))
        return {"n": self.n, "p50": float(p50), "p99": float(p99), "p99.9": float(p999), "max": float(ms.max())}


class GcWatch:
    """Garbage-collector pauses per generation (``gc.callbacks``), for the report."""

    def __init__(self) -> None:
        self.count = [0, 0, 0]
        self.max_s = [0.0, 0.0, 0.0]
        self.total_s = 0.0
        self._t0 = 0.0

    def __call__(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._t0 = _clock()
            return
        dt = _clock() - self._t0
        g = info["generation"]
        self.count[g] += 1
        self.total_s += dt
        if dt > self.max_s[g]:
            self.max_s[g] = dt

    def report(self) -> dict:
        return {"collections": self.count, "max_pause_ms": [round(x * 1e3, 4) for x in self.max_s],
                "total_ms": round(self.total_s * 1e3, 3), "frozen": gc.get_freeze_count()}


__all__ = ["DurationLog", "GcWatch"]
