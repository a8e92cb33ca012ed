"""The numba census of the autopilot process: compiled signatures per numba function, taken
after the warm-up and again at the end (the report's ``compiled_after_ready``)."""

from __future__ import annotations

import sys


def numba_overloads() -> dict[str, int]:
    """Compiled signatures loaded per numba function of this project's modules (a count that
    grows when a function is compiled or loaded from the cache)."""
    from numba.core.dispatcher import Dispatcher

    out = {}
    for name, mod in list(sys.modules.items()):
        if mod is None or name.split(".")[0] not in ("sitl", "autopilot", "telemetry", "scripts"):
            continue
        for v in vars(mod).values():
            if isinstance(v, Dispatcher):
                out[f"{v.py_func.__module__}.{v.py_func.__qualname__}"] = len(v.overloads)
    return out


__all__ = ["numba_overloads"]
