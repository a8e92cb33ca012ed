"""Gaps in the autopilot's reply stream of a real-time flight (sans-IO: steps, no clock).

A real-time simulator flies on through a silent autopilot (a crash, a restart, a cable
unplugged): each tick holds the last actuator (:meth:`sitl.simulator.SimulatorCore.advance_holding`).
A single late reply holds a period or two; a peer that went away holds hundreds. This
records every run of at least :data:`GAP_MIN_S` of simulated time between two actuators
taken, with the periods flown on the held one, so a flight that rode through a reboot says
so (``sim_report.json`` ``peer_gaps``; ``fly --json`` carries the report).

A gap starts at the step in which the last actuator before it was taken and ends at the
step in which the next one was (the returning peer's first reply); one still open when the
flight ends (the peer never came back: the peer timeout ended the flight) is reported
``open``.
"""

from __future__ import annotations

#: Shortest silence reported as a gap [s of simulated time]: longer than a run of late replies
#: the simulator's own stalls make (a stall past ``max_catchup_s``, 20 ms, re-bases the clock
#: instead of flying held periods), shorter than a restart onto the warm standby (58 ms measured
#: on a quiet machine, 0.2 s at load 6-13) and the autopilot's stale-stream timeout (0.5 s).
GAP_MIN_S = 0.03
#: Gaps listed at most (the rest are counted): a flapping link cannot grow the report.
GAPS_LISTED = 100


class PeerGaps:
    """Runs of held periods between two actuators taken (``period_us``: the control period [µs])."""

    def __init__(self, period_us: int, min_s: float = GAP_MIN_S) -> None:
        self.period_us = period_us
        self.min_steps = max(1, round(min_s * 1e6 / period_us))
        self.taken_k = -1  # step in which the last actuator was taken (-1: none yet)
        self.taken_held = 0  # the core's held count then
        self.gaps: list[tuple[int, int, int]] = []  # (start step, end step, held periods)
        self.count = 0

    def taken(self, k: int, held: int) -> None:
        """An actuator was taken during step ``k``; ``held``: periods flown held so far."""
        if self.taken_k >= 0 and k - self.taken_k >= self.min_steps:
            self.count += 1
            if len(self.gaps) < GAPS_LISTED:
                self.gaps.append((self.taken_k, k, held - self.taken_held))
        self.taken_k, self.taken_held = k, held

    def silent(self, k: int) -> bool:
        """A gap is open at step ``k``: the peer has been silent at least :data:`GAP_MIN_S`."""
        return self.taken_k >= 0 and k - self.taken_k >= self.min_steps

    def report(self, k: int, held: int) -> dict:
        """``peer_gaps`` (start, end, duration [s], held periods, open) and their number, at step ``k``."""
        T = self.period_us * 1e-6
        rows = [(a, b, n, False) for a, b, n in self.gaps]
        count = self.count
        if self.silent(k):  # silent to the end
            count += 1
            rows.append((self.taken_k, k, held - self.taken_held, True))
        return {
            "peer_gaps": [
                {"start_s": a * T, "end_s": b * T, "duration_s": (b - a) * T, "held_steps": n, "open": o}
                for a, b, n, o in rows
            ],
            "peer_gaps_count": count,
            "peer_gap_min_s": self.min_steps * T,
        }


__all__ = ["GAP_MIN_S", "GAPS_LISTED", "PeerGaps"]
