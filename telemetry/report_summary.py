"""The flight report's summary (:mod:`telemetry.report`): key metrics per run checked against the paper's
claims (Deng et al. 2020, Section 5), as summary.md and summary.json."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from telemetry import rundir
from telemetry.report_comparison import _comparison_md, comparison
from telemetry.report_plot import _max_abs
from telemetry.report_runs import (
    PAPER_BAND_AFTER_20S_M,
    PAPER_BAND_START_S,
    PAPER_MAX_ELEVATOR_DEG,
    PAPER_MAX_ERROR_M,
    _cell,
    _has_eso,
    _Run,
)

_ROWS = (  # (metric key, row title, paper value for the proposed controller)
    ("controller", "Controller", "ESO backstepping"),
    ("scenario", "Scenario", "Section 5"),
    ("sim_seconds", "Simulated time (s)", "100"),
    ("diverged", "Diverged", "no"),
    ("max_abs_error_m", "Max \\|h − h_d\\| (m)", f"< {PAPER_MAX_ERROR_M}"),
    ("max_abs_error_after_20s_m", "Max \\|h − h_d\\|, t > 20 s (m)", f"≤ {PAPER_BAND_AFTER_20S_M}"),
    ("rms_error_m", "RMS h − h_d (m)", "—"),
    ("max_abs_error_after_pulse_m", "Max \\|h − h_d\\| after the pulse (m)", "—"),
    ("max_abs_elevator_deg", "Max \\|δ1\\| (deg)", f"{PAPER_MAX_ELEVATOR_DEG}"),
    ("elevator_total_variation_deg", "δ1 total variation, t ≥ 2 s (deg)", "—"),
    ("peak_abs_q_after_2s_deg_s", "Peak \\|q\\|, t > 2 s (deg/s)", "—"),
    ("alpha_min_deg", "α min (deg)", "—"),
    ("alpha_max_deg", "α max (deg)", "—"),
    ("eso_mu_rms_error_after_2s", "RMS d_μ − d̂_μ, t > 2 s (rad/s)", "small"),
    ("eso_mu_max_abs_error_after_2s", "Max \\|d_μ − d̂_μ\\|, t > 2 s (rad/s)", "—"),
    ("eso_q_rms_error_after_2s", "RMS d_q − d̂_q, t > 2 s (rad/s²)", "small"),
    ("eso_q_max_abs_error_after_2s", "Max \\|d_q − d̂_q\\|, t > 2 s (rad/s²)", "—"),
    ("est_h_max_abs_error_after_2s_m", "Max \\|ĥ − h\\|, t > 2 s (m)", "—"),
    ("est_h_rms_error_after_2s_m", "RMS ĥ − h, t > 2 s (m)", "—"),
    ("est_mu_max_abs_error_after_2s_rad", "Max \\|μ̂ − μ\\|, t > 2 s (rad)", "—"),
    ("est_mu_rms_error_after_2s_rad", "RMS μ̂ − μ, t > 2 s (rad)", "—"),
    ("est_theta_max_abs_error_after_2s_rad", "Max \\|θ̂ − θ\\|, t > 2 s (rad)", "—"),
    ("est_theta_rms_error_after_2s_rad", "RMS θ̂ − θ, t > 2 s (rad)", "—"),
    ("est_q_max_abs_error_after_2s_rad_s", "Max \\|q̂ − q\\|, t > 2 s (rad/s)", "—"),
    ("est_q_rms_error_after_2s_rad_s", "RMS q̂ − q, t > 2 s (rad/s)", "—"),
    ("real_time_factor", "Real-time factor", "—"),
)


def _checks(r: _Run) -> dict:
    """The paper's Section 5 claims evaluated for one run (None: not applicable)."""
    e = r.sim["h_m"] - r.ap["h_d_m"]
    late = r.t > PAPER_BAND_START_S
    max_e = _max_abs(e)
    max_late = _max_abs(e[late]) if np.any(late) else float("nan")
    complete = not r.diverged
    return {
        "max_error_below_0.5m": (bool(max_e < PAPER_MAX_ERROR_M) and complete)
        if math.isfinite(max_e) else None,
        "within_0.2m_after_20s": (bool(max_late <= PAPER_BAND_AFTER_20S_M) and complete)
        if math.isfinite(max_late) else None,
    }


def _summary_md(runs: list[_Run], figures: list[Path], out: Path, pulse=None) -> Path:
    checks = [_checks(r) for r in runs]
    head = ["Metric"] + [r.label.replace("|", "\\|") for r in runs] + ["Paper (proposed)"]
    lines = ["# Flight report", "",
             "Runs compared (cf. Deng et al. 2020, *Appl. Sci.* 10(14) 4884, Section 5):", ""]
    for r in runs:
        lines.append(f"- **{r.label}** — `{r.path}`" + (" — diverged at t = "
                                                         f"{r.t_end:.3g} s" if r.diverged else ""))
    lines += ["", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for key, title, paper in _ROWS:
        if not any(key in r.metrics for r in runs):
            continue
        cells = [_cell(r.metrics.get(key)) if not key.startswith("eso_") or _has_eso(r)
                 else "— (no ESO)" for r in runs]
        lines.append("| " + " | ".join([title] + cells + [paper]) + " |")
    for key, title, paper in (("max_error_below_0.5m", "Meets \\|e\\| < 0.5 m", "yes"),
                              ("within_0.2m_after_20s", "Meets \\|e\\| ≤ 0.2 m for t > 20 s",
                               "yes")):
        cells = []
        for c in checks:
            v = c[key]
            cells.append("n/a (too short)" if v is None else ("**yes**" if v else "no"))
        lines.append("| " + " | ".join([title] + cells + [paper]) + " |")
    lines += ["", "“—”: not available (e.g. the run ended before the window). Errors are true "
              "altitude minus the autopilot's filtered reference h_d at the same step.", ""]
    lines += _comparison_md(runs, pulse)
    lines += ["## Figures", ""]
    for f in figures:
        lines.append(f"- [{f.name}]({f.name})")
    out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return out


def _summary_json(runs: list[_Run], out: Path, pulse=None) -> Path:
    data = [{"label": r.label, "run_dir": str(r.path), "metrics": rundir.jsonable(r.metrics, nonfinite=None),
             "checks": _checks(r), "comparison": rundir.jsonable(comparison(r, pulse), nonfinite=None)}
            for r in runs]
    out.write_text(json.dumps(data, indent=2, sort_keys=False, allow_nan=False) + "\n",
                   encoding="utf-8")
    return out
