"""The controller interface (autopilot.law, issue 22): the built-in laws are its clients, a
law of one's own loads by ``package.module:Name``, each kind of mistake is refused with a
message naming it (exit 2 before the flight), a NaN in flight is the numerical failsafe,
and a plain-Python law flies the same flight as its compiled twin."""

from __future__ import annotations

import dataclasses
import math
import textwrap

import numpy as np
import pytest

from autopilot import signals as sig
from autopilot.control_step import Fault
from autopilot.controller import BUILTIN, CUSTOM_KIND, O_LAW, ControllerKind, ControllerParams
from autopilot.core import AutopilotCore
from autopilot.differentiator import FTCDParams
from autopilot.law import N_REF, LawError, check, load
from autopilot.law_kernels import kernels_for
from autopilot.laws import eso
from scripts.cli import main as cli_main
from sitl import scenario
from sitl.flight.in_process import fly, fly_compiled

#: A well-formed plain-Python law (elevator at trim, then a NaN from the 50th step when asked).
GOOD = '''
from dataclasses import dataclass
import numpy as np
from autopilot import signals as sig
from autopilot import law
from sitl.parameters import ParamBlock, param

@dataclass(frozen=True)
class P(ParamBlock):
    nan_after: float = param(0.0, 0.0, 1e9, "-", "steps before a NaN elevator (0: never)", "T_NAN_AFTER")

def step(p, s, est, ref, nominal, period_s):
    ns = s.copy()
    ns[0] += 1.0
    out = np.zeros(sig.N_OUT)
    out[sig.DELTA1] = -0.01 if p[0] == 0.0 or ns[0] < p[0] else float("nan")
    return ns, out

Law = law.Law(name="", params=P(), n_state=1, step=step)

class NoStep:
    params = P()
    n_state = 1

def bad_shape(p, s, est, ref, nominal, period_s):
    return s, 0.0

def nan_step(p, s, est, ref, nominal, period_s):
    out = np.zeros(sig.N_OUT)
    out[sig.DELTA1] = float("nan")
    return s.copy(), out

def short_state(p, s, est, ref, nominal, period_s):
    return np.zeros(s.size + 1), np.zeros(sig.N_OUT)

BadShape = law.Law(name="", params=P(), n_state=1, step=bad_shape)
NaNOut = law.Law(name="", params=P(), n_state=1, step=nan_step)
WrongState = law.Law(name="", params=P(), n_state=1, step=short_state)
NotABlock = law.Law(name="", params={"k": 1.0}, n_state=1, step=step)
'''


@pytest.fixture
def userlaws(tmp_path, monkeypatch):
    (tmp_path / "userlaws.py").write_text(textwrap.dedent(GOOD))
    monkeypatch.syspath_prepend(str(tmp_path))
    return "userlaws"


def short(duration_s: float):
    return dataclasses.replace(scenario.load(None), duration_s=duration_s)


def test_builtin_laws_are_clients_with_derived_layout():
    for kind, law in BUILTIN.items():
        check(law)
        p = ControllerParams(kind=kind)
        assert p.flying_law() is law and p.controller == kind.name.lower()
        flat = p.flatten(1e-3)
        assert np.array_equal(flat[O_LAW:], law.arrays(p, 1e-3))    # the law's own part follows the autopilot's
    assert eso.N_P == eso.P_FTCD + len(FTCDParams.table()) == 21 and kernels_for(eso.LAW).LAW is eso.LAW


@pytest.mark.parametrize(("spec", "words"), [
    ("nocolon", "eso, acfb, pid or package.module:Name"),
    ("no_such_module_xyz:Law", "cannot import module 'no_such_module_xyz'"),
    ("userlaws:Missing", "has no 'Missing'"),
    ("userlaws:NoStep", "NoStep lacks step"),
    ("userlaws:BadShape", "step's out must be a float64 array of shape (23,), got float"),
    ("userlaws:WrongState", "step's s_new must be a float64 array of shape (1,), got float64[2]"),
    ("userlaws:NaNOut", "not finite"),
    ("userlaws:NotABlock", "params must be a ParamBlock"),
])
def test_bad_laws_refused_with_what_to_fix(userlaws, spec, words, capsys):
    with pytest.raises(LawError) as exc:
        load(spec)
    assert words in str(exc.value)
    # the command line: exit 2 before anything flies, the same message
    assert cli_main(["fly", "--in-process", "--duration", "0.01", "--controller", spec]) == 2
    assert words in capsys.readouterr().err


