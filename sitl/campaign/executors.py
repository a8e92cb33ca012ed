"""Where cases fly: this process, a local process pool, or the workers of a Dask scheduler.

All run the same pure function per case, so their results are identical bit for bit.
"""

from __future__ import annotations

import dataclasses
import signal
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures import as_completed as _futures_as_completed
from concurrent.futures import wait as _futures_wait
from typing import Any

from sitl.campaign.spec import CampaignError, Mode


def _warm_up(specs=()) -> None:
    """Compile (or load from the disk cache) the flight kernels in this process: the paper
    law's compiled loop, and that of every other law the in-process cases ``specs``
    (:class:`~sitl.campaign.case.CaseSpec`) fly, so forked workers inherit them instead of
    each compiling its own (on a cold cache, both at once)."""
    from sitl import scenario
    from sitl.campaign.expansion import build_case, is_px4
    from sitl.flight.in_process import fly_compiled

    fly_compiled(dataclasses.replace(scenario.load(), duration_s=0.01))
    seen = {"eso"}
    for s in specs:
        law = s.case.factors.get("controller", "eso")
        if law in seen or is_px4(s.case.factors) or s.mode != Mode.IN_PROCESS.value or s.protocol != "state":
            continue
        seen.add(law)
        try:
            sc, params = build_case(s.scenario_doc, s.case.factors, f"<case {s.case.case_id}>")
            fly_compiled(dataclasses.replace(sc, duration_s=0.01), params)
        except Exception:  # noqa: BLE001 - the case itself will report what is wrong, as a row
            pass


#: A stopping campaign waits this long for the flights its workers were flying to end [s]:
#: a two-process flight's launcher kills both children within a poll (20 ms) of the stop
#: event; an in-process flight is one compiled call and ends when it ends.
STOP_WAIT_S = 5.0

# In a worker process: the campaign's stop event (set by the runner when it stops).
_worker_stop_event = None


def worker_stop_event():
    """The campaign's stop event in a pool worker (a two-process case's launcher watches it);
    None in the runner's own process."""
    return _worker_stop_event


def _worker_init(warm: bool, stop_event=None) -> None:
    global _worker_stop_event
    _worker_stop_event = stop_event
    signal.signal(signal.SIGINT, signal.SIG_IGN)    # Ctrl-C is the parent's to handle
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if warm:
        _warm_up()


def _fly_in_worker(fn, arg):
    """Run one case in a worker, unless the campaign is stopping: a case the pool had queued
    before the stop (futures in its call queue cannot be cancelled) is refused at once. A
    two-process flight under way watches the same event (its launcher's ``stop_event``).

    Not a signal to the workers: raised from a handler in the middle of an in-process flight's
    compiled call, the interrupt came back as a SystemError row (seen); an in-process flight is
    one compiled call, and is left to finish (and is kept)."""
    if _worker_stop_event is not None and _worker_stop_event.is_set():
        raise KeyboardInterrupt
    return fn(arg)


class SerialExecutor:
    """One worker: each case is flown in this process when its turn comes (debuggable)."""

    description = "this process"

    def __init__(self) -> None:
        self._tasks: list[tuple[Future, Any, Any]] = []

    def submit(self, fn, arg) -> Future:
        f: Future = Future()
        self._tasks.append((f, fn, arg))
        return f

    def as_completed(self, futures):
        for f, fn, arg in self._tasks:
            if f.set_running_or_notify_cancel():
                try:
                    f.set_result(fn(arg))
                except KeyboardInterrupt as exc:   # the stop, mid-flight: the case says so
                    f.set_exception(exc)
                    raise
                yield f

    def cancel(self, futures) -> None:
        for f in futures:
            f.cancel()

    def finished_ok(self, f) -> bool:
        return f.done() and not f.cancelled() and f.exception() is None

    def stopped_mid_flight(self, f) -> bool:
        """``f``'s case was being flown when the stop interrupted it."""
        return f.done() and not f.cancelled() and isinstance(f.exception(), KeyboardInterrupt)

    def close(self) -> None:
        pass


class PoolExecutor(SerialExecutor):
    """Local worker processes (fork after the parent's warm-up where the OS has fork)."""

    def __init__(self, workers: int, specs=()) -> None:
        import multiprocessing as mp

        fork = "fork" in mp.get_all_start_methods()
        if fork:
            _warm_up(specs)
        ctx = mp.get_context("fork" if fork else "spawn")
        self.stop_event = ctx.Event()
        self._workers: list = []
        self.ex = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init,
                                      initargs=(not fork, self.stop_event))
        self.description = f"{workers} local processes"

    def submit(self, fn, arg):
        return self.ex.submit(_fly_in_worker, fn, arg)

    def as_completed(self, futures):
        return _futures_as_completed(futures)

    def cancel(self, futures) -> None:
        """Stop now: cases not started are cancelled (or refused by the worker, if the pool had
        queued them), and the stop event ends the two-process flights under way (their
        launchers poll it: both children's process groups end within 1 s, the future with
        KeyboardInterrupt). Returns once those futures are done (at most STOP_WAIT_S); a
        flight that finished meanwhile keeps its result."""
        # the pool's own map of its processes (ProcessPoolExecutor has no public one; the
        # executor drops it at shutdown, so it is read first): joined in close()
        self._workers = list((getattr(self.ex, "_processes", None) or {}).values())
        self.stop_event.set()
        self.ex.shutdown(wait=False, cancel_futures=True)
        _futures_wait(futures, timeout=STOP_WAIT_S)

    def close(self) -> None:
        self.ex.shutdown(wait=True, cancel_futures=True)
        for w in self._workers:     # after a stop: the shutdown above no longer waits for them
            w.join(timeout=STOP_WAIT_S)


class DaskExecutor:
    """The workers of a Dask ``distributed`` scheduler (its own scheduling; we only submit)."""

    def __init__(self, address: str, timeout_s: float = 30.0) -> None:
        try:
            from distributed import Client
        except ImportError as exc:  # pragma: no cover - a declared dependency
            raise CampaignError(f"--scheduler needs the 'distributed' package: {exc}") from None
        try:
            self.client = Client(address, timeout=f"{timeout_s}s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise CampaignError(f"cannot connect to the Dask scheduler {address!r}: {exc}") from None
        n = len(self.client.scheduler_info().get("workers", {}))
        self.description = f"Dask scheduler {address} ({n} workers)"

    def submit(self, fn, arg):
        return self.client.submit(fn, arg, key=f"saucer-case-{arg.case.case_id}", pure=False)

    def as_completed(self, futures):
        from distributed import as_completed

        return as_completed(futures)

    def cancel(self, futures) -> None:
        self.client.cancel([f for f in futures if f.status != "finished"])

    def finished_ok(self, f) -> bool:
        return f.status == "finished"

    def stopped_mid_flight(self, f) -> bool:
        return False        # the cluster's workers are not ours to signal: cancelled only

    def close(self) -> None:
        self.client.close()
