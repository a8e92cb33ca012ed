"""A constant loop delay (sitl/loop_delay.py, issue 21 item 5): the queue's semantics, the simulator
flying each actuator at exactly its time_usec + D, the auto delay from the line's arithmetic, the
command-line resolution, and 115200 baud flown with it: in memory through the serial-line model
on the simulation clock (deterministic), and once in real time over a pty (e2e)."""

import dataclasses

import numpy as np
import pytest
from conftest import cli

from autopilot.controller import ControllerParams
from sitl import scenario
from sitl.aircraft import U_DELTA1
from sitl.flight.link_model import LinkFaults
from sitl.flight.memory_link import fly_link
from sitl.link import hil
from sitl.link.serial_link import LOOP_DELAY_SLACK_S, auto_loop_delay_periods, hil_step_bytes, wire_time_s
from sitl.loop_delay import ControlQueue
from sitl.simulator import SimulatorCore


def c(v: float) -> np.ndarray:
    return np.full(16, v)


def test_the_queue_flies_each_control_at_its_slot_and_counts_late_and_superseded():
    q = ControlQueue(2000)
    assert q.due(0) is None  # nothing yet: the control flown goes on
    q.push(0, c(0.0))
    q.push(1000, c(1.0))
    assert q.due(1000) is None  # 0 + 2000 > 1000: not its slot yet
    assert q.due(2000)[0] == 0.0 and q.flown_us == 0
    assert q.due(3000)[0] == 1.0 and q.flown_us == 1000
    assert q.due(4000) is None and q.flown_us == 1000  # the control for 2000 did not come: held
    q.push(2000, c(2.0))  # came after its slot (4000): flown at the next tick
    q.push(3000, c(3.0))
    q.push(4000, c(4.0))
    assert q.due(5000)[0] == 3.0  # 2000 was overtaken by 3000, due at 5000 too
    assert q.report() == {"delay_ms": 2.0, "on_time": 3, "late": 0, "superseded": 1, "waiting": 1}
    assert q.due(7000)[0] == 4.0  # flown a tick after its slot
    assert q.report()["late"] == 1 and len(q) == 0
    with pytest.raises(ValueError):
        ControlQueue(0)


def _controls(sim: SimulatorCore, elevator: float) -> np.ndarray:
    controls = np.zeros(16)
    controls[int(sim.cmap[hil.CM_ELEVATOR])] = elevator
    return controls


def _reply(sim: SimulatorCore, time_usec: int, elevator: float) -> bytes:
    return hil.encode_hil_actuator_controls(
        time_usec, _controls(sim, elevator), hil.MODE_ARMED_HIL, 0, 0, hil.AUTOPILOT_SYSID, hil.AUTOPILOT_COMPID
    )


