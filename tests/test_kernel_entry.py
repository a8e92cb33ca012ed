"""sitl.kernel_entry: the cores call their hot kernels past numba's dispatcher once typed,
bit-identically (issue 20)."""

from __future__ import annotations

import dataclasses

import numpy as np
from numba import njit

from autopilot.controller import ControllerParams
from autopilot.core import AutopilotCore
from sitl.kernel_entry import entry_point
from sitl.link import hil
from sitl.scenario import load
from sitl.simulator import SimulatorCore, sim_take_and_fly


def test_entry_point_of_the_version_for_the_arguments_types():
    @njit
    def twice(x):
        return 2 * x

    assert entry_point(twice, (3,)) is twice            # not compiled yet: the dispatcher
    assert twice(3) == 6
    as_int = entry_point(twice, (3,))
    assert as_int is not twice and as_int(4) == 8       # the int64 version
    assert entry_point(twice, (1.5,)) is twice          # no float version yet
    assert twice(1.5) == 3.0
    as_float = entry_point(twice, (1.5,))
    assert as_float is not twice and as_float is not as_int and as_float(0.25) == 0.5
    assert entry_point(twice, (7,)) is as_int           # two versions: each for its own types
    assert entry_point(twice, (object(),)) is twice     # untypeable: the dispatcher (it says why)

    def plain(x):
        return x

    assert entry_point(plain, (1,)) is plain            # a Python function (the law's twin) as it is


def _fly(steps: int, hot: bool):
    sc = dataclasses.replace(load(), duration_s=steps * 1e-3)
    sim, ap = SimulatorCore(sc), AutopilotCore(ControllerParams(), sc)
    for _ in range(steps):
        if not hot:     # keep the cores on numba's dispatchers
            sim._decode_bound = sim._fly_bound = ap._decode_bound = True
            sim._decode, sim._take_and_fly = hil.decode_controls, sim_take_and_fly
            ap._decode_state = hil.decode_state
            ap._hot = (ap.law.kernels, ap.law.kernels.autopilot_step)
        sim.receive(ap.receive(sim.state_frame()))
    return sim, ap


def test_cores_bind_entry_points_and_fly_the_same_bits():
    sim, ap = _fly(300, hot=True)
    # bound after the first step: the compiled entry points, not the dispatchers (whatever
    # other versions of the decodes earlier tests in this process compiled)
    assert sim._take_and_fly is not sim_take_and_fly and sim._decode is not hil.decode_controls
    assert ap._hot[0] is ap.law.kernels and ap._hot[1] is not ap.law.kernels.autopilot_step
    assert ap._decode_state is not hil.decode_state
    ref_sim, ref_ap = _fly(300, hot=False)
    assert ref_sim._take_and_fly is sim_take_and_fly
    assert sim.k == ref_sim.k == 300
    assert np.array_equal(sim.flown(), ref_sim.flown())
    assert np.array_equal(np.array(ap.rows), np.array(ref_ap.rows))
    assert sim.state_frame() == ref_sim.state_frame()


def test_entry_points_take_any_buffer_as_the_dispatcher_does():
    sim, _ = _fly(3, hot=True)
    frame = hil.encode_hil_state(tuple([0] * 16), 0, 1, 1)
    for data in (frame, bytearray(frame), memoryview(frame)):
        assert sim._decode(data, 1, 1, False)[0] == hil.decode_controls(frame, 1, 1, False)[0]
