"""Calling a compiled kernel past numba's dispatcher, once its argument types are known.

A jitted function called from Python goes through numba's dispatcher, which types every
argument to pick the compiled version: for the hot kernels of the two cores (4-21
arguments) that is 0.3-1.2 µs a call. After a kernel's first call, :func:`entry_point` looks
up the version compiled for the types of that call's arguments (typed as the dispatcher
types them) and returns its entry point (``overloads[types].entry_point``, the function the
dispatcher itself calls): the same machine code on the same arguments, bit-identical, without
the typing. The cores bind it after the first call of each hot kernel; the arguments of
those calls are the cores' own arrays and numbers and the datagram's bytes, whose types do
not change during a flight (a buffer of another kind, a ``bytearray``, is read as the bytes
are). An argument of another type is converted as numba unboxes it, where the dispatcher would
have compiled another version: exact for an integer where a float was typed, truncated for a
float where an integer was, which no hot call passes (their integers are counters, ids and
times in µs, always ``int``). Measured (issue 20): the in-memory lockstep step of both cores 25.9 → 23.5 µs; in a
two-process flight switching between the two every 500 steps, the step's median 4 µs shorter
(3 flights).
"""

from __future__ import annotations

from collections.abc import Callable

__all__ = ["entry_point"]


def entry_point(kernel: Callable, args: tuple) -> Callable:
    """The compiled entry point of ``kernel`` for the types of ``args``, when ``kernel`` is a
    numba dispatcher that has been compiled for exactly those types; otherwise ``kernel``
    itself (a plain Python function, the law's Python twin; or types it has no version for).
    Typing the arguments takes about 0.1 ms: call it once per kernel, not per call."""
    overloads = getattr(kernel, "overloads", None)
    if not overloads:
        return kernel
    try:
        cres = overloads.get(tuple(kernel.typeof_pyval(a) for a in args))
    except ValueError:          # an argument numba cannot type: the dispatcher says so itself
        return kernel
    return kernel if cres is None else cres.entry_point
