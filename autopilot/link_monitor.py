"""What the autopilot measures of its HIL link (sans-IO; issue 10, item 3).

MAVLink's TIMESYNC exchange, as PX4 runs it with its simulator: the autopilot sends
TIMESYNC(tc1 = 0, ts1 = its clock [ns]) and the simulator answers at once with
TIMESYNC(tc1 = its simulation clock [ns], ts1 echoed). Each answer gives

* the round trip RTT = now − ts1 on the autopilot's clock (through every relay, serial
  line or network in between, both ways);
* the simulation clock at the midpoint, tc1 ↔ (ts1 + now) / 2, from which the rate of
  simulation time to the autopilot's clock (``--speed`` of a real-time simulator) and the
  offset between the two clocks follow (fitted from the first answer on, so one late
  answer moves neither much).

With the offset, each HIL_STATE's age on arrival (its time_usec against the simulation
clock mapped from the arrival time) is the uplink delay. The loop delay the predictor
needs is the RTT in simulation time, rounded up to the simulator's next tick
(:meth:`LinkMonitor.loop_delay_s`).
"""

from __future__ import annotations

import math

import numpy as np

#: TIMESYNC requests per second of the autopilot's clock (PX4 sends 10 Hz on a fresh link).
TIMESYNC_RATE_HZ = 10.0
#: The first requests go out 10× as often, so the loop delay is known within tens of
#: milliseconds of the first state (the law flies unpredicted until then).
FAST_REQUESTS = 10
#: Answers with a round trip beyond this are ignored (a request lost and answered late).
RTT_MAX_S = 1.0
#: RTT samples the loop-delay estimate is taken over (the median: robust to one late answer).
WINDOW = 31


class LinkMonitor:
    """TIMESYNC client and link statistics; the shell's clock comes in as ``now`` [s]."""

    def __init__(self, rate_hz: float = TIMESYNC_RATE_HZ) -> None:
        """``rate_hz``: TIMESYNC requests per second (0: none, the link is not measured)."""
        if not rate_hz >= 0:
            raise ValueError("TIMESYNC rate must be >= 0")
        self.interval_s = 1.0 / rate_hz if rate_hz > 0 else None
        self.next_request_s: float | None = None
        self.rtt_s: list[float] = []           # every accepted round trip [s of the autopilot clock]
        self.state_age_s: list[float] = []     # uplink age of each state on arrival [s of sim time]
        self.requests = 0
        self.ignored = 0                       # answers to no request of ours, or too late
        self._first: tuple[float, float] | None = None   # (autopilot mid [s], sim clock [s]) of answer 1
        self.speed = 1.0                       # d(sim time)/d(autopilot clock)
        self.offset_s: float | None = None     # sim clock − speed × autopilot clock [s]

    def request_due(self, now: float) -> int | None:
        """ts1 [ns] of a TIMESYNC request to send now, or None when none is due."""
        if self.interval_s is None or self.next_request_s is not None and now < self.next_request_s:
            return None
        fast = self.requests < FAST_REQUESTS
        self.next_request_s = now + (0.1 * self.interval_s if fast else self.interval_s)
        self.requests += 1
        return int(round(now * 1e9))

    def on_answer(self, tc1_ns: float, ts1_ns: float, now: float) -> bool:
        """Take a TIMESYNC answer; False when it answers no recent request (ignored)."""
        sent = ts1_ns * 1e-9
        rtt = now - sent
        if tc1_ns == 0 or not (0.0 <= rtt <= RTT_MAX_S):
            self.ignored += 1
            return False
        self.rtt_s.append(rtt)
        mid = 0.5 * (sent + now)
        sim = tc1_ns * 1e-9
        if self._first is None:
            self._first = (mid, sim)
        elif mid - self._first[0] > 1.0:
            self.speed = max((sim - self._first[1]) / (mid - self._first[0]), 1e-6)
        self.offset_s = sim - self.speed * mid
        return True

    def on_state(self, time_usec: int, now: float) -> None:
        """A HIL_STATE arrived at ``now``: book its uplink age once the clocks are related."""
        if self.offset_s is not None:
            self.state_age_s.append(self.offset_s + self.speed * now - time_usec * 1e-6)

    def loop_delay_s(self, period_s: float) -> float | None:
        """Loop delay D [s of simulation time] from the median RTT of the last answers, or
        None before the first: a reply sent at RTT after its state's tick takes effect in
        the period that starts at the last tick before it arrives, so D = (⌈RTT/T⌉ − 1) T."""
        if not self.rtt_s:
            return None
        rtt = float(np.median(self.rtt_s[-WINDOW:])) * self.speed
        return max(math.ceil(rtt / period_s - 1e-9) - 1, 0) * period_s

    def report(self) -> dict:
        """RTT and uplink-age percentiles [ms], jitter (p99 − p50), clock rate and counts."""
        def pct(xs: list[float]) -> dict:
            if not xs:
                return {}
            a = np.asarray(xs) * 1e3
            p50, p99 = np.percentile(a, 50), np.percentile(a, 99)
            return {"p50": float(p50), "p99": float(p99), "max": float(a.max()),
                    "jitter": float(p99 - p50), "n": int(a.size)}

        return {"timesync_requests": self.requests, "timesync_answers": len(self.rtt_s),
                "timesync_ignored": self.ignored, "rtt_ms": pct(self.rtt_s),
                "state_age_ms": pct(self.state_age_s), "sim_clock_rate": self.speed}
