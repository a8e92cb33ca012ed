"""The controller interface: what a control law is to the autopilot (issue 22).

A law is a :class:`Law`: its parameters (a :class:`sitl.parameters.ParamBlock`: ground
stations list and set them with their bounds, ``--param NAME=VALUE`` sets them), the size of
its state, and two functions of its parameters, state and inputs, with all state in the
state vector (Drake's rule: nothing kept anywhere else)::

    init(p, s, est, ref, nominal) -> s0            # once, on the first estimate (default: s)
    step(p, s, est, ref, nominal, period_s) -> (s_new, out)

* ``p`` float64[:]: the law's parameters, flattened (``Law.flatten``; default the block's
  ``to_array()``, fields in declaration order).
* ``s`` float64[n_state]: its state; zeros before ``init`` (and after every failsafe
  re-initialisation: the law restarts from the next estimate).
* ``est`` float64[4]: the estimate the law flies on, [h [m], μ [rad], θ [rad], q [rad/s]]
  (:mod:`autopilot.estimator` from HIL_STATE, through :mod:`autopilot.ins` from raw sensors;
  predicted over the loop delay when there is one, :mod:`autopilot.predictor`).
* ``ref`` float64[4]: [h_d [m], ḣ_d [m/s], ḧ_d [m/s²], h_cmd [m]]: the reference filter of
  Section 5 (:mod:`autopilot.reference`, run by the autopilot for every law) and the command.
* ``nominal`` float64[:]: the nominal aircraft the autopilot believes
  (:class:`sitl.aircraft.AircraftParams` order; ``sitl.aircraft.control_model(nominal, μ, θ, q)``
  gives (f_μ, φ2, f_q, φ4) of Eq. (2)).
* ``out`` float64[``signals.N_OUT``]: ``out[signals.DELTA1]`` is the elevator command δ1LR
  [rad]; the other entries are telemetry of the law's own choosing (0 if unused). The
  autopilot fills the reference and the estimate columns and limits the elevator itself.

The observers are building blocks a law calls inside its step, keeping their state in its
own: the ESO of Eq. (7) (:func:`autopilot.eso.eso_step`), the FTCD of Lemma 1
(:func:`autopilot.differentiator.ftcd_step`), the command filter
(:func:`autopilot.command_filter.filter_step`).

When ``step`` (and ``init``) are numba ``@njit`` functions the law flies compiled: the
autopilot's step kernels are instantiated for it (:mod:`autopilot.kernels`), at the speed
of the built-in laws. Plain Python functions fly too, through the same compiled estimator,
guard and codec around a Python call (:mod:`autopilot.law_python`; docs/own-controller.md
gives the cost per step).

``--controller package.module:Name`` names a law: ``Name`` is a :class:`Law`, or any
object with the attributes ``params``, ``n_state`` and ``step`` (and optionally ``init``,
``flatten``, ``doc``); :func:`load` checks it and says what to fix.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from autopilot import signals as sig
from sitl.parameters import ParamBlock, ParameterError

#: The autopilot's slots after each law's state in the controller state vector: the
#: reference filter [h_d, ḣ_d], the command held since the last step, the initialised flag
#: (0: the law and the reference start on the next step, the reference at rest at the estimate;
#: 1: running; 2: the reference written by :func:`autopilot.rejoin.seed`, the law to start),
#: and the rejoin blend (:func:`autopilot.rejoin.blend`): the offset [m, m/s] the law's
#: reference had from the filter's when it began, its rate ω_b [rad/s] and the time since [s]
#: (all 0: none).
R_HD, R_HD_DOT, R_CMD_PREV, R_INIT, R_OFF, R_OFF_DOT, R_BLEND, R_BLEND_T = range(8)
N_REF = 8
#: ``ref`` input of a law's step.
REF_HD, REF_HD_DOT, REF_HD_DDOT, REF_CMD = range(4)


class LawError(ParameterError):
    """A law that cannot fly: the message says what to fix (exit status 2 on the command line)."""


@njit(cache=True, error_model="numpy", inline="always")
def keep_state(p: np.ndarray, s: np.ndarray, est: np.ndarray, ref: np.ndarray,
               nominal: np.ndarray) -> np.ndarray:
    """The default ``init``: the zero state as it is (the law initialises in its first step)."""
    return s


def block_array(block: ParamBlock, period_s: float) -> np.ndarray:
    """The default ``flatten``: the block's fields in declaration order."""
    return block.to_array()


