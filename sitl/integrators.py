"""Fixed-step explicit Runge-Kutta 4, generic over the model ``f(t, x, u, p, w) -> ẋ``.

The model knows nothing of the step or the control rate (python-control style); ``u`` is
held over the step (zero-order hold), ``p`` and ``w`` are parameter arrays.

:func:`rk4_integrator` compiles RK4 for one model: the model is a closure constant, so
numba calls it statically and caches the result on disk (numba keys a closure's cache on
the captured values). A model passed as a function argument instead is a first-class
function value that numba can neither inline nor cache (a cached specialisation raised
ReferenceError when another process loaded it), so every process compiled it again, 4–5 s
at each start. :func:`rk4_step` and :func:`rk4_integrate` keep the function-argument form
for callers in Python.
"""

from __future__ import annotations

import functools

import numpy as np
from numba import njit


@functools.cache
def rk4_integrator(f):
    """(``step(t, x, h, u, p, w)``, ``integrate(t0, x, h, n, u, p, w)``) for the model ``f``
    (a numba function), compiled once per model and cached on disk."""

    @njit(cache=True)
    def step(t: float, x: np.ndarray, h: float, u: np.ndarray, p: np.ndarray,
             w: np.ndarray) -> np.ndarray:
        """One classical RK4 step of size ``h`` [s] from (t, x)."""
        k1 = f(t, x, u, p, w)
        k2 = f(t + 0.5 * h, x + 0.5 * h * k1, u, p, w)
        k3 = f(t + 0.5 * h, x + 0.5 * h * k2, u, p, w)
        k4 = f(t + h, x + h * k3, u, p, w)
        return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    @njit(cache=True)
    def integrate(t0: float, x: np.ndarray, h: float, n: int, u: np.ndarray, p: np.ndarray,
                  w: np.ndarray) -> np.ndarray:
        """``n`` RK4 steps of size ``h`` from (t0, x); times are t0 + i h (no accumulated drift)."""
        for i in range(n):
            x = step(t0 + i * h, x, h, u, p, w)
        return x

    return step, integrate


@functools.cache
def rk4_integrator_exo(f, g):
    """(``step(t, x, h, u, p, w, e)``, ``integrate(t0, x, h, n, u, p, w, e0)``): RK4 as
    :func:`rk4_integrator` for a model ``f(t, x, u, p, w, e)`` whose inputs from outside
    ``e = g(t, p, w)`` (disturbances, wind) depend on time alone. ``g`` is evaluated once per
    distinct stage time (k2 and k3 share t + h/2; a step's t + h is the next one's start when
    the two times are the same float), so the flight is bit for bit that of
    ``rk4_integrator(lambda t, x, u, p, w: f(t, x, u, p, w, g(t, p, w)))``, with half the
    evaluations of ``g`` (its sines and exponentials were a quarter of the plant's cost)."""

    @njit(cache=True)
    def step(t: float, x: np.ndarray, h: float, u: np.ndarray, p: np.ndarray, w: np.ndarray, e):
        """One classical RK4 step of size ``h`` [s] from (t, x), ``e`` = g(t, p, w): (x(t + h),
        t + h, g(t + h, p, w))."""
        th = t + 0.5 * h
        eh = g(th, p, w)
        t1 = t + h
        e1 = g(t1, p, w)
        k1 = f(t, x, u, p, w, e)
        k2 = f(th, x + 0.5 * h * k1, u, p, w, eh)
        k3 = f(th, x + 0.5 * h * k2, u, p, w, eh)
        k4 = f(t1, x + h * k3, u, p, w, e1)
        return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4), t1, e1

    @njit(cache=True)
    def integrate(t0: float, x: np.ndarray, h: float, n: int, u: np.ndarray, p: np.ndarray, w: np.ndarray, e0):
        """``n`` RK4 steps of size ``h`` from (t0, x), ``e0`` = g(t0, p, w); times are t0 + i h
        (no accumulated drift). Returns (x, t_end, g(t_end, p, w)), t_end the last step's t + h."""
        e = e0
        t_end = t0
        for i in range(n):
            ti = t0 + i * h
            if i > 0 and ti != t_end:
                e = g(ti, p, w)
            x, t_end, e = step(ti, x, h, u, p, w, e)
        return x, t_end, e

    return step, integrate


def rk4_step(f, t: float, x: np.ndarray, h: float, u: np.ndarray, p: np.ndarray,
             w: np.ndarray) -> np.ndarray:
    """One classical RK4 step of size ``h`` [s] from (t, x) of the model ``f``."""
    return rk4_integrator(f)[0](t, x, h, u, p, w)


def rk4_integrate(f, t0: float, x: np.ndarray, h: float, n: int, u: np.ndarray, p: np.ndarray,
                  w: np.ndarray) -> np.ndarray:
    """``n`` RK4 steps of size ``h`` from (t0, x); times are t0 + i h (no accumulated drift)."""
    return rk4_integrator(f)[1](t0, x, h, n, u, p, w)
