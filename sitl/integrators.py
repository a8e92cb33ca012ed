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

    @njit(cache=True, error_model="numpy")
    def step(t: float, x: np.ndarray, h: float, u: np.ndarray, p: np.ndarray,
             w: np.ndarray) -> np.ndarray:
        """One classical RK4 step of size ``h`` [s] from (t, x)."""
        k1 = f(t, x, u, p, w)
        k2 = f(t + 0.5 * h, x + 0.5 * h * k1, u, p, w)
        k3 = f(t + 0.5 * h, x + 0.5 * h * k2, u, p, w)
        k4 = f(t + h, x + h * k3, u, p, w)
        return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    @njit(cache=True, error_model="numpy")
    def integrate(t0: float, x: np.ndarray, h: float, n: int, u: np.ndarray, p: np.ndarray,
                  w: np.ndarray) -> np.ndarray:
        """``n`` RK4 steps of size ``h`` from (t0, x); times are t0 + i h (no accumulated drift)."""
        for i in range(n):
            x = step(t0 + i * h, x, h, u, p, w)
        return x

    return step, integrate


@functools.cache
def rk4_integrator_exo(f, g):
    """``integrate(t0, x, h, n, u, p, w, e0, k0=None)``: RK4 as :func:`rk4_integrator` for a model
    ``f(xdot, t, x, u, p, w, e)`` that writes ẋ into ``xdot`` and whose inputs from outside
    ``e = g(t, p, w)`` (disturbances, wind) depend on time alone.

    For speed, measured (sitl/flight/bench.py: allocations and their reference counts were a
    third of the compiled plant): the stages share one buffer allocated once per call (the
    state, the stage derivative, its weighted sum and the stage point: four slices of it; an
    allocation is about 33 ns of a 2.6 µs compiled-loop step: three fewer took 0.1 µs off), and
    ``g`` is evaluated once per distinct stage time (k2 and k3 share t + h/2; a step's t + h
    is the next one's start when the two are the same float). The arithmetic is the classical
    step's, term for term in the same order, so the result is bit for bit that of
    ``rk4_integrator`` on ``f(t, x, u, p, w, g(t, p, w))``.

    ``k0``: the first stage's derivative f(t0, x, u, p, w, e0), when the caller has it (the
    plant's truth at t0 needs the same one, :func:`sitl.plant.advance`): copied, not computed
    again (f is a function of its arguments alone, so the floats are the same)."""

    @njit(cache=True, error_model="numpy")
    def integrate(t0: float, x: np.ndarray, h: float, n: int, u: np.ndarray, p: np.ndarray, w: np.ndarray, e0,
                  k0=None):
        """``n`` RK4 steps of size ``h`` from (t0, x), ``e0`` = g(t0, p, w), ``k0`` (or None)
        f there; times are t0 + i h (no accumulated drift). Returns (x, t_end, g(t_end, p, w)),
        t_end the last step's t + h."""
        m = x.size
        ws = np.empty(4 * m)             # state, stage derivative, weighted sum, stage point
        xs = ws[:m]
        for j in range(m):
            xs[j] = x[j]
        k = ws[m:2 * m]
        acc = ws[2 * m:3 * m]
        y = ws[3 * m:]
        e = e0
        t_end = t0
        for i in range(n):
            t = t0 + i * h
            if i > 0 and t != t_end:
                e = g(t, p, w)
            th = t + 0.5 * h
            eh = g(th, p, w)
            t_end = t + h
            e1 = g(t_end, p, w)
            if i == 0 and k0 is not None:               # x + (h/6)(k1 + 2 k2 + 2 k3 + k4), summed in that order
                for j in range(m):
                    k[j] = k0[j]
            else:
                f(k, t, xs, u, p, w, e)
            for j in range(m):
                acc[j] = k[j]
                y[j] = xs[j] + 0.5 * h * k[j]
            f(k, th, y, u, p, w, eh)
            for j in range(m):
                acc[j] = acc[j] + 2.0 * k[j]
                y[j] = xs[j] + 0.5 * h * k[j]
            f(k, th, y, u, p, w, eh)
            for j in range(m):
                acc[j] = acc[j] + 2.0 * k[j]
                y[j] = xs[j] + h * k[j]
            f(k, t_end, y, u, p, w, e1)
            for j in range(m):
                xs[j] = xs[j] + (h / 6.0) * (acc[j] + k[j])
            e = e1
        return xs, t_end, e

    return integrate


def rk4_step(f, t: float, x: np.ndarray, h: float, u: np.ndarray, p: np.ndarray,
             w: np.ndarray) -> np.ndarray:
    """One classical RK4 step of size ``h`` [s] from (t, x) of the model ``f``."""
    return rk4_integrator(f)[0](t, x, h, u, p, w)


def rk4_integrate(f, t0: float, x: np.ndarray, h: float, n: int, u: np.ndarray, p: np.ndarray,
                  w: np.ndarray) -> np.ndarray:
    """``n`` RK4 steps of size ``h`` from (t0, x); times are t0 + i h (no accumulated drift)."""
    return rk4_integrator(f)[1](t0, x, h, n, u, p, w)