@dataclass(frozen=True)
class Law:
    """A control law (module docstring). ``params``: its default parameters; ``n_state``:
    the length of its state vector; ``applied_elevator_slot``: where its observer reads the
    elevator held over the last period, which the autopilot overwrites while its output is
    held or fading (:meth:`autopilot.core.AutopilotCore._applied`); ``disturbance_slots``:
    (d̂_μ, d̂_q) state slots the delay predictor holds over its horizon; ``observer_error``:
    s ↦ (μ − μ̂, q − q̂) for the ground station's snapshot. ``select`` picks what ``flatten``
    gets from :class:`autopilot.controller.ControllerParams` (default: the law's own block,
    ``params.gains``; the built-in laws read their blocks there)."""

    name: str
    params: ParamBlock | None
    n_state: int
    step: Callable
    init: Callable = keep_state
    flatten: Callable = block_array
    doc: str = ""
    applied_elevator_slot: int | None = None
    disturbance_slots: tuple[int, int] | None = None
    observer_error: Callable | None = None
    select: Callable | None = None

    @property
    def compiled(self) -> bool:
        """True when ``step`` and ``init`` are numba functions (the law flies compiled)."""
        return _is_jit(self.step) and _is_jit(self.init)

    def arrays(self, cp: Any, period_s: float) -> np.ndarray:
        """The law's flat parameters for control period ``period_s`` [s]."""
        block = self.select(cp) if self.select is not None else cp.gains
        return np.ascontiguousarray(self.flatten(block, period_s), dtype=np.float64)


def _is_jit(fn) -> bool:
    from numba.core.registry import CPUDispatcher

    return isinstance(fn, CPUDispatcher)


_LOADED: dict[str, Law] = {}


def load(spec: str) -> Law:
    """The law ``package.module:Name`` names, checked (:func:`check`); raises :class:`LawError`."""
    if spec in _LOADED:
        return _LOADED[spec]
    mod_name, sep, attr = spec.partition(":")
    if not sep or not mod_name or not attr:
        raise LawError(f"--controller {spec!r}: expected eso, acfb, pid or package.module:Name "
                       f"(e.g. examples.lqr:Law)")
    if os.getcwd() not in sys.path:      # a law in the current directory is found, as `python -m` finds it
        sys.path.append(os.getcwd())
    try:
        module = importlib.import_module(mod_name)
    except ImportError as exc:
        raise LawError(f"--controller {spec!r}: cannot import module {mod_name!r} ({exc}); is its "
                       f"directory on the Python path (run from it, or set PYTHONPATH)?") from None
    obj = getattr(module, attr, None)
    if obj is None:
        raise LawError(f"--controller {spec!r}: module {mod_name!r} has no {attr!r}")
    law = obj if isinstance(obj, Law) else _from_object(spec, obj)
    law = dataclasses.replace(law, name=spec)
    check(law)
    _LOADED[spec] = law
    return law


def _from_object(spec: str, obj) -> Law:
    missing = [a for a in ("params", "n_state", "step") if not hasattr(obj, a)]
    if missing:
        what = obj.__name__ if isinstance(obj, type) else type(obj).__name__
        raise LawError(f"--controller {spec!r}: {what} lacks {', '.join(missing)} "
                       f"(a law has params (a ParamBlock), n_state (int) and step(p, s, est, ref, "
                       f"nominal, period_s) -> (s_new, out); see docs/own-controller.md)")
    extra = {a: getattr(obj, a) for a in ("init", "flatten", "doc") if hasattr(obj, a)}
    return Law(name=spec, params=obj.params, n_state=obj.n_state, step=obj.step, **extra)


