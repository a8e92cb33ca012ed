"""Run against run (e.g. paper law vs PX4) in the flight report (:mod:`telemetry.report`): the comparison
table (:func:`comparison`) and Figure 11, h − h_d of every run."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from telemetry import metrics as tm
from telemetry.report_plot import (
    _fmt_num,
    _legend,
    _mark_pulse,
    _max_abs,
    _new_figure,
    _no_data,
    _plot_run,
    _save,
    _style,
)
from telemetry.report_runs import PAPER_BAND_AFTER_20S_M, PAPER_BAND_START_S, PAPER_MAX_ERROR_M, _cell, _Run, as_float


def _error(r: _Run) -> np.ndarray:
    return r.sim["h_m"] - r.ap["h_d_m"]


def _fig11(runs, out: Path, t_max: float, pulse) -> Path:
    """h − h_d of every run (paper law and PX4 on one page): linear, |e| on a log axis, and |e|
    over the :func:`telemetry.metrics.pulse_response` windows with each run's settling band."""
    fig = _new_figure(12.0, 11.0)
    fig.suptitle("Altitude tracking error h − h_d, run against run (e.g. paper law vs PX4)", fontsize=13)
    a, b, c = fig.subplots(3, 1)
    full = (0.0, t_max)
    floor = 1e-4
    for r in runs:
        e = _error(r)
        _plot_run(a, r, e, r.legend(f"max |e| = {_fmt_num(_max_abs(e), ' m')}, "
                                    f"RMS = {_fmt_num(float(np.sqrt(np.nanmean(e ** 2))), ' m')}"))
        _plot_run(b, r, np.maximum(np.abs(e), floor))
    a.axhline(0.0, color="k", lw=0.6)
    _mark_pulse(a, pulse, t_max, label=True)
    _style(a, "h − h_d (m)", full, xlabel=False, title="(a) tracking error")
    _legend(a, loc="upper right")
    b.set_yscale("log")
    b.axhline(PAPER_MAX_ERROR_M, color="0.3", ls=":", lw=1.0, label=f"{PAPER_MAX_ERROR_M} m (paper: max |e|)")
    b.axhline(PAPER_BAND_AFTER_20S_M, color="tab:green", ls="--", lw=1.0,
              label=f"{PAPER_BAND_AFTER_20S_M} m (paper: t > {PAPER_BAND_START_S:g} s)")
    _mark_pulse(b, pulse, t_max)
    _style(b, "|h − h_d| (m, log)", full, xlabel=False, title=f"(b) |error| on a log axis (floored at {floor:g} m)")
    _legend(b, loc="lower right")
    if pulse and pulse[0] < t_max:
        w = tm.PULSE_WINDOW_S
        win = (max(0.0, pulse[0] - w), min(t_max, pulse[0] + w))
        c.set_yscale("log")
        for r in runs:
            e = _error(r)
            pr = tm.pulse_response(r.t, e, r.sim.get("q_rad_s", np.zeros_like(e)), pulse[0])
            band = max(tm.PULSE_SETTLE_FACTOR * as_float(pr["before_max_abs_m"]), tm.PULSE_SETTLE_FLOOR_M)
            settle = as_float(pr["settle_s"])
            _plot_run(c, r, np.maximum(np.abs(e), floor), r.legend(
                f"band {_fmt_num(band, ' m')}, settled after {_fmt_num(settle, ' s')}"
                if math.isfinite(settle) else f"band {_fmt_num(band, ' m')}, not settled in {w:g} s"),
                window=win)
            if math.isfinite(band):
                c.hlines(band, pulse[0], win[1], color=r.color, ls="--", lw=1.0)
            if math.isfinite(settle):
                c.axvline(pulse[0] + settle, color=r.color, ls=":", lw=1.0)
        _mark_pulse(c, pulse, t_max)
        _style(c, "|h − h_d| (m, log)", win,
               title=f"(c) the pulse: settling band = max({tm.PULSE_SETTLE_FACTOR:g} × max |e| in the {w:g} s before, "
                     f"{tm.PULSE_SETTLE_FLOOR_M:g} m) (dashed); settled (dotted) = |e| within it to "
                     f"t = {pulse[0] + w:g} s")
        _legend(c, loc="lower right")
    else:
        _no_data(c, "no pitch-moment pulse within the flight")
        _style(c, None, full)
    return _save(fig, out)


#: The comparison table's columns: (key of :func:`comparison`, title).
COMPARISON = (("max_abs_error_m", "max \\|e\\| (m)"), ("max_abs_error_after_20s_m", "max \\|e\\|, t > 20 s (m)"),
              ("rms_error_m", "RMS e (m)"), ("max_abs_elevator_deg", "max \\|δ1\\| (deg)"),
              ("elevator_total_variation_deg", "TV(δ1), t ≥ 2 s (deg)"),
              ("pulse_before_max_abs_m", "pulse: max \\|e\\| 10 s before (m)"),
              ("pulse_after_max_abs_m", "pulse: max \\|e\\| 10 s after (m)"),
              ("pulse_settle_s", "pulse: settling (s)"), ("pulse_q_peak_deg_s", "pulse: peak \\|q\\| after (deg/s)"))


def comparison(r: _Run, pulse) -> dict:
    """One run's row of the comparison table (paper law vs PX4): tracking error e = h − h_d
    (max, t > 20 s, RMS), elevator max and travel (metrics.json), and
    :func:`telemetry.metrics.pulse_response` of e around the pulse (NaN without one)."""
    row = {k: as_float(r.metrics.get(k)) for k, _ in COMPARISON[:5]}
    e = _error(r)
    if pulse and pulse[0] < r.t_end:
        pr = tm.pulse_response(r.t, e, r.sim.get("q_rad_s", np.zeros_like(e)), pulse[0])
    else:
        pr = dict.fromkeys(("before_max_abs_m", "after_max_abs_m", "settle_s", "q_peak_deg_s"), math.nan)
    row.update({f"pulse_{k}": v for k, v in pr.items()})
    row["autopilot"] = str(r.metrics.get("autopilot") or "ours")
    row["rate_hz"] = as_float(r.metrics.get("rate_hz"))
    return row


def _comparison_md(runs: list[_Run], pulse) -> list[str]:
    lines = ["## Comparison (e.g. paper law vs PX4, same plant and scenario)", "",
             "| run | autopilot | rate (Hz) | " + " | ".join(t for _, t in COMPARISON) + " |",
             "|" + "---|" * (3 + len(COMPARISON))]
    for r in runs:
        c = comparison(r, pulse)
        lines.append(f"| {r.label.replace('|', chr(92) + '|')} | {c['autopilot']} | {_cell(c['rate_hz'])} | "
                     + " | ".join(_cell(c[k]) for k, _ in COMPARISON) + " |")
    w, floor = tm.PULSE_WINDOW_S, tm.PULSE_SETTLE_FLOOR_M
    lines += ["", f"e = h − h_d against each run's own h_d (the paper's reference filter for both). Pulse "
              f"columns over {w:g} s windows either side of the pulse start t_p: settling = the time from "
              f"t_p until |e| stays within B = max({tm.PULSE_SETTLE_FACTOR:g} × max |e| over [t_p − {w:g}, t_p), "
              f"{floor:g} m) up to "
              f"t_p + {w:g} s (0: never left B; —: still outside B at t_p + {w:g} s, or no pulse in the "
              "flight). Figure 11 draws it.", ""]
    return lines
