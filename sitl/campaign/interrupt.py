"""SIGINT/SIGTERM during a campaign: a stop between two cases, never inside one's record."""

from __future__ import annotations

import contextlib
import signal


class InterruptGuard:
    """SIGINT/SIGTERM as KeyboardInterrupt, held while a case's record is being written.

    Blocking the signals with ``pthread_sigmask`` is not enough: Python runs its handler at a
    later bytecode boundary, so a signal caught just before the block raised *inside* it
    (a row appended but not yet counted as recorded, then recorded again). The handler here
    decides when it runs: inside :meth:`critical` it only notes the interrupt, which is raised
    when the block ends. Installed only from the main thread (elsewhere a no-op).
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.depth = 0
        self.pending = False
        self.signum: int | None = None   # the first stop signal caught
        self.stopping = False            # :meth:`stop`: later signals are only noted
        self._previous: dict = {}

    def _handler(self, signum, frame) -> None:
        if self.signum is None:
            self.signum = signum
        if self.stopping:
            return
        if self.depth:
            self.pending = True
        else:
            raise KeyboardInterrupt

    def stop(self, signum: int | None = None) -> None:
        """The campaign is stopping (``signum``: the signal, if another handler caught it, as
        the launcher's does in a flight of this process): a second Ctrl-C must not cut the
        stop short (the finished flights are still to be recorded)."""
        self.stopping = True
        if self.signum is None:
            self.signum = signum if signum is not None else signal.SIGINT

    def __enter__(self) -> InterruptGuard:
        import threading

        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                self._previous[s] = signal.signal(s, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self._previous.items():
            signal.signal(s, h)
        self._previous.clear()

    @contextlib.contextmanager
    def critical(self):
        self.depth += 1
        try:
            yield
        finally:
            self.depth -= 1
            if not self.depth and self.pending:
                self.pending = False
                raise KeyboardInterrupt