def test_python_law_flies_params_table_and_nan_in_flight_is_the_failsafe(userlaws):
    p = ControllerParams.for_controller("userlaws:Law")
    assert p.controller == "userlaws:Law" and p.kind_value == CUSTOM_KIND and not p.flying_law().compiled
    names = [r[0] for r in p.parameter_table()]
    assert names[-1] == "T_NAN_AFTER" and p.parameter_table()[0][1] == float(CUSTOM_KIND)
    assert p.with_parameter("CTRL_KIND", 2.0).controller == "pid"
    assert p.with_parameter("CTRL_KIND", 2.0).with_parameter("CTRL_KIND", 3.0).controller == "userlaws:Law"
    res = fly(short(0.2), p)
    assert not res.metrics["diverged"] and np.all(res.ap[:, sig.DELTA1] == -0.01)
    with pytest.raises(LawError, match="needs a compiled law"):
        fly_compiled(short(0.2), p)
    nan = p.with_parameter("T_NAN_AFTER", 50.0)
    core = AutopilotCore(nan, short(0.2))
    res = fly(short(0.2), nan)      # the law's NaN → the guard holds the last output, re-initialises
    assert np.all(np.isfinite(res.ap[:, sig.DELTA1])) and res.ap[48, sig.FAULT] == 0.0
    assert res.ap[49, sig.FAULT] == float(Fault.NON_FINITE) and res.ap[49, sig.DELTA1] == -0.01
    assert core.law.s_ctrl.size == 1 + N_REF


def test_python_law_flies_as_its_compiled_twin():
    """examples.lqr's step as numba compiles it and as plain Python: the same flight."""
    from examples import lqr

    twin = dataclasses.replace(lqr.Law, step=lqr.step.py_func, init=lqr.Law.init.py_func)
    sc = short(2.0)
    compiled = fly(sc, ControllerParams.for_controller("examples.lqr:Law"))
    assert not twin.compiled and lqr.Law.compiled
    import autopilot.law as al

    al._LOADED["test:twin"] = dataclasses.replace(twin, name="test:twin")
    try:
        plain = fly(sc, ControllerParams(custom="test:twin", gains=lqr.Law.params, fly_custom=True))
    finally:
        del al._LOADED["test:twin"]
    assert np.array_equal(compiled.sim, plain.sim) and np.array_equal(compiled.ap, plain.ap)


def test_gains_set_by_name_redesign_the_lqr():
    p = ControllerParams.for_controller("examples.lqr:Law")
    q = p.with_parameter("LQR_Q_H", 1600.0)
    assert q.gains.q_h == 1600.0 and not np.array_equal(p.flatten(1e-3), q.flatten(1e-3))
    with pytest.raises(ValueError, match="LQR_R"):
        p.with_parameter("LQR_R", -1.0)


# Bands measured on the paper scenario (100 s, 1 kHz, docs/own-controller.md), with margin.
@pytest.mark.parametrize(("spec", "max_m", "after20_m"), [
    ("examples.lqr:Law", 0.30, 0.05),
    ("examples.adrc:Law", 0.30, 0.04),
])
def test_examples_fly_the_paper_scenario(spec, max_m, after20_m):
    res = fly_compiled(scenario.load(None), ControllerParams.for_controller(spec))
    m = res.metrics
    assert not m["diverged"] and m["survived_pulse"]
    assert m["max_abs_error_m"] < max_m and m["max_abs_error_after_20s_m"] < after20_m
    assert m["max_abs_elevator_deg"] < 25.0 and not math.isnan(m["rms_error_m"])


def test_custom_kind_needs_a_law():
    with pytest.raises(ValueError, match="CTRL_KIND 3"):
        ControllerParams(fly_custom=True)
    assert ControllerKind.parse("pid") is ControllerKind.PID
