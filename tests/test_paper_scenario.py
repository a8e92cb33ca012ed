"""End-to-end: the paper's Section 5 scenario through the MAVLink codec meets the paper's
claims (Figure 3: |e| < 0.5 m, within ±0.2 m after 20 s; Figure 9: ESO tracks after 2 s),
at 1 kHz and 500 Hz; the compiled loop equals the byte path bit for bit; smoothness against
the 10 µs reference; all 64 uncertainty corners stay bounded."""

import dataclasses
import math

import numpy as np
import pytest

from sitl import scenario
from sitl.flight import compare
from sitl.flight.in_process import fly, fly_compiled, reference_run
from telemetry import history as hc


@pytest.fixture(scope="module")
def paper():
    return scenario.load()


@pytest.mark.parametrize("rate_hz", [1000.0, 500.0])
def test_paper_claims_hold_through_the_mavlink_codec(paper, rate_hz):
    r = fly(paper.with_rate(rate_hz))
    m = r.metrics
    assert not m["diverged"] and m["sim_seconds"] == pytest.approx(100.0)
    assert m["max_abs_error_m"] < 0.5                      # Figure 3 claim
    assert m["max_abs_error_after_20s_m"] < 0.2            # ±0.2 m for t > 20 s
    assert m["max_abs_elevator_deg"] < 25.0                # inside the saturation
    assert m["survived_pulse"] and m["max_abs_error_after_pulse_m"] < 0.2
    # ESO tracks the true compound disturbances after 2 s (Figure 9): rms error well
    # below the signal's rms in both loops
    assert m["eso_mu_rms_error_after_2s"] < 0.15 * m["d_mu_rms_after_2s"]
    assert m["eso_q_rms_error_after_2s"] < 0.15 * m["d_q_rms_after_2s"]
    # the true disturbances are what the scenario injects plus the 15 % model error
    t = r.sim[:, hc.C_T]
    d_ext = 0.5 * np.sin(0.3 * t) + 2.5 * np.exp(-0.2 * t) * np.sin(1.2 * t)
    assert np.allclose(r.sim[:, hc.C_DMU_EXT], d_ext, atol=1e-12)


def test_compiled_loop_equals_the_frame_path_bit_for_bit(paper):
    sc = dataclasses.replace(paper, duration_s=20.0)
    a, b = fly(sc), fly_compiled(sc, wire=True)
    assert np.array_equal(a.sim, b.sim) and np.array_equal(a.ap, b.ap)
    c = fly_compiled(sc, wire=False)  # exact states: a genuinely different run
    assert not np.array_equal(a.sim, c.sim)


def test_smoothness_close_to_the_10us_reference(paper):
    # 10 s window (the 10 µs reference costs a million steps per simulated 10 s)
    sc = dataclasses.replace(paper, duration_s=10.0)
    wire = fly_compiled(sc).metrics
    ref = reference_run(sc).metrics
    assert not ref["diverged"] and not wire["diverged"]
    assert wire["elevator_total_variation_deg"] <= 3.0 * ref["elevator_total_variation_deg"]
    assert wire["peak_abs_q_after_2s_deg_s"] <= 1.5 * ref["peak_abs_q_after_2s_deg_s"]
    # and tracking is as good as the reference's within a few millimetres
    assert abs(wire["max_abs_error_m"] - ref["max_abs_error_m"]) < 0.01


@pytest.mark.e2e
def test_all_64_uncertainty_corners_stay_bounded(paper):
    rows = compare.corners(paper, workers=2)
    assert len(rows) == 64
    assert len({tuple(r["signs"]) for r in rows}) == 64
    assert not any(r["diverged"] for r in rows)
    worst = compare.worst(rows)
    assert worst["max_abs_error_m"] < 0.5 and worst["max_abs_error_after_20s_m"] < 0.2
    assert all(math.isfinite(r["elevator_total_variation_deg"]) for r in rows)
