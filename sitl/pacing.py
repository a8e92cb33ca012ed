"""When the simulator core wants to be woken (sans-IO): the lockstep re-send and the real-time tick.

The policy the simulator shell (:mod:`sitl.process`) used to keep in its loops, as state the
core owns and times it is given (aioquic's ``get_timer`` / ``handle_timer(now)``): the core
asks :class:`Pacer` for its next deadline and what a wake-up at ``now`` means. ``now`` is
the shell's clock [s] (any monotonic clock: ``time.perf_counter`` in the process, literal
times in a test or the in-memory link); nothing here reads one.

* Lockstep: the state of the current step is re-sent every ``resend_s`` while its reply has
  not come (a late-starting autopilot still gets it; the autopilot answers repeats
  idempotently); each reply taken re-arms the re-send.
* Real time, before the clock starts: the state is re-sent every ``min(resend_s, 50 ms)``;
  the clock starts with the first actuator taken (an autopilot that starts slowly never
  begins the flight behind a backlog of ticks): the then-current state is sent again and
  step k0 is simulated time k0 T at that instant.
* Real time, running: tick k is due at ``t0 + (k − k0 + 1) T / speed``. A tick handled late
  by more than ``max_catchup_s`` (the process was not scheduled: a suspended or starved
  process) re-bases the clock, ``t0`` += lateness (a "slip", counted, its length summed);
  a smaller lateness is flown back to back (each tick more than one period late is a
  catch-up tick), as a real vehicle's time does not stop. ``skip_superseded``: a byte
  stream (serial) whose frames take wire time, where a catch-up tick whose successor is
  already due sends no state (each frame holds the line bytes × 10 / baud, and a backlog
  of superseded states would make the newest one late by all of them).
"""

from __future__ import annotations

import array
import math
from dataclasses import dataclass

import numpy as np

#: Real time before the first actuator: the longest wait between two sends of the state [s].
STARTUP_RESEND_S = 0.05


@dataclass(frozen=True)
class Pacing:
    """How the simulator core meets the wall clock (see the module docstring).

    ``speed``: real-time speed factor (like PX4_SIM_SPEED_FACTOR) [-]; ``max_catchup_s``:
    real time, the longest stall flown back to back before the clock re-bases [s];
    ``resend_s``: lockstep, the re-send period of an unanswered state [s];
    ``skip_superseded``: real time over a byte stream, a catch-up tick whose successor is
    already due sends no state.
    """

    speed: float = 1.0
    max_catchup_s: float = 0.02
    resend_s: float = 0.5
    skip_superseded: bool = False

    def __post_init__(self) -> None:
        if not (self.speed > 0 and self.max_catchup_s >= 0 and self.resend_s > 0):
            raise ValueError("speed and resend_s must be > 0, max_catchup_s >= 0")


class Pacer:
    """The re-send timer and the real-time tick clock of one flight (state, no clock).

    Times [s] are on the clock the caller gives; ``period_us``: the control period [µs].
    """

    def __init__(self, period_us: int, pacing: Pacing, lockstep: bool) -> None:
        self.pacing = pacing
        self.lockstep = lockstep
        self.period_s = period_us * 1e-6
        self.period_wall = self.period_s / pacing.speed
        self.resend_every = pacing.resend_s if lockstep else min(pacing.resend_s, STARTUP_RESEND_S)
        self.resend_at: float | None = None   # when the unanswered state goes out again
        self.resends = 0
        self.started_s = math.nan    # real time: when the clock started (before any slip) [s]
        self.t0 = math.nan           # real time: when simulated k0 T was (re-based by slips) [s]
        self.k0 = 0
        self.lateness_s = array.array("d")   # real time: each tick's lateness [s] (8 bytes a tick)
        self.slips = 0
        self.slipped_s = 0.0
        self.catchup_ticks = 0
        self.states_skipped = 0

    @property
    def started(self) -> bool:
        """Real time: the clock runs (lockstep: never; its time moves with the replies)."""
        return not math.isnan(self.t0)

    def sent(self, now: float) -> None:
        """The state was (re-)sent at ``now``, or a reply moved the flight on: re-arm the re-send."""
        self.resend_at = now + self.resend_every

    def start(self, now: float, k: int) -> None:
        """Real time: the clock starts at ``now`` with step ``k``; no re-sends from now on."""
        self.started_s = self.t0 = now
        self.k0 = k
        self.resend_at = None

    def deadline(self, k: int) -> float:
        """Real time: when the tick that flies step ``k`` is due [s]."""
        return self.t0 + (k - self.k0 + 1) * self.period_wall

    def tick(self, now: float, deadline: float) -> None:
        """Real time: book the tick due at ``deadline`` handled at ``now`` (lateness, slip or catch-up)."""
        late = now - deadline
        self.lateness_s.append(late)
        if late > self.pacing.max_catchup_s:
            self.t0 += late                    # a stall: re-base (the slip shows in the drift)
            self.slips += 1
            self.slipped_s += late
        elif late > self.period_wall:
            self.catchup_ticks += 1

    def sim_ns(self, now: float) -> int | None:
        """Real time: the simulation clock at ``now`` [ns] on the line the ticks are scheduled
        on, k0 T + (now − t0) × speed (re-based with each slip); None before the clock starts."""
        if not self.started:
            return None
        return int(round((self.k0 * self.period_s + (now - self.t0) * self.pacing.speed) * 1e9))

    def report(self) -> dict:
        """Real time: slips, catch-up, skipped states and tick lateness [ms]: percentiles, max and
        the last tick's (``last``: the flight's drift from the wall clock at its end is the time
        slipped plus this, nothing else; how late the last tick ran is the machine's, not the clock's)."""
        r = {"speed": self.pacing.speed, "slips": self.slips, "states_skipped": self.states_skipped,
             "catchup_ticks": self.catchup_ticks, "max_catchup_s": self.pacing.max_catchup_s,
             "slipped_ms": self.slipped_s * 1e3}
        if self.lateness_s:
            lat = np.array(self.lateness_s) * 1e3
            r["lateness_ms"] = ({f"p{q}": float(np.percentile(lat, q)) for q in (50, 90, 99, 99.9)}
                                | {"max": float(lat.max()), "last": float(lat[-1])})
        return r


__all__ = ["Pacing", "Pacer", "STARTUP_RESEND_S"]
