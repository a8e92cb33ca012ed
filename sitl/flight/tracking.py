"""Tracking error on the simulation clock: h − h_d against the reference filter stepped once a
period, whatever states reached the autopilot (under loss it writes one row per state it
received, not one per step).
"""

from __future__ import annotations

import math

import numpy as np

from autopilot.reference import discretise, scheduled_reference
from sitl.link.units import wire_altitude_m


def ideal_reference(sc, params) -> np.ndarray:
    """h_d [m] at every step on the simulation clock: the autopilot's reference filter started
    at rest at the wire altitude of t = 0 and stepped once per period with the scheduled
    command. Tracking error against it does not depend on which states reached the autopilot
    (its own h_d rows are one per state it received, not one per step)."""
    return scheduled_reference(discretise(params.reference, sc.period_us * 1e-6), sc.command_array(),
                               wire_altitude_m(sc.h0_m), sc.h0_m, sc.period_us, sc.steps)[:, 0]


def tracking(sc, params, sim_hist: np.ndarray) -> dict:
    """Tracking metrics of a flown history against :func:`ideal_reference`."""
    from telemetry import history as hc

    n = len(sim_hist)
    e = sim_hist[:, hc.C_H] - ideal_reference(sc, params)[:n]
    t = sim_hist[:, hc.C_T]
    late = e[t > 20.0]
    return {"max_abs_error_m": float(np.max(np.abs(e))) if n else math.nan,
            "max_abs_error_after_20s_m": float(np.max(np.abs(late))) if late.size else math.nan,
            "rms_error_m": float(np.sqrt(np.mean(e * e))) if n else math.nan,
            "max_abs_elevator_deg": float(np.degrees(np.max(np.abs(sim_hist[:, hc.C_D1])))) if n else math.nan,
            "sim_seconds": n * sc.period_us * 1e-6}


def after_gap(sc, params, sim_hist: np.ndarray, t_back_s: float, band_m: float = 0.2) -> dict:
    """|h − h_d| against :func:`ideal_reference` (never a rejoining autopilot's own reference)
    around a link that came back at ``t_back_s`` [s]: at that step, its maximum after, and how
    long after it the error was last outside ``band_m`` [m] (0: never)."""
    from telemetry import history as hc

    e = np.abs(sim_hist[:, hc.C_H] - ideal_reference(sc, params)[:len(sim_hist)])
    t = sim_hist[:, hc.C_T]
    i = int(np.searchsorted(t, t_back_s))
    if i >= len(t):
        return {"error_at_reconnect_m": math.nan, "max_abs_error_after_m": math.nan, "back_in_band_s": math.nan}
    out = np.nonzero(e[i:] > band_m)[0]
    return {"error_at_reconnect_m": float(e[i]), "max_abs_error_after_m": float(e[i:].max()),
            "back_in_band_s": float(t[i + out[-1]] - t_back_s) if out.size else 0.0}
