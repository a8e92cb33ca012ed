"""A precise wake-up for a SCHED_FIFO real-time shell (issue 20 item 3): a ``timerfd`` armed at
an absolute ``CLOCK_MONOTONIC`` time (``time.perf_counter``'s clock on Linux) and read from
the event loop, so that the simulator sleeps to within :data:`MARGIN_S` of its tick instead
of yielding in a loop for the last 1.5 ms (asyncio's and uvloop's timers have millisecond
resolution). At SCHED_FIFO such a loop would own a CPU (sitl/link/wait.py, ``set_fifo``);
at SCHED_FIFO the kernel also wakes the process within tens of µs of the timer, which is
what makes the short margin safe. Linux only (``timerfd_create(2)`` through ctypes:
Python 3.11 has no ``os.timerfd_*``); :func:`open_deadline_timer` returns None elsewhere."""

from __future__ import annotations

import asyncio
import ctypes
import os
import sys
import time

_clock = time.perf_counter

#: How long before the deadline the timer fires [s]; the rest is yielded to the loop as before.
MARGIN_S = 100e-6

_CLOCK_MONOTONIC = 1
_TFD_NONBLOCK = os.O_NONBLOCK
_TFD_CLOEXEC = os.O_CLOEXEC
_TFD_TIMER_ABSTIME = 1


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


class DeadlineTimer:
    """One timerfd on the running loop: :meth:`arm` sets ``fut``'s result True at ``t``
    [perf_counter s]; the handle it returns cancels that (as ``loop.call_at``'s)."""

    def __init__(self, libc, fd: int, loop: asyncio.AbstractEventLoop) -> None:
        self._libc, self.fd, self._loop = libc, fd, loop
        self._fut: asyncio.Future | None = None
        self._t = 0.0
        loop.add_reader(fd, self._fired)

    def _fired(self) -> None:
        try:
            os.read(self.fd, 8)
        except BlockingIOError:
            return
        fut = self._fut
        if fut is not None and not fut.done() and _clock() >= self._t - 20e-6:   # not an earlier arming's
            self._fut = None
            fut.set_result(True)

    def arm(self, t: float, fut: asyncio.Future) -> DeadlineTimer:
        t = max(t, 1e-6)
        sec = int(t)
        spec = _Itimerspec(_Timespec(0, 0), _Timespec(sec, int((t - sec) * 1e9)))
        if self._libc.timerfd_settime(self.fd, _TFD_TIMER_ABSTIME, ctypes.byref(spec), None) != 0:
            raise OSError(ctypes.get_errno(), "timerfd_settime")
        self._fut, self._t = fut, t
        return self

    def cancel(self) -> None:
        self._fut = None

    def close(self) -> None:
        self._loop.remove_reader(self.fd)
        os.close(self.fd)


def open_deadline_timer(loop: asyncio.AbstractEventLoop) -> DeadlineTimer | None:
    """A :class:`DeadlineTimer` on ``loop``, or None where there is no timerfd."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.timerfd_create.restype = ctypes.c_int
        fd = libc.timerfd_create(_CLOCK_MONOTONIC, _TFD_NONBLOCK | _TFD_CLOEXEC)
    except (OSError, AttributeError):
        return None
    return DeadlineTimer(libc, fd, loop) if fd >= 0 else None


__all__ = ["MARGIN_S", "DeadlineTimer", "open_deadline_timer"]
