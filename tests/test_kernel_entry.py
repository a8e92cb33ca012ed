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


def test_entry_point_only_for_one_compiled_signature():
    @njit
    def twice(x):
        return 2 * x

    assert entry_point(twice) is twice                 # not compiled yet: the dispatcher
    assert twice(3) == 6
    fast = entry_point(twice)
    assert fast is not twice and fast(4) == 8          # the compiled int64 version
    assert twice(1.5) == 3.0                           # a second signature: back to the dispatcher
    assert entry_point(twice) is twice

    def plain(x):
        return x

    assert entry_point(plain) is plain                 # a Python function (the law's twin) as it is


def _fly(steps: int, hot: bool):
    sc = dataclasses.replace(load(), duration_s=steps * 1e-3)
    sim, ap = SimulatorCore(sc), AutopilotCore(ControllerParams(), sc)
    for _ in range(steps):
        if not hot:     # keep the cores on numba's dispatchers
            sim._hot = True
            sim._decode, sim._take_and_fly = hil.decode_controls, sim_take_and_fly
            ap._decode_state = hil.decode_state
            ap._hot = (ap.law.kernels, ap.law.kernels.autopilot_step)
        sim.receive(ap.receive(sim.state_frame()))
    return sim, ap


def test_cores_bind_entry_points_and_fly_the_same_bits():
    sim, ap = _fly(300, hot=True)
    # bound after the first step: the compiled entry points, not the dispatchers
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
