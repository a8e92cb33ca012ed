"""How a lockstep shell waits for the other side's datagram (issue 20): the waiting policy.

``block`` (the default): the reader callback reads one datagram and returns to the event
loop, which sleeps in ``epoll_wait`` until the next one; each hand-over is a wake-up through
the scheduler. ``spin``: after answering, the callback polls the non-blocking socket (or
serial device: anything whose ``recvfrom`` raises ``BlockingIOError`` when empty) for up to
:data:`SPIN_S` before it returns to the loop, and answers what comes in that time itself;
it hands the loop back after at most :data:`SPIN_TURN_S` of such a chain (timers, the
watchdog and ground-station turns wait no longer than that). Spinning only pays when the
other process runs on another CPU meanwhile (the launcher places them so,
:func:`sitl.flight.launcher.resolve_placement`); on a shared CPU it takes the other side's
time. ``auto``: the launcher measures both with a short ping-pong of the real frames
(:mod:`sitl.flight.wait_probe`) and passes the faster on. Real time always blocks: its
waits are a period long, and spinning there only burns a CPU.

The policy changes when a datagram is read, never what is computed: a lockstep flight is
bit-identical under either (tested).
"""

from __future__ import annotations

import enum
import os
import time

_clock = time.perf_counter

#: How long a spinning side polls for the next datagram before it goes back to the event loop
#: (which then blocks) [s]. The other side's step is 10-40 µs here, the hand-over across two
#: CPUs ~5-10 µs: 200 µs covers a step with room for a preemption, and bounds what a lost
#: datagram (or the end of a flight) costs in burnt CPU.
SPIN_S = 200e-6
#: Longest a reader callback answers datagrams it spun for before the event loop gets a turn
#: [s] (timers, signals, ground-station work between two HIL datagrams, as with ``block``).
SPIN_TURN_S = 2e-3
#: ``adaptive``: waits spun before it decides whether spinning pays.
ADAPT_WAITS = 1000


class Wait(enum.Enum):
    """The waiting policy of a lockstep shell (module docstring)."""

    BLOCK = "block"
    SPIN = "spin"
    AUTO = "auto"


class Spinner:
    """Polls a non-blocking socket for the next datagram, bounded (a shell's reader callback
    calls :meth:`begin` when it wakes, then :meth:`recvfrom` for each further datagram).

    ``adaptive`` (a process started with ``--wait auto`` on its own, without the launcher's
    probe): spin for the first :data:`ADAPT_WAITS` waits, then keep spinning only if most of
    them found their datagram (a peer sharing this CPU cannot answer while we spin: those
    spins run out) and block from then on otherwise; :attr:`chose` says which."""

    def __init__(self, spin_s: float = SPIN_S, turn_s: float = SPIN_TURN_S, adaptive: bool = False) -> None:
        self.spin_s = spin_s
        self.turn_s = turn_s
        self.turn_end = 0.0
        self.hits = 0  # datagrams a spin found (hand-overs without the scheduler)
        self.misses = 0  # spins that ran out (back to the loop, which blocks)
        self.turns_cut = 0  # chains ended by SPIN_TURN_S (the loop's turn)
        self.adaptive = adaptive
        self.on = True
        self.chose: str | None = None if adaptive else "spin"

    def begin(self) -> None:
        """A reader callback starts: its chain may run until ``turn_s`` from now."""
        self.turn_end = _clock() + self.turn_s

    def recvfrom(self, sock, bufsize: int):
        """The next datagram of ``sock`` if one comes within ``spin_s`` (and the turn lasts);
        else ``BlockingIOError`` (the caller returns to the loop). Other errors propagate."""
        if not self.on:
            raise BlockingIOError
        now = _clock()
        end = min(now + self.spin_s, self.turn_end)
        if now >= self.turn_end:
            self.turns_cut += 1
            raise BlockingIOError
        recv = sock.recvfrom
        while True:
            try:
                got = recv(bufsize)
            except BlockingIOError:
                if _clock() >= end:
                    if end == self.turn_end:
                        self.turns_cut += 1
                    else:
                        self.misses += 1
                        if self.adaptive and self.chose is None:
                            self._decide()
                    raise
                continue
            self.hits += 1
            if self.adaptive and self.chose is None:
                self._decide()
            return got

    def _decide(self) -> None:
        if self.hits + self.misses >= ADAPT_WAITS:
            self.chose = "spin" if self.hits > self.misses else "block"
            self.on = self.chose == "spin"

    def report(self) -> dict:
        return {
            "spin_us": self.spin_s * 1e6,
            "turn_ms": self.turn_s * 1e3,
            "spin_hits": self.hits,
            "spin_misses": self.misses,
            "turns_cut": self.turns_cut,
            "chose": self.chose,
        }


def parse_wait(value: str | Wait) -> Wait:
    """``--wait`` (block, spin, auto) as a :class:`Wait`; ValueError otherwise."""
    return value if isinstance(value, Wait) else Wait(str(value).strip().lower())


def pin_to_cpu(cpu: int | None) -> None:
    """Pin every thread of this process to ``cpu`` (None: leave it): the launcher's lockstep
    placement, taken after the warm-up so that a first run's two compiles use two CPUs
    (pinned from the start, both compiled on one). Linux's affinity is per thread, hence
    each task of ``/proc/self/task``; elsewhere the calling thread's."""
    if cpu is None or not hasattr(os, "sched_setaffinity"):
        return
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    for tid in tids:
        try:
            os.sched_setaffinity(tid, {cpu})
        except OSError:   # a thread that ended meanwhile
            pass


__all__ = ["ADAPT_WAITS", "SPIN_S", "SPIN_TURN_S", "Spinner", "Wait", "parse_wait", "pin_to_cpu"]
