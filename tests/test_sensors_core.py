"""The autopilot core in sensors mode (issue 13): HIL_SENSOR answered through the INS,
HIL_GPS taken unanswered, the other protocol's messages ignored and counted, the reset bit,
the journal replayed bit for bit. Flights are lockstep in memory against the simulator core
in sensors mode (sitl.sensors models)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import took

from autopilot import ins
from autopilot import signals as sig
from autopilot.controller import ControllerParams
from autopilot.core import AutopilotCore
from sitl import scenario
from sitl.flight import replay as rp
from sitl.link import hil
from sitl.simulator import SimulatorCore
from telemetry import journal, rundir

SENSORS = hil.Protocol.SENSORS


def short(duration_s: float):
    return dataclasses.replace(scenario.load(), duration_s=duration_s)


def noiseless(sc):
    return dataclasses.replace(sc, sensors=sc.sensors.noiseless())


def fly(ap: AutopilotCore, sim: SimulatorCore, record=None, steps: int | None = None) -> None:
    """Lockstep: every frame of a step to the core, its reply to the simulator."""
    n = 0
    while not sim.done and (steps is None or n < steps):
        reply = None
        for f in sim.frames():
            got = ap.receive(f, None)
            if record is not None:
                record(0.0, f, got)
            reply = got or reply
        assert reply is not None and took(sim, reply)
        n += 1


def test_sensor_samples_are_answered_and_fixes_are_not():
    sc = short(0.5)
    ap = AutopilotCore(ControllerParams(), sc, protocol="sensors")
    sim = SimulatorCore(sc, protocol=SENSORS)
    replies = fixes = 0
    while not sim.done:
        reply = None
        for f in sim.frames():
            got = ap.receive(f)
            if hil.decode(f).msgid == hil.HIL_GPS.msgid:
                fixes += 1
                assert got is None and ap.last_drop is None
            else:
                replies += got is not None
                reply = got
        assert took(sim, reply)
    assert replies == sc.steps == len(ap.rows)
    # fixes at 0, 0.1, ..., 0.4 s; the first comes before the first sample: nothing to fuse into
    assert fixes == 5 and ap.gps_fixes == 4 and ap.ignored == {"HIL_GPS": 1}
    assert not ap.rejected
    assert ap.failsafe_report()["protocol"] == "sensors"


def test_hil_state_in_sensors_mode_and_hil_sensor_in_state_mode_are_ignored_and_counted():
    sc = short(0.1)
    sim = SimulatorCore(sc)
    state = sim.state_frame()
    sensor = SimulatorCore(sc, protocol=SENSORS).frames()[-1]
    ap_s = AutopilotCore(ControllerParams(), sc, protocol="sensors")
    assert ap_s.receive(state) is None and ap_s.ignored == {"HIL_STATE": 1} and not ap_s.rejected
    assert not ap_s.rows
    ap_t = AutopilotCore(ControllerParams(), sc)
    assert ap_t.receive(sensor) is None and ap_t.ignored == {"HIL_SENSOR": 1} and not ap_t.rejected
    assert ap_t.receive(state) is not None and len(ap_t.rows) == 1      # its own message flies
    # a refusal is still a refusal: a HIL_SENSOR from another system
    other = SimulatorCore(sc, sysid=7, protocol=SENSORS)
    assert ap_s.receive(other.frames()[-1]) is None and ap_s.rejected[hil.Drop.WRONG_SOURCE] == 1


def test_a_fix_before_the_first_sample_is_ignored():
    sc = short(0.1)
    ap = AutopilotCore(ControllerParams(), sc, protocol="sensors")
    g = np.zeros(hil.N_GPS)
    g[hil.GPS_FIX] = hil.GPS_FIX_3D
    assert ap.receive(hil.encode_hil_gps(0, g, 0, hil.SIM_SYSID, hil.SIM_COMPID)) is None
    assert ap.gps_fixes == 0 and ap.ignored == {"HIL_GPS": 1}


def test_reset_bit_reinitialises_the_ins_and_the_law():
    sc = short(2.0)
    ap = AutopilotCore(ControllerParams(), sc, protocol="sensors")
    sim = SimulatorCore(noiseless(sc), protocol=SENSORS)
    fly(ap, sim, steps=1000)
    assert ap.reinits == 0 and ap.s_ins[ins.S_K] == 999
    frames = sim.frames()
    v = hil.decode(frames[-1]).fields
    imu = np.array([*v[1:14], v[14]], dtype=float)
    imu[hil.IMU_P_ABS_PA] *= 100.0
    imu[hil.IMU_P_DIFF_PA] *= 100.0
    imu[hil.IMU_FIELDS] = hil.UPDATED_ALL | hil.UPDATED_RESET
    reset = hil.encode_hil_sensor(v[0], imu, 9, hil.SIM_SYSID, hil.SIM_COMPID)
    assert ap.receive(reset) is not None
    assert ap.reinits == 1 and ap.s_ins[ins.S_K] == 0      # the INS aligned again at this sample


def test_a_sensors_mode_flight_replays_bit_for_bit(tmp_path):
    """The core's journal of a sensors-mode flight (HIL_SENSOR and HIL_GPS records) fed to a
    fresh core built from its header gives every reply again."""
    sc = short(1.0)
    params = ControllerParams()
    ap = AutopilotCore(params, sc, protocol="sensors")
    path = tmp_path / journal.FILENAME
    w = journal.JournalWriter(path, {"scenario": rundir.jsonable(sc), "params": rundir.jsonable(params),
                                     "core": rundir.jsonable(ap.options), "clock": "none"})
    fly(ap, SimulatorCore(sc, protocol=SENSORS), record=w.receive)
    w.close()
    header, records = journal.read(path)
    assert header["core"]["protocol"] == "sensors"
    res = rp.replay(header, records)
    assert res.reproduced and res.frames_compared == sc.steps == res.steps, res.difference
    # and it can fail: the same records replayed with another INS gain differ at once
    res2 = rp.replay(header, records, [rp.Override("INS_Q_LPF", 50.0)])
    assert not res2.reproduced and res2.difference.step == 1


@pytest.mark.parametrize("protocol", ["state", "sensors"])
def test_history_records_the_estimate_the_law_flew_on(protocol):
    sc = short(0.3)
    ap = AutopilotCore(ControllerParams(), sc, protocol=protocol)
    if protocol == "sensors":
        fly(ap, SimulatorCore(noiseless(sc), protocol=SENSORS))
    else:
        sim = SimulatorCore(sc)
        while not sim.done:
            sim.receive(ap.receive(sim.state_frame()))
    rows = ap.history()
    assert rows.shape[1] == sig.N_OUT
    # θ̂ and q̂ are what the estimator handed on: the wire's in state mode, the INS's else
    assert np.all(np.isfinite(rows[:, sig.THETA_EST])) and np.ptp(rows[:, sig.THETA_EST]) > 0
    snap = ap.snapshot()
    assert snap.state[2] == pytest.approx(rows[-1, sig.THETA_EST], abs=1e-6)


@pytest.mark.e2e
def test_two_process_lockstep_from_sensors_equals_in_process_and_replays(tmp_path):
    """Both children with --protocol sensors over UDP: the flight is the in-process one to
    the bit (metrics) and the autopilot's journal replays every reply."""
    from sitl.flight import in_process, launcher

    sc = short(3.0)
    summary, out, status = launcher.fly_two_process(sc, ControllerParams(), None, str(tmp_path / "run"),
                                                    timeout_s=60.0, child_args=["--protocol", "sensors"],
                                                    autopilot_args=["--no-gcs"])
    assert status == 0
    ref = in_process.fly(sc, protocol="sensors").metrics
    for k in ("max_abs_error_m", "elevator_total_variation_deg", "est_h_rms_error_after_2s_m",
              "est_theta_max_abs_error_after_2s_rad"):
        assert summary[k] == ref[k], k
    header, records = journal.read(out / journal.FILENAME)
    res = rp.replay(header, records)
    assert res.reproduced and res.steps == sc.steps
