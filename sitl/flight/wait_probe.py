"""``--wait auto``'s start-up measurement: a short ping-pong of the real frames with each waiting
policy, in the placement it would fly in (:mod:`sitl.link.wait`).

Two processes (the launcher and a ``fork`` of it: no interpreter start-up, nothing imported),
two connected non-blocking loopback UDP sockets, frames of the HIL link's sizes (signed when
the link is). ``block``: both wait in ``epoll`` for each datagram, as the shells' event loops
do, both pinned to one CPU (``fly``'s lockstep default); ``spin``: both poll with the shells'
own :class:`sitl.link.wait.Spinner` (falling back to ``epoll`` when a spin runs out), one
process on each of two CPUs. Interleaved rounds, the best of each; the faster policy flies.

Each side does a stand-in for its core's step between a datagram and its answer
(:func:`stand_in_step`: a write to every cache line of 256 KiB, ~6 µs warm), because what
spinning on two CPUs saves is not only the hand-over: a core that slept in ``epoll`` runs about
twice as long on waking (caches, TLB and predictors cold after the CPU idled or ran other work,
docs/performance.md "Why the cores cost more inside the processes"). With echo sides the probe
saw only the hand-over (block 22-26, spin 13-23 µs a round trip with both CPUs idle, a near tie
in one launch of six) and once chose block for a flight that spun at 74 µs a step against
173 µs blocking; with the stand-in the gap is 44-48 against 30-35 µs, and with the other CPU
busy the probe still chooses block (46-53 against 74-85 µs). ~2 × 0.15 s.
"""

from __future__ import annotations

import dataclasses
import os
import select
import socket
import time

import numpy as np

from sitl.link.wait import Spinner, Wait

#: Round trips per round, and rounds per policy (interleaved).
ROUND_TRIPS = 1500
ROUNDS = 2
WARM = 200
#: A side that hears nothing this long gives up (the probe never hangs a launch) [s].
TIMEOUT_S = 2.0
#: The stand-in core's working set [bytes] (the 256 KiB walk of bench --what cache: a core
#: step touches about as much, interpreter and compiled code included).
STAND_IN_BYTES = 256 * 1024
_LINE_INTS = 64 // 4   # int32 per 64-byte cache line


def stand_in_step(work: np.ndarray) -> None:
    """One stand-in core step: a write to each cache line of ``work`` (int32, STAND_IN_BYTES)."""
    work[::_LINE_INTS] += 1


def _recv(sock: socket.socket, ep, spinner: Spinner | None) -> bytes:
    if spinner is not None:
        try:
            return spinner.recvfrom(sock, 2048)[0]
        except BlockingIOError:
            pass
    while True:
        if not ep.poll(TIMEOUT_S):
            raise TimeoutError("wait probe: the other side went silent")
        if spinner is not None:
            spinner.begin()  # a wake-up through the loop: a new turn, as the shells do
        try:
            return sock.recvfrom(2048)[0]
        except BlockingIOError:
            continue


