"""Compile the numba kernels ahead of the flights that need them (``saucer-sitl warm``).

A first flight compiles what it reaches in its two processes, once; later ones load it from
numba's cache (:mod:`sitl.numba_cache`). CI and campaigns warm ahead instead: each part below
is one process's warm-up (:func:`autopilot.process.warm_up`, :func:`sitl.process.warm_up`, the
in-process flight), run in a pool of worker processes, one per CPU, so that the parts compile
side by side. What a part compiles it writes to the cache; another process that wants the same
kernel then loads it.
"""

from __future__ import annotations

import dataclasses
import os
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

from sitl import numba_cache
from sitl.link import hil

#: The built-in laws (autopilot.controller.ControllerKind names).
LAWS = ("eso", "acfb", "pid")


@dataclasses.dataclass(frozen=True)
class Part:
    """One process's warm-up: ``who`` autopilot / simulator / in-process; the law (autopilot
    only), the HIL protocol (None: both), lockstep (None: lockstep and real time), the serial
    stream parser."""

    who: str
    law: str | None = None
    protocol: str | None = "state"
    lockstep: bool | None = True
    serial: bool = False

    def name(self) -> str:
        mode = {True: "lockstep", False: "real time", None: "lockstep + real time"}[self.lockstep]
        bits = [
            self.who,
            self.law,
            "both protocols" if self.protocol is None else f"{self.protocol} mode",
            mode,
            "serial" if self.serial else None,
        ]
        return ", ".join(b for b in bits if b)


def parts_for(
    law: str = "eso", protocol: str = "state", realtime: bool = False, serial: bool = False, everything: bool = False
) -> list[Part]:
    """The parts of one flight's choices (what ``saucer-sitl fly`` with them compiles), or with
    ``everything`` every law, protocol, mode and link, and the in-process flight (campaigns)."""
    if everything:
        # the first law beside the simulator, then the others: they find what every law shares
        # (codecs, estimator, INS, ground station) in the cache instead of compiling it twice at
        # once (eso and acfb side by side took 290 s each, pid after them 65 s, measured)
        first, *rest = (Part("autopilot", law_, None, None, True) for law_ in LAWS)
        return [first, Part("simulator", None, None, None, True), Part("in-process", None, "state", True), *rest]
    return [
        Part("autopilot", law, protocol, not realtime, serial),
        Part("simulator", None, protocol, not realtime, serial),
    ]


def _warm_part(part: Part) -> dict:
    """Run one part in this (worker) process; its wall time and compiled signatures."""
    t0 = time.perf_counter()
    from sitl import scenario

    sc = scenario.load()
    protocol = None if part.protocol is None else hil.Protocol(part.protocol)
    if part.who == "autopilot":
        from autopilot import ground_station as gs
        from autopilot.controller import ControllerParams
        from autopilot.process import warm_up

        warm_up(
            sc,
            ControllerParams.for_controller(part.law or "eso"),
            gs.GcsConfig(storage=True),
            signing=True,
            lockstep=part.lockstep,
            protocol=protocol,
            serial=part.serial,
        )
    elif part.who == "simulator":
        from sitl.process import warm_up

        # the sensors warm-up flies the state exchange too
        warm_up(sc, hil.Protocol.SENSORS if protocol is None else protocol, lockstep=part.lockstep, serial=part.serial)
    else:
        from sitl.flight.in_process import fly_compiled

        fly_compiled(dataclasses.replace(sc, duration_s=0.01))
    from autopilot.process.numba_census import numba_overloads

    return {
        "part": part.name(),
        "seconds": round(time.perf_counter() - t0, 2),
        "signatures": sum(numba_overloads().values()),
    }


def warm(parts: list[Part], jobs: int | None = None, progress=None) -> dict:
    """Warm ``parts`` in ``jobs`` worker processes (default: the CPUs this process may use);
    ``progress(result)`` after each part. Returns the cache directory, whether it held no
    autopilot kernels before, the wall time and each part's result."""
    cold = numba_cache.is_cold()
    if not jobs:
        jobs = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    t0 = time.perf_counter()
    results = []
    # fork: the workers inherit the configured cache directory and import nothing compiled yet
    with ProcessPoolExecutor(max_workers=min(jobs, len(parts)), mp_context=get_context("fork")) as pool:
        for res in pool.map(_warm_part, parts):
            results.append(res)
            if progress is not None:
                progress(res)
    return {
        "cache_dir": os.environ.get("NUMBA_CACHE_DIR"),
        "cold": cold,
        "jobs": min(jobs, len(parts)),
        "seconds": round(time.perf_counter() - t0, 2),
        "parts": results,
    }


__all__ = ["LAWS", "Part", "parts_for", "warm"]
