"""A constant loop delay (sans-IO): each control flies at a known age, D after its state (issue 21, item 5).

A real-time simulator normally flies the newest actuator from the next tick on
(:meth:`sitl.simulator.SimulatorCore.advance_holding`), so the control's age is the round trip
rounded up to the simulator's tick: ``(⌈RTT/T⌉ − 1) T`` (:meth:`autopilot.link_monitor.LinkMonitor.loop_delay_s`).
On a slow serial line (115200 baud at 80–100 Hz: 5.9–7.0 ms of HIL_STATE and 8.1–9.2 ms of
HIL_ACTUATOR_CONTROLS on the wire, plus the relay) the round trip sits near a whole number of
periods, so the age jitters between one and two of them and the predictor's horizon
(:mod:`autopilot.predictor`) is right only half the time.

Here the simulator holds each control in a small queue keyed by the time_usec it echoes (the
time of the state it answers) and flies it exactly at ``time_usec + D``, ``D = n T``, whatever
its arrival time within its budget: the loop's delay is a constant the autopilot predicts over
(its ``LINK_DELAY_MS`` = D), as a fixed transport delay is in a Smith predictor
(O. J. M. Smith, *Chem. Eng. Prog.* 53, 1957), instead of a random one. The control of the
state at t_k flies over [t_k + D, t_k + D + T), so over the horizon's n periods the simulator
holds exactly the last n commands sent, which is what :func:`autopilot.predictor.predict`
integrates with.

A control that comes after its slot is flown at the next tick (late: older than D, counted);
one overtaken before its slot by a newer due one is never flown (counted). Nothing is read
from a clock: times are the frames' time_usec and the simulator's step time.
"""

from __future__ import annotations

from collections import deque

import numpy as np


class ControlQueue:
    """Controls waiting for their slot, oldest first; ``delay_us``: D [µs of simulation time], > 0."""

    def __init__(self, delay_us: int) -> None:
        if not delay_us > 0:
            raise ValueError("a loop delay must be > 0 µs")
        self.delay_us = int(delay_us)
        self._q: deque[tuple[int, np.ndarray]] = deque()
        self.flown_us = -1  # time_usec of the control flown now (-1: none yet)
        self.on_time = 0  # controls flown in their own slot, at age D exactly
        self.late = 0  # controls flown after their slot (they came too late for it)
        self.superseded = 0  # controls never flown: a newer one was due at the same tick

    def push(self, time_usec: int, controls: np.ndarray) -> None:
        """A control answering the state at ``time_usec`` [µs] arrived (stamps increase: the
        simulator takes only newer ones)."""
        self._q.append((int(time_usec), controls))

    def due(self, t_us: int) -> np.ndarray | None:
        """The tick that flies the period starting at ``t_us`` [µs]: the newest control whose
        slot has come (time_usec + D ≤ t_us), taken out with the older ones; None: none is
        due, the control flown goes on."""
        q, d = self._q, self.delay_us
        taken = None
        while q and q[0][0] + d <= t_us:
            if taken is not None:
                self.superseded += 1
            taken = q.popleft()
        if taken is None:
            return None
        self.flown_us = taken[0]
        if taken[0] + d == t_us:
            self.on_time += 1
        else:
            self.late += 1
        return taken[1]

    def __len__(self) -> int:
        return len(self._q)

    def report(self) -> dict:
        """What the queue did: D [ms], controls flown on time, late, superseded, still waiting."""
        return {
            "delay_ms": self.delay_us * 1e-3,
            "on_time": self.on_time,
            "late": self.late,
            "superseded": self.superseded,
            "waiting": len(self._q),
        }


def control_age_report(age_us: np.ndarray, period_us: int, bins: int = 8) -> dict:
    """Age of the actuator flown in each period (``age_us`` [µs], NaN before any arrived, left
    out): ms percentiles, mean, std, jitter (p99 − p50) and a histogram in whole periods
    (``bins`` values, then ``">=bins"``)."""
    a = age_us[np.isfinite(age_us)]
    if not a.size:
        return {"control_age_ms": None, "control_age_jitter_ms": None, "control_age_periods": {}}
    ms = a * 1e-3
    pct = {f"p{q}": float(np.percentile(ms, q)) for q in (50, 90, 99)}
    periods = np.minimum(a // period_us, bins).astype(np.int64)
    hist = np.bincount(periods, minlength=bins + 1)
    return {
        "control_age_ms": pct | {"max": float(ms.max()), "mean": float(ms.mean()), "std": float(ms.std())},
        "control_age_jitter_ms": pct["p99"] - pct["p50"],
        "control_age_periods": {(str(i) if i < bins else f">={bins}"): int(n) for i, n in enumerate(hist)},
    }
