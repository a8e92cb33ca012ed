"""Why the cores cost more inside the two processes than in memory (issue 20): the same two
cores stepped in memory, each core's call timed as the processes time it, with what a
lockstep hand-over puts between two calls of one core emulated in between.

``saucer-sitl bench --what cache``. Variants, interleaved (each a fresh pair of cores, warmed
200 steps, then ``steps`` timed):

* ``warm``: nothing between the calls (``bench --what breakdown``'s loop);
* ``sweep N KiB``: a walk over N KiB (one write per 64-byte line) before each core's call,
  as the other process's step, its shell and the kernel's UDP path evict this core's lines
  when both run on one CPU (L1d 32 KiB, L2 512 KiB per core on this EPYC; its L3 is shared);
* ``busy``: 50 µs of a busy wait on the clock before each call (time passes, the thread
  stays on the CPU: what a spinning side does while the other computes);
* ``sleep``: a 50 µs ``select`` timeout before each call: the thread leaves the CPU (which
  idles, or runs other work) and comes back, as on a blocking hand-over, without the peer.
  Here an idle CPU halts the virtual CPU (no cpuidle driver: HLT, a VM exit to the
  Firecracker host, which may run other work on the physical core meanwhile).

No hardware counters in this VM (``perf stat -e cycles`` says ``<not supported>``: only
software events); these controlled experiments stand in for them.
"""

from __future__ import annotations

import dataclasses
import select
import statistics
import time

import numpy as np

#: Sizes [KiB] of the memory walk between two calls (0: none).
SWEEP_KIB = (16, 256, 1024, 8192)
LINE = 64


def bench_cache(sc, repeat: int, steps: int = 3000, sweep_kib=SWEEP_KIB, sleep_s: float = 50e-6) -> dict:
    """µs per call of each core (simulator: receive + its next frame; autopilot: receive), per
    variant (module docstring), median over ``repeat`` interleaved runs: wall time
    (``perf_counter``, what the processes' ``core_seconds`` measure) and this thread's CPU time
    (``thread_time``: without the preemptions a loaded machine adds; each pair of readings
    costs ~0.3 µs); ``over_warm`` / ``cpu_over_warm``: both cores' sum over the warm loop's."""
    from autopilot.controller import ControllerParams
    from autopilot.core import AutopilotCore
    from sitl.simulator import SimulatorCore

    long = dataclasses.replace(sc, duration_s=(steps + 400) * sc.period_us * 1e-6)
    buf = np.zeros(max(sweep_kib, default=0) * 1024 // 8)
    clock, cpu = time.perf_counter, time.thread_time  # wall, and this thread's CPU time

    def between(kind: str, kib: int) -> None:
        if kind == "sweep":
            v = buf[: kib * 1024 // 8 : LINE // 8]
            v += 1.0  # read and write each line
        elif kind == "sleep":
            select.select([], [], [], sleep_s)
        elif kind == "busy":  # as long, without leaving the CPU
            end = clock() + sleep_s
            while clock() < end:
                pass

    def run(kind: str, kib: int = 0) -> tuple[float, float, float, float]:
        sim, ap = SimulatorCore(long), AutopilotCore(ControllerParams(), long)
        for _ in range(200):
            sim.receive(ap.receive(sim.state_frame()))
        t_sim = t_ap = c_sim = c_ap = 0.0
        frame = sim.state_frame()
        for _ in range(steps):
            between(kind, kib)
            c0, t0 = cpu(), clock()
            reply = ap.receive(frame)
            t1, c1 = clock(), cpu()
            between(kind, kib)
            c2, t2 = cpu(), clock()
            sim.receive(reply)
            frame = sim.state_frame()
            t3, c3 = clock(), cpu()
            t_sim += t3 - t2
            t_ap += t1 - t0
            c_sim += c3 - c2
            c_ap += c1 - c0
        return tuple(x / steps * 1e6 for x in (t_sim, t_ap, c_sim, c_ap))

    variants = (
        [("warm", "warm", 0)]
        + [(f"sweep {k} KiB", "sweep", k) for k in sweep_kib]
        + [(f"busy {sleep_s * 1e6:g} us", "busy", 0), (f"sleep {sleep_s * 1e6:g} us", "sleep", 0)]
    )
    runs: dict[str, list] = {name: [] for name, *_ in variants}
    for _ in range(repeat):
        for name, kind, kib in variants:
            runs[name].append(run(kind, kib))
    out: dict = {}
    keys = ("sim_core_us", "autopilot_core_us", "sim_core_cpu_us", "autopilot_core_cpu_us")
    for name, rs in runs.items():
        out[name] = {k: statistics.median(r[i] for r in rs) for i, k in enumerate(keys)}
        out[name]["both_us"] = out[name]["sim_core_us"] + out[name]["autopilot_core_us"]
        out[name]["both_cpu_us"] = out[name]["sim_core_cpu_us"] + out[name]["autopilot_core_cpu_us"]
    for v in out.values():
        v["over_warm"] = v["both_us"] / out["warm"]["both_us"]
        v["cpu_over_warm"] = v["both_cpu_us"] / out["warm"]["both_cpu_us"]
    return out


__all__ = ["SWEEP_KIB", "bench_cache"]