@pytest.mark.parametrize("n", [1, 2, 3])
def test_the_real_time_simulator_flies_every_control_at_age_d_whenever_it_arrived(n):
    """Replies arriving anywhere within their budget (0 to n − 1 ticks after their state, in order)
    are each flown exactly D = n T after the state they answer: the control flown over period k is
    the one for t_(k−n), its age D in every period."""
    sc = dataclasses.replace(scenario.load().with_rate(100.0), duration_s=1.0)
    T = sc.period_us
    sim = SimulatorCore(sc, lockstep=False, loop_delay_us=n * T)
    rng = np.random.default_rng(3)
    pending: list[tuple[int, int]] = []  # (arrival step, time_usec answered)
    sim.receive(_reply(sim, 0, -4 / 256))  # the first control flies at once (it starts the clock)
    flown, last = [], 0

    def code(j: int) -> float:  # small (the plant stays in its envelope), exact in float32
        return ((j % 8) - 4) / 256

    for k in range(sc.steps):
        if k:
            last = max(last, k + int(rng.integers(0, n)))  # delivered 0 .. n − 1 ticks later, FIFO
            pending.append((last, sim.t_us))
        for item in [p for p in pending if p[0] == k]:
            sim.receive(_reply(sim, item[1], code(item[1] // T)))  # the elevator says which step it answers
            pending.remove(item)
        sim.advance_holding()
        flown.append(sim.u[U_DELTA1])  # what period k was flown with
    expect = [
        hil.controls_to_actuators(_controls(sim, code(max(k - n, 0))), sim.cmap)[U_DELTA1] for k in range(sc.steps)
    ]
    assert flown == expect
    assert np.all(sim.control_age_us[n:] == n * T) and np.all(sim.control_age_us[:n] == np.arange(n) * T)
    assert sim.queue.report() | {"waiting": 0} == {
        "delay_ms": n * T * 1e-3,
        "on_time": sc.steps - 1 - n,
        "late": 0,
        "superseded": 0,
        "waiting": 0,
    }
    assert sim.rejected == {} and sim.held == n and not sim.diverged  # ticks 1 .. n hold the first control


def test_auto_delay_holds_the_round_trips_wire_time_and_slack():
    b = hil_step_bytes(signed=True)
    assert auto_loop_delay_periods(115200, 1 / 80, signed=True) == 2  # 25 ms at 80 Hz
    assert auto_loop_delay_periods(115200, 1 / 100, signed=False) == 3  # 30 ms at 100 Hz unsigned
    for baud, rate in ((921600, 625), (460800, 320), (115200, 80), (57600, 40)):
        n = auto_loop_delay_periods(baud, 1 / rate, signed=True)
        wire = wire_time_s(b["state"] + b["controls"], baud)
        assert (n + 1) / rate >= wire + LOOP_DELAY_SLACK_S > n / rate or n == 1  # the smallest n whose budget holds it
    assert auto_loop_delay_periods(115200, 1 / 80, signed=True, usb_frame_s=0.001) >= 2


def test_the_options_refuse_what_cannot_fly(env):
    import subprocess

    for args, why in ((("25", "--in-process"), "for real time"),
                      (("auto", "--real-time"), "serial line"),
                      (("2", "--real-time", "--rate", "100"), "less than one period")):
        p = subprocess.run(cli("fly", "--loop-delay-ms", *args, "--duration", "1"),
                           env=env, capture_output=True, text=True, timeout=120)
        assert p.returncode == 2 and why in p.stderr, p.stderr


def _fly_115200(rate_hz: float, loop_delay: bool, jitter_ms: float = 0.0, duration_s: float = 30.0):
    sc = dataclasses.replace(scenario.load().with_rate(rate_hz), duration_s=duration_s)
    f = LinkFaults(baud=115200, jitter_s=jitter_ms * 1e-3, in_order=True)
    n = auto_loop_delay_periods(115200, sc.period_us * 1e-6) if loop_delay else 0
    return fly_link(sc, ControllerParams(), f, f, seed=1, loop_delay_us=n * sc.period_us), n


def test_115200_baud_with_the_loop_delay_flies_in_band_through_the_line_model():
    """The serial-line model at 115200 baud on the simulation clock (deterministic: no machine
    load), 80 Hz with 10 ms of FIFO jitter each way: without the loop delay the control's age
    straddles one and two periods and the flight is lost or worse; with it (auto: 2 periods, 25 ms)
    the controls fly at D, the autopilot predicts over exactly D, and the paper's band holds."""
    r, n = _fly_115200(80.0, True, jitter_ms=10.0)
    assert n == 2
    assert not r["diverged"] and r["max_abs_error_m"] < 0.5 and r["max_abs_error_after_20s_m"] < 0.2, r
    age = r["sim_report"]["control_age_ms"]
    q = r["sim_report"]["loop_delay"]
    assert age["p50"] == 25.0 and q["on_time"] > 0.9 * 30 * 80  # constant D but for the few late ones
    assert r["autopilot_link"]["predicted_periods"] == n  # and predicted over exactly it
    free, _ = _fly_115200(80.0, False, jitter_ms=10.0)
    ages = free["sim_report"]["control_age_periods"]
    flown = free["sim_report"]["steps"]
    assert sum(1 for v in ages.values() if v > 0.1 * flown) >= 2  # without it: the age straddles 1 and 2 periods
    assert free["diverged"] or free["max_abs_error_m"] > r["max_abs_error_m"]


def test_with_the_loop_delay_jitter_within_the_budget_does_not_change_the_flight():
    """Every control flies at D whatever its arrival time, so 10 ms of FIFO jitter each way on the
    115200-baud line flies the same flight as none, to the bit (whole-run metrics compared)."""
    keys = ("max_abs_error_m", "max_abs_error_after_20s_m", "rms_error_m", "max_abs_elevator_deg")
    clean, _ = _fly_115200(80.0, True, jitter_ms=0.0, duration_s=10.0)
    jittered, _ = _fly_115200(80.0, True, jitter_ms=10.0, duration_s=10.0)
    assert jittered["sim_report"]["loop_delay"]["late"] == 0
    assert {k: clean[k] for k in keys} == {k: jittered[k] for k in keys}
    assert clean["sim_report"]["control_age_ms"] == jittered["sim_report"]["control_age_ms"]


@pytest.mark.e2e
def test_real_time_115200_baud_over_a_pty_flies_in_band_with_the_default_loop_delay(tmp_path, env):
    """``fly --link pty --baud 115200 --rate 80 --real-time``: the default is the auto loop delay
    there (2 periods, 25 ms); 25 s of the paper scenario in the band (5 s past the 20 s the
    tighter band starts at), every control at 25 ms but the few that came late for their slot."""
    import json
    import subprocess

    p = subprocess.run(
        cli(
            "fly",
            "--link",
            "pty",
            "--baud",
            "115200",
            "--rate",
            "80",
            "--real-time",
            "--duration",
            "25",
            "--json",
            "--quiet",
            "--no-gcs",
            "--out",
            str(tmp_path / "rt"),
        ),
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )
    s = json.loads(p.stdout)
    assert p.returncode == 0, (p.stderr[-2000:], {k: s.get(k) for k in ("diverged", "max_abs_error_m")})
    assert s["loop_delay_ms"] == 25.0
    assert not s["diverged"] and s["max_abs_error_m"] < 0.5 and s["max_abs_error_after_20s_m"] < 0.2
    q = s["sim_report"]["loop_delay"]
    assert q["on_time"] > 0.5 * 25 * 80 and s["sim_report"]["control_age_ms"]["p50"] == 25.0
    assert s["autopilot_link"]["predicted_periods"] == 2
    from sitl.flight import replay  # and the session replays bit for bit: LINK_DELAY_MS = D is in the journal
    from telemetry import journal

    assert replay.replay(*journal.read(tmp_path / "rt" / journal.FILENAME)).reproduced