def check(law: Law, period_s: float = 1e-3) -> None:
    """Refuse a law that cannot fly (:class:`LawError` naming what to fix): parameters not a
    ParamBlock, a bad state size, functions missing or not callable, and one trial step on a
    level-flight estimate that raises, returns the wrong shapes or a non-finite elevator."""
    from sitl.aircraft import ALPHA0_RAD, AircraftParams

    name = law.name
    if law.params is not None and not isinstance(law.params, ParamBlock):
        raise LawError(f"{name}: params must be a ParamBlock instance (sitl.parameters), got "
                       f"{type(law.params).__name__}")
    if not isinstance(law.n_state, int) or isinstance(law.n_state, bool) or law.n_state < 1:
        raise LawError(f"{name}: n_state must be a positive int, got {law.n_state!r}")
    for fn_name in ("step", "init", "flatten"):
        if not callable(getattr(law, fn_name)):
            raise LawError(f"{name}: {fn_name} is not callable")
    if law.params is not None:
        taken = _builtin_names()
        clash = [f.metadata["info"].mav_name for f in dataclasses.fields(law.params)
                 if f.metadata["info"].mav_name in taken]
        if clash:
            raise LawError(f"{name}: parameter names {clash} are taken by the built-in laws; prefix them")
    from autopilot.controller import ControllerParams

    try:
        p = law.arrays(ControllerParams(custom=name, gains=law.params), period_s)
    except Exception as exc:       # noqa: BLE001  (a user's code: any error is reported, not raised)
        raise LawError(f"{name}: flatten(params, period_s) raised {type(exc).__name__}: {exc}") from None
    nominal = AircraftParams().to_array()
    est = np.array([450.0, 0.0, ALPHA0_RAD, 0.0])
    ref = np.array([450.0, 0.0, 0.0, 450.0])
    try:
        s0 = law.init(p, np.zeros(law.n_state), est, ref, nominal)
        _shape(name, "init", s0, law.n_state)
        res = law.step(p, np.asarray(s0, dtype=np.float64), est, ref, nominal, period_s)
    except LawError:
        raise
    except Exception as exc:       # noqa: BLE001
        raise LawError(f"{name}: a trial step on a level-flight estimate raised "
                       f"{type(exc).__name__}: {exc}") from None
    if not (isinstance(res, tuple) and len(res) == 2):
        raise LawError(f"{name}: step must return (s_new, out), got {type(res).__name__}")
    _shape(name, "step's s_new", res[0], law.n_state)
    _shape(name, "step's out", res[1], sig.N_OUT)
    if not math.isfinite(float(res[1][sig.DELTA1])):
        raise LawError(f"{name}: the elevator out[DELTA1] of a trial step on a level-flight estimate "
                       f"is {float(res[1][sig.DELTA1])}: not finite")


def _shape(name: str, what: str, a, n: int) -> None:
    if not isinstance(a, np.ndarray) or a.shape != (n,) or a.dtype != np.float64:
        got = f"{a.dtype}{list(a.shape)}" if isinstance(a, np.ndarray) else type(a).__name__
        raise LawError(f"{name}: {what} must be a float64 array of shape ({n},), got {got}")


def _builtin_names() -> set[str]:
    from autopilot.controller import ControllerParams

    return {r[0] for r in ControllerParams().parameter_table()}


def with_gains(law: Law, block: ParamBlock, mav_name: str, value: float) -> ParamBlock:
    """``block`` with one field (by MAVLink name) set; ParameterError if it has none or out of bounds."""
    for f in dataclasses.fields(block):
        if f.metadata["info"].mav_name == mav_name:
            return block.replace(**{f.name: value})
    raise ParameterError(f"no parameter named {mav_name!r} in {law.name}")


__all__ = ["N_REF", "R_BLEND", "R_BLEND_T", "R_CMD_PREV", "R_HD", "R_HD_DOT", "R_INIT", "R_OFF", "R_OFF_DOT",
           "REF_CMD", "REF_HD", "REF_HD_DDOT", "REF_HD_DOT", "Law", "LawError", "block_array", "check", "keep_state",
           "load", "with_gains"]