def pingpong(policy: Wait, n: int, size_ab: int, size_ba: int, cpu_a: int, cpu_b: int) -> float:
    """µs per round trip of ``n`` round trips (after WARM), ``policy`` on both sides, each side
    a :func:`stand_in_step` per datagram; CPUs -1: not pinned. The parent's affinity is
    restored afterwards."""
    a, b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    a.bind(("127.0.0.1", 0))
    b.bind(("127.0.0.1", 0))
    a.connect(b.getsockname())
    b.connect(a.getsockname())
    a.setblocking(False)
    b.setblocking(False)
    pa, pb = b"\x55" * size_ab, b"\x55" * size_ba
    spin = policy is Wait.SPIN
    work = np.zeros(STAND_IN_BYTES // 4, np.int32)
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        try:
            if cpu_b >= 0:
                os.sched_setaffinity(0, {cpu_b})
            ep = select.epoll()
            ep.register(b.fileno(), select.EPOLLIN)
            sp = Spinner() if spin else None
            for _ in range(n + WARM):
                _recv(b, ep, sp)
                stand_in_step(work)
                b.send(pb)
        finally:
            os._exit(0)
    old = os.sched_getaffinity(0)
    try:
        if cpu_a >= 0:
            os.sched_setaffinity(0, {cpu_a})
        ep = select.epoll()
        ep.register(a.fileno(), select.EPOLLIN)
        sp = Spinner() if spin else None
        for _ in range(WARM):
            a.send(pa)
            _recv(a, ep, sp)
            stand_in_step(work)
        t0 = time.perf_counter()
        for _ in range(n):
            a.send(pa)
            _recv(a, ep, sp)
            stand_in_step(work)
        w = time.perf_counter() - t0
    finally:
        os.sched_setaffinity(0, old)
        os.waitpid(pid, 0)
        a.close()
        b.close()
    return w / n * 1e6


def choose(
    block_cpus: tuple[int, int],
    spin_cpus: tuple[int, int],
    size_ab: int,
    size_ba: int,
    n: int = ROUND_TRIPS,
    rounds: int = ROUNDS,
) -> dict:
    """Measure both policies (interleaved rounds, best of each) in their placements: CPUs of
    (simulator, autopilot), -1 not pinned. Returns µs per round trip of each and the faster."""
    best = {Wait.BLOCK: float("inf"), Wait.SPIN: float("inf")}
    t0 = time.perf_counter()
    for _ in range(rounds):
        for policy, cpus in ((Wait.BLOCK, block_cpus), (Wait.SPIN, spin_cpus)):
            best[policy] = min(best[policy], pingpong(policy, n, size_ab, size_ba, *cpus))
    chose = Wait.SPIN if best[Wait.SPIN] < best[Wait.BLOCK] else Wait.BLOCK
    return {
        "block_us": best[Wait.BLOCK],
        "spin_us": best[Wait.SPIN],
        "chose": chose.value,
        "probe_seconds": time.perf_counter() - t0,
        "round_trips": n,
        "frame_bytes": [size_ab, size_ba],
    }


@dataclasses.dataclass(frozen=True)
class WaitPlan:
    """How a two-process flight waits and where its processes run: ``policy`` (block or
    spin, never auto) for both children, their CPUs (None: not pinned), the placement as the
    summary's ``cpu_pinning`` says it, why (``note``) and the probe's figures (auto)."""

    policy: Wait
    sim_cpu: int | None
    ap_cpu: int | None
    pinning: str
    note: str
    probe: dict | None = None

    def report(self, asked: Wait) -> dict:
        return {
            "asked": asked.value,
            "policy": self.policy.value,
            "note": self.note,
            "cpus": {"simulator": self.sim_cpu, "autopilot": self.ap_cpu},
            "probe": self.probe,
        }


def _two_idlest(sample_s: float = 0.1) -> tuple[list[int], dict[int, float]]:
    """The CPUs this process may use, idlest first over ``sample_s``, and each one's idle
    fraction (the launcher's /proc/stat sample; ties to the highest-numbered, as choose_cpu)."""
    from sitl.flight.launcher import _cpu_idle_ticks

    allowed = sorted(os.sched_getaffinity(0))
    a, t0 = _cpu_idle_ticks(), time.monotonic()
    time.sleep(sample_s)
    b, dt = _cpu_idle_ticks(), time.monotonic() - t0
    hz = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    # jiffies are coarse (a tick of 1/HZ): 11 in a 0.1 s window read 110 %, so at most all of it
    idle = {c: min((b[c] - a[c]) / (hz * dt), 1.0) for c in allowed if c in a and c in b}
    return sorted(allowed, key=lambda c: (-idle.get(c, -1.0), -c)), idle


def resolve_wait(
    wait: Wait | str,
    pin_cpu: int | str | None,
    realtime: bool,
    frame_bytes: tuple[int, int],
    probe=choose,
    relayed: bool = False,
) -> WaitPlan:
    """The waiting policy and placement of a two-process flight for ``--wait`` and ``--pin-cpu``.

    ``block`` (or real time, which always blocks): today's placement
    (:func:`sitl.flight.launcher.resolve_pin`: lockstep pinned to the idlest CPU). ``spin``
    with ``--pin-cpu auto``: the simulator on the idlest CPU, the autopilot on the next one;
    with one CPU to use, or ``--pin-cpu N`` (both on one CPU: a spinning side would only hold
    the CPU the other needs), it blocks, and says so; with ``--pin-cpu none`` it spins where
    the scheduler puts them. ``auto``: :func:`choose` between block in block's placement and
    spin in spin's (``probe``: the measurement, replaceable in tests); the faster flies.
    ``relayed``: a relay process carries each datagram (a fault-injecting relay, a pty line):
    it shares the simulator's CPU, which a spinning simulator would hold, so it blocks."""
    from sitl.flight.launcher import resolve_pin

    wait = Wait(wait)
    if realtime or relayed or wait is Wait.BLOCK or not hasattr(os, "sched_getaffinity") or isinstance(pin_cpu, int):
        cpu, pinning = resolve_pin(pin_cpu, realtime)
        note = "block"
        if realtime and wait is not Wait.BLOCK:
            note = "real time always blocks (spinning only burns a CPU between ticks)"
        elif relayed and wait is not Wait.BLOCK:
            note = "a relay carries each datagram on the simulator's CPU, which spinning would hold: blocking"
        elif isinstance(pin_cpu, int) and wait is not Wait.BLOCK:
            note = (
                f"--pin-cpu {pin_cpu} puts both on one CPU, where spinning holds the CPU the other side needs: blocking"
            )
        return WaitPlan(Wait.BLOCK, cpu, cpu, pinning, note)
    if pin_cpu is None or pin_cpu == "none":
        if wait is Wait.SPIN:
            return WaitPlan(Wait.SPIN, None, None, "not pinned", "spin (not pinned: where the scheduler puts them)")
        try:
            r = probe((-1, -1), (-1, -1), *frame_bytes)
        except (OSError, TimeoutError) as exc:
            return WaitPlan(Wait.BLOCK, None, None, "not pinned", f"block (the probe failed: {exc})")
        w = Wait(r["chose"])
        return WaitPlan(w, None, None, "not pinned", f"{w.value} ({_figures(r)}; not pinned)", r)
    order, idle = _two_idlest()
    one = f"pinned to CPU {order[0]} (auto: idlest of {sorted(order)})"
    if len(order) < 2:
        return WaitPlan(Wait.BLOCK, order[0], order[0], one, "spin needs two CPUs and one may be used: blocking")
    a, b = order[0], order[1]
    two = f"simulator on CPU {a}, autopilot on CPU {b} (two CPUs, idle {idle.get(a, 0):.0%} / {idle.get(b, 0):.0%})"
    if wait is Wait.SPIN:
        busy = "" if idle.get(b, 0.0) >= 0.5 else f"; CPU {b} is busy ({idle.get(b, 0):.0%} idle): spinning competes"
        return WaitPlan(Wait.SPIN, a, b, two, f"spin{busy}")
    try:
        r = probe((a, a), (a, b), *frame_bytes)
    except (OSError, TimeoutError) as exc:  # no fork, no sockets, a side silent: today's policy
        return WaitPlan(Wait.BLOCK, a, a, one, f"block (the probe failed: {exc})")
    if r["chose"] == "spin":
        return WaitPlan(Wait.SPIN, a, b, two, f"spin ({_figures(r)})", r)
    return WaitPlan(Wait.BLOCK, a, a, one, f"block ({_figures(r)})", r)


def _figures(r: dict) -> str:
    return (
        f"ping-pong of the link's frames with a stand-in step: block {r['block_us']:.1f} µs, "
        f"spin {r['spin_us']:.1f} µs per round trip, {r['probe_seconds']:.1f} s"
    )


__all__ = ["ROUNDS", "ROUND_TRIPS", "STAND_IN_BYTES", "WaitPlan", "choose", "pingpong", "resolve_wait", "stand_in_step"]
