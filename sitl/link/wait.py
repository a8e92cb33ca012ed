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
import resource
import signal
import sys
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


#: SCHED_FIFO priority of a real-time flight's autopilot (``fly --sched``): above every
#: SCHED_OTHER task whatever its niceness, below the kernel's threaded interrupts (50) and
#: PX4's own MAVLink task (SCHED_PRIORITY_DEFAULT, 50: PX4 v1.14
#: platforms/common/include/px4_platform_common/tasks.h; src/modules/mavlink/mavlink_main.cpp).
FIFO_PRIORITY = 10
#: RLIMIT_RTTIME of a SCHED_FIFO process [µs of CPU without a blocking call]: at the soft
#: limit SIGXCPU drops it back to SCHED_OTHER (:func:`set_fifo`), at the hard one the kernel
#: kills it. Real-time scheduling is not throttled on every machine
#: (``/proc/sys/kernel/sched_rt_runtime_us`` = -1 or the whole period): a FIFO process
#: that never blocks would own its CPU. A real-time autopilot blocks every period (1 ms).
RT_WATCHDOG_US = (200_000, 2_000_000)


#: ``fly --sched`` choices: who runs SCHED_FIFO in a real-time flight.
SCHED_CHOICES = {"auto": ("autopilot", "sim"), "fifo": ("autopilot", "sim"), "fifo-autopilot": ("autopilot",),
                 "nice": ()}


def resolve_sched(sched: str, realtime: bool) -> dict[str, int]:
    """``fly --sched``: {process: SCHED_FIFO priority} for the processes to run FIFO (the others
    keep ``--nice``). ``auto`` (default): both, at :data:`FIFO_PRIORITY`, in real time, and
    nothing in lockstep; ``fifo``: the same, refused in lockstep (ValueError: a spinning
    lockstep process at SCHED_FIFO would own its CPU); ``fifo-autopilot``: the autopilot only;
    ``nice``: neither. A FIFO simulator sleeps to its ticks on a timerfd
    (:mod:`sitl.link.deadline`), not in the yielding loop of its last 1.5 ms, which at
    SCHED_FIFO would take a CPU from everything else."""
    sched = str(sched).strip().lower()
    if sched not in SCHED_CHOICES:
        raise ValueError(f"--sched {sched!r}: expected one of {', '.join(SCHED_CHOICES)}")
    if sched.startswith("fifo") and not realtime:
        raise ValueError(f"--sched {sched} is for real time (--real-time): a lockstep process may spin on its socket "
                         "(--wait), and at SCHED_FIFO it would own its CPU")
    return {who: FIFO_PRIORITY for who in SCHED_CHOICES[sched]} if realtime else {}


def _fifo_watchdog(signum, frame) -> None:
    global fifo_demoted
    fifo_demoted += 1
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass
    print(f"{_fifo_who}: warning: ran {RT_WATCHDOG_US[0] / 1e3:g} ms of CPU without blocking at SCHED_FIFO: "
          f"back to SCHED_OTHER (nice {os.getpriority(os.PRIO_PROCESS, 0)})", file=sys.stderr, flush=True)


_fifo_who = "process"
#: Times the watchdog dropped this process back to SCHED_OTHER (its report says so).
fifo_demoted = 0


def set_fifo(priority: int | None, who: str) -> dict:
    """Run this process's main thread SCHED_FIFO at ``priority`` (None: leave it), as PX4 on
    Linux spawns its tasks, falling back to what it has when the kernel refuses (PX4 v1.14
    platforms/posix/src/px4/common/tasks.cpp, px4_task_spawn_cmd: SCHED_FIFO, and on EPERM
    the default attributes). Other threads keep theirs. Under a watchdog
    (:data:`RT_WATCHDOG_US`). Returns what it runs at, from the kernel
    (``{"policy": "fifo"|"other", "priority", "nice", "note"?}``); says it in one line."""
    global _fifo_who
    note = None
    if priority is not None and hasattr(os, "sched_setscheduler"):
        _fifo_who = who
        try:
            if hasattr(resource, "RLIMIT_RTTIME"):
                resource.setrlimit(resource.RLIMIT_RTTIME, RT_WATCHDOG_US)
                signal.signal(signal.SIGXCPU, _fifo_watchdog)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (OSError, ValueError) as exc:
            note = f"SCHED_FIFO {priority} refused ({exc.strerror if isinstance(exc, OSError) else exc})"
    got = sched_now()
    if priority is not None:
        if note is not None:
            got["note"] = note
        print(f"{who}: scheduling {describe_sched(got)}", file=sys.stderr, flush=True)
    return got


def sched_now(pid: int = 0) -> dict:
    """The scheduling policy, real-time priority and niceness of ``pid`` (0: this thread)."""
    if not hasattr(os, "sched_getscheduler"):
        return {"policy": "other", "priority": 0, "nice": 0}
    policy = os.sched_getscheduler(pid)
    return {"policy": {os.SCHED_FIFO: "fifo", os.SCHED_RR: "rr"}.get(policy, "other"),
            "priority": os.sched_getparam(pid).sched_priority, "nice": os.getpriority(os.PRIO_PROCESS, pid)}


def describe_sched(s: dict) -> str:
    """``SCHED_FIFO 10`` or ``nice -10`` (and why not FIFO, when asked and refused)."""
    what = f"SCHED_FIFO {s['priority']}" if s["policy"] == "fifo" else f"nice {s['nice']}"
    return what + (f" ({s['note']}: other work on the machine can delay the loop)" if s.get("note") else "")


__all__ = ["ADAPT_WAITS", "FIFO_PRIORITY", "RT_WATCHDOG_US", "SCHED_CHOICES", "SPIN_S", "SPIN_TURN_S", "Spinner",
           "Wait", "describe_sched", "parse_wait", "pin_to_cpu", "resolve_sched", "sched_now", "set_fifo"]
