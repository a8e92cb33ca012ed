"""Calling a compiled kernel past numba's dispatcher, once its argument types are known.

A jitted function called from Python goes through numba's dispatcher, which types every
argument to pick the compiled version: for the hot kernels of the two cores (13-21
arguments) that is 1-2 µs a call, a tenth of a lockstep step in memory. Once a kernel has
been called, and has exactly one compiled signature (the types of every call so far), its
compiled entry point (``kernel.overloads[sig].entry_point``, the function the dispatcher
itself ends up calling) runs the same machine code on the same arguments: bit-identical,
without the typing. The cores bind it after their first step (:func:`entry_point`); the
arguments of their hot calls are the cores' own arrays and numbers, whose types do not
change during a flight. Measured (issue 20): the in-memory lockstep step of both cores
24.6 → 22.2 µs.
"""

from __future__ import annotations

from collections.abc import Callable

__all__ = ["entry_point"]


def entry_point(kernel: Callable) -> Callable:
    """``kernel``'s compiled entry point when it is a numba dispatcher with exactly one
    compiled signature; otherwise ``kernel`` itself (not compiled yet, several signatures,
    or a plain Python function: the Python twin of the law)."""
    overloads = getattr(kernel, "overloads", None)
    if not overloads or len(overloads) != 1:
        return kernel
    return next(iter(overloads.values())).entry_point
