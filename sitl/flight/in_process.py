"""Fly a scenario in one process.

Two loops over the same compiled blocks:

* :func:`fly` — the product path: the simulator core and the autopilot core of the SITL
  processes exchange real MAVLink 2 ``HIL_STATE`` / ``HIL_ACTUATOR_CONTROLS`` frames in
  memory (``protocol="sensors"``: ``HIL_SENSOR`` + ``HIL_GPS`` instead of ``HIL_STATE``,
  the autopilot flying through its INS). The two-process lockstep run over UDP reproduces
  it bit for bit.
* :func:`fly_compiled` — the whole loop compiled (for sweeps, campaigns and the
  continuous-time reference). With ``wire=True`` it quantises exactly as the frames do, so
  it equals :func:`fly` bit for bit (tested); with ``wire=False`` the law gets the exact
  states and no estimator (the 10 µs-step reference of the flight-core issue).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from autopilot import signals as sig
from autopilot.controller import ControllerKind, ControllerParams
from autopilot.core import AutopilotCore
from autopilot.law import LawError
from sitl.flight.compiled_loop import loop_for
from sitl.link import hil
from sitl.plant import (
    H_MAX_S,
    initial_state,
)
from sitl.scenario import Scenario
from sitl.simulator import SimulatorCore, diverged
from telemetry import history as hc
from telemetry import metrics as tm

#: A flight is declared diverged (and stopped) beyond these bounds.
DIVERGE_ERROR_M = 100.0
DIVERGE_ALPHA_RAD = math.pi / 2


@dataclass
class FlightResult:
    """Time histories (rows = control steps) and metrics of one flight."""

    scenario: Scenario
    params: ControllerParams
    sim: np.ndarray     # columns telemetry.history.SIM_COLUMNS
    ap: np.ndarray      # columns autopilot.signals.NAMES
    metrics: dict
    wall_seconds: float
    protocol: str = hil.Protocol.STATE.value   # what the autopilot flew from
    failures: dict | None = None   # sensors mode: failures injected and what the INS detected (failures.json)
    sensors: np.ndarray | None = None   # sensors mode: every HIL_SENSOR sent (sitl.history.SENSOR_COLUMNS)
    cpu_seconds: float | None = None    # fly_compiled: this process's CPU time in the loop [s]

    def summary(self) -> dict:
        m = dict(self.metrics)
        m["wall_seconds"] = self.wall_seconds
        m["real_time_factor"] = (m["sim_seconds"] / self.wall_seconds) if self.wall_seconds > 0 else float("inf")
        m["controller"] = self.params.controller
        m["rate_hz"] = self.scenario.rate_hz
        m["scenario"] = self.scenario.name
        m["protocol"] = self.protocol
        return m


def plant_arrays(sc: Scenario):
    """(true params, nominal params, disturbance table, initial state, geodesy) arrays."""
    x0 = initial_state(sc.h0_m, sc.mu0_rad, sc.alpha0_rad, sc.q0_rad_s)
    return (sc.aircraft.to_array(), sc.nominal.to_array(), sc.plant_w(), x0,
            sc.geodesy.to_array())


def fly_compiled(sc: Scenario, params: ControllerParams | None = None, wire: bool = True,
                 h_max_s: float = H_MAX_S) -> FlightResult:
    """Fly ``sc`` in one compiled loop (see module docstring)."""
    params = params or ControllerParams()
    law = params.flying_law()
    if not law.compiled:
        raise LawError(f"{law.name}: the compiled loop needs a compiled law (numba @njit step and init); "
                       f"a plain-Python law flies through fly() (saucer-sitl fly --in-process)")
    run = loop_for(law)
    p, pn, w, x0, geo = plant_arrays(sc)
    period_s = sc.period_us * 1e-6
    pc = params.flatten(period_s)
    cmap = hil.ChannelMap().to_array()
    u_fixed = np.array([sc.delta2_rad, sc.delta3_rad, sc.throttle])
    t0, c0 = time.perf_counter(), time.process_time()
    sim, ap, diverged = run(pc, p, pn, w, x0, sc.command_array(), geo, cmap,
                             u_fixed, sc.period_us, sc.steps, h_max_s, wire)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    metrics = tm.compute(sim, ap, bool(diverged), sc.duration_s, sc.disturbances.pulse_start_s)
    return FlightResult(sc, params, sim, ap, metrics, wall, cpu_seconds=cpu)


def fly(sc: Scenario, params: ControllerParams | None = None, h_max_s: float = H_MAX_S,
        progress=None, sim_taps=None, ap_taps=None,
        protocol: hil.Protocol | str = hil.Protocol.STATE) -> FlightResult:
    """Fly ``sc`` with the simulator and autopilot cores exchanging MAVLink frames in memory.

    ``progress(k, steps, err_m)`` is called about every simulated second if given;
    ``sim_taps(core)`` / ``ap_taps(core)`` make telemetry taps as for the processes.
    ``protocol`` sensors: the simulator sends each step's HIL_GPS (when due) and HIL_SENSOR
    from the scenario's sensor models, the autopilot flies through its INS and answers the
    HIL_SENSOR (issue 13).
    """
    params = params or ControllerParams()
    protocol = hil.Protocol(protocol)
    from_sensors = protocol is hil.Protocol.SENSORS
    sim = SimulatorCore(sc, h_max_s, protocol=protocol) if from_sensors else SimulatorCore(sc, h_max_s)
    ap = AutopilotCore(params, sc, protocol=protocol)
    taps_s = sim_taps(sim) if sim_taps else []
    taps_a = ap_taps(ap) if ap_taps else []
    t0 = time.perf_counter()
    every = max(1, int(round(1e6 / sc.period_us)))
    is_diverged = False
    while not sim.done:
        if from_sensors:
            for frame in sim.frames():      # the HIL_GPS, if due, goes in unanswered first
                reply = ap.receive(frame)
        else:
            reply = ap.receive(sim.state_frame())
        if reply is None and ap.last_drop in (hil.Drop.OUT_OF_RANGE, hil.Drop.NOT_FINITE):
            is_diverged = True       # the aircraft left what a HIL_STATE (HIL_SENSOR) can carry: a divergence
            break
        k = sim.k
        if reply is not None:
            sim.receive(reply)           # lockstep: the reply flies the period (nothing to drain)
        if sim.k == k:
            raise RuntimeError(f"in-process HIL exchange failed at step {sim.k}")
        for tap in taps_a:
            tap.on_step(ap)
        for tap in taps_s:
            tap.on_step(sim)
        h_d = ap.rows[-1][sig.H_D]
        if diverged(sim.x, h_d):
            is_diverged = True
            break
        if progress is not None and sim.k % every == 0:
            progress(sim.k, sim.steps, sim.history[sim.k - 1, hc.C_H] - h_d)
    wall = time.perf_counter() - t0
    for tap in (*taps_s, *taps_a):
        tap.close()
    hist, aph = sim.flown(), ap.history()
    is_diverged = is_diverged or sim.diverged
    metrics = tm.compute(hist, aph, is_diverged, sc.duration_s, sc.disturbances.pulse_start_s)
    failures = {"injected": sim.failures.report(), "detected": ap.health.report()} if from_sensors else None
    return FlightResult(sc, params, hist, aph, metrics, wall, protocol.value, failures, sim.sensors_flown())


def reference_run(sc: Scenario, params: ControllerParams | None = None,
                  rate_hz: float = 100_000.0) -> FlightResult:
    """The 10 µs-step stand-in for the continuous-time design: exact states, no codec,
    explicit-Euler FTCD with one sub-step, same plant (RK4 at the 10 µs step)."""
    params = params or ControllerParams()
    params = dataclasses.replace(params, ftcd=params.ftcd.replace(substeps=1.0, scheme=0.0))
    return fly_compiled(sc.with_rate(rate_hz), params, wire=False)


__all__ = ["fly_compiled", "reference_run", "FlightResult", "ControllerKind", "plant_arrays"]
