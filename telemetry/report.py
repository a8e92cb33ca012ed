"""Flight report: figures mirroring Deng et al. 2020 (Figures 3-9, and Figure 10 for estimation) plus a metrics summary.

:func:`make_report` reads one or more run directories (:mod:`telemetry.rundir`), overlays
them and writes to ``out_dir``::

    fig3_altitude.png                  (a) h and h_d, (b) h - h_d, (c) h - h_d for t > 20 s
    fig4_flight_path_angle.png         flight path angle mu [deg]
    fig5_angle_of_attack.png           angle of attack alpha [deg]
    fig6_pitch_rate.png                pitch rate q [deg/s]
    fig7_elevator.png                  elevator delta1 [deg]
    fig8_differentiator_outputs.png    FTCD outputs x_mu_r, x_theta_r, x_q_r
    fig9_disturbance_estimates.png     true compound disturbances vs ESO estimates
    fig10_estimation_error.png         estimate − truth of h, μ, θ, q the law flew on (the INS
                                       and estimator in sensors mode; the estimator in state mode)
    fig11_error_comparison.png         h − h_d of every run against time: (a) linear, (b) |e| on a
                                       log axis (the paper law's centimetres beside PX4's metres),
                                       (c) |e| around the pulse with each run's settling band
    summary.md                         key metrics per run, checked against the paper's claims
    summary.json                       the same, machine-readable (NaN -> null)

Figures are drawn on the Agg canvas directly (no pyplot, no global backend change), so
the module is headless and safe to import anywhere. Long histories are reduced to a
per-bucket min/max envelope before plotting: peaks and chattering bands survive, and a
100 000-row run plots in well under a second.

The parts, one module each: :mod:`telemetry.report_runs` (the run directories read, the paper's
claims), :mod:`telemetry.report_plot` (decimation, axes, the pulse windows, the canvas),
:mod:`telemetry.report_figures` (Figures 3-10), :mod:`telemetry.report_comparison` (the
comparison table and Figure 11) and :mod:`telemetry.report_summary` (summary.md, summary.json).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sitl.aircraft import R2D
from telemetry.report_comparison import _fig11
from telemetry.report_figures import _fig3, _fig8, _fig9, _fig10, _state_figure
from telemetry.report_plot import _fmt_num, _max_abs, _pulse
from telemetry.report_runs import ESO_STARTUP_S, _runs
from telemetry.report_summary import _summary_json, _summary_md

FIGURES = ("fig3_altitude.png", "fig4_flight_path_angle.png", "fig5_angle_of_attack.png",
           "fig6_pitch_rate.png", "fig7_elevator.png", "fig8_differentiator_outputs.png",
           "fig9_disturbance_estimates.png", "fig10_estimation_error.png",
           "fig11_error_comparison.png")


def make_report(run_dirs: list[str | Path], out_dir: str | Path,
                labels: list[str] | None = None) -> dict:
    """Write Figures 3-11 (PNG), summary.md and summary.json for the runs into ``out_dir``.

    Runs are overlaid in the given order (put the proposed controller first: its reference
    h_d is the one drawn). Labels default to config['label'], then metrics['controller'],
    then the directory name. Raises ValueError for an empty list, a label count mismatch,
    or a missing/invalid run directory.

    Returns ``{'figures': [Path, ...], 'summary_md': Path, 'summary_json': Path}``.
    """
    runs = _runs(run_dirs, labels)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"output path exists and is not a directory: {out}")
    out.mkdir(parents=True, exist_ok=True)
    t_max = max(r.t_end for r in runs)
    pulse = _pulse(runs)

    figs = [
        _fig3(runs, out / FIGURES[0], t_max, pulse),
        _state_figure(runs, out / FIGURES[1], t_max, pulse, "mu_rad", R2D,
                 "Flight path angle μ (cf. Deng et al. 2020, Fig. 4)", "flight path angle μ (deg)"),
        _state_figure(runs, out / FIGURES[2], t_max, pulse, "alpha_rad", R2D,
                 "Angle of attack α (cf. Deng et al. 2020, Fig. 5)", "angle of attack α (deg)",
                 stat=lambda r, y: f"range {_fmt_num(np.nanmin(y))}…{_fmt_num(np.nanmax(y))}°"),
        _state_figure(runs, out / FIGURES[3], t_max, pulse, "q_rad_s", R2D,
                 "Pitch rate q (cf. Deng et al. 2020, Fig. 6)", "pitch rate q (deg/s)",
                 stat=lambda r, y: f"peak |q| for t > {ESO_STARTUP_S:g} s = "
                 f"{_fmt_num(_max_abs(y[r.t > ESO_STARTUP_S]), '°/s')}"),
        _state_figure(runs, out / FIGURES[4], t_max, pulse, "delta1_rad", R2D,
                 "Elevator deflection δ1 (cf. Deng et al. 2020, Fig. 7)",
                 "elevator δ1 (deg)",
                 stat=lambda r, y: f"max |δ1| = {_fmt_num(_max_abs(y), '°')}"),
        _fig8(runs, out / FIGURES[5], t_max, pulse),
        _fig9(runs, out / FIGURES[6], t_max, pulse),
        _fig10(runs, out / FIGURES[7], t_max, pulse),
        _fig11(runs, out / FIGURES[8], t_max, pulse),
    ]
    md = _summary_md(runs, figs, out / "summary.md", pulse)
    js = _summary_json(runs, out / "summary.json", pulse)
    return {"figures": figs, "summary_md": md, "summary_json": js}
