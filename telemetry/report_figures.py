"""The flight report's figures after Deng et al. 2020, Figures 3-9, and Figure 10 (estimation error)
(:mod:`telemetry.report`)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from sitl.aircraft import R2D
from telemetry.report_plot import (
    _darker,
    _fit_ylim,
    _fmt_num,
    _legend,
    _mark_pulse,
    _max_abs,
    _new_figure,
    _no_data,
    _note,
    _plot_run,
    _save,
    _style,
    _windows,
    decimate_min_max,
)
from telemetry.report_runs import ESO_STARTUP_S, PAPER_BAND_AFTER_20S_M, PAPER_BAND_START_S, PAPER_MAX_ERROR_M, _has_eso


def _fig3(runs, out: Path, t_max: float, pulse) -> Path:
    fig = _new_figure(11.0, 11.0)
    gs = fig.add_gridspec(3, 1, height_ratios=[1.25, 1.0, 1.0])
    a = fig.add_subplot(gs[0])
    b = fig.add_subplot(gs[1], sharex=a)
    c = fig.add_subplot(gs[2])          # own x-range (t > 20 s)
    fig.suptitle("Altitude tracking (cf. Deng et al. 2020, Fig. 3)", fontsize=13)
    full = (0.0, t_max)

    ref = runs[0]
    for r in runs:
        _plot_run(a, r, r.sim["h_m"], r.legend(prefix="h"))
    a.plot(*decimate_min_max(ref.t, ref.ap["h_d_m"]), "k--", lw=1.2, zorder=3, label="reference h_d")
    for r in runs[1:]:      # a run with a different reference (scenario/filter) shows its own
        n = min(r.t.size, ref.t.size)
        if n and np.nanmax(np.abs(r.ap["h_d_m"][:n] - ref.ap["h_d_m"][:n])) > 1e-6:
            _plot_run(a, r, r.ap["h_d_m"], f"h_d of {r.label}", ls=":", lw=1.2)
    _mark_pulse(a, pulse, t_max, label=True)
    _style(a, "altitude h (m)", full, xlabel=False, title="(a) altitude h and reference h_d")
    _legend(a, loc="lower right")

    errs = [(r, r.sim["h_m"] - r.ap["h_d_m"]) for r in runs]
    for r, e in errs:
        _plot_run(b, r, e, r.legend(f"max |e| = {_fmt_num(_max_abs(e), ' m')}"))
    for s in (1, -1):
        b.axhline(s * PAPER_MAX_ERROR_M, color="0.3", ls=":", lw=1.0,
                  label=f"±{PAPER_MAX_ERROR_M} m (paper: |e| < {PAPER_MAX_ERROR_M} m)"
                  if s > 0 else None)
    if t_max > PAPER_BAND_START_S:
        b.fill_between([PAPER_BAND_START_S, t_max], -PAPER_BAND_AFTER_20S_M,
                       PAPER_BAND_AFTER_20S_M, color="tab:green", alpha=0.18, lw=0,
                       label=f"±{PAPER_BAND_AFTER_20S_M} m band for t > {PAPER_BAND_START_S:g} s")
    b.axhline(0.0, color="k", lw=0.6)
    _mark_pulse(b, pulse, t_max)
    _fit_ylim(b, errs)
    _style(b, "error h − h_d (m)", full, xlabel=False, title="(b) altitude tracking error")
    _legend(b, loc="upper right")

    # (c): the t > 20 s window of the paper's ±0.2 m claim; when no run gets that far, the
    # whole (short) flight against the ±0.5 m claim instead.
    reaches = any(np.any(r.t > PAPER_BAND_START_S) for r, _ in errs)
    t0, band = (PAPER_BAND_START_S, PAPER_BAND_AFTER_20S_M) if reaches else (0.0, PAPER_MAX_ERROR_M)
    win = (t0, max(t_max, t0 + 1.0))
    title = (f"(c) zoom: tracking error for t > {t0:g} s" if reaches else
             f"(c) zoom: tracking error near zero (no run reaches t = {PAPER_BAND_START_S:g} s)")
    _style(c, "error h − h_d (m)", win, title=title)
    worst = max((_max_abs(e[r.t > t0]) for r, e in errs if np.any(r.t > t0)),
                default=float("nan"))
    lim = min(max(1.25 * worst if math.isfinite(worst) else 0.0, 1.5 * band), 5.0 * band)
    c.fill_between(win, -band, band, color="tab:green", alpha=0.18, lw=0,
                   label=f"paper: within ±{band:g} m" + (f" for t > {t0:g} s" if t0 else ""))
    for s in (1, -1):
        c.axhline(s * band, color="tab:green", lw=1.0, ls="--")
    c.axhline(0.0, color="k", lw=0.6)
    for r, e in errs:
        m = r.t > t0
        if np.any(m):
            _plot_run(c, r, e, f"{r.label} (max |e| = {_fmt_num(_max_abs(e[m]), ' m')})",
                      window=(t0 + 1e-9, np.inf))
        else:
            c.plot([], [], color=r.color, label=r.legend(f"no data after {t0:g} s"))
    _mark_pulse(c, pulse, t_max)
    c.set_ylim(-lim, 1.45 * lim)                         # headroom for the legend
    if worst > lim:
        _note(c, "clipped: larger errors not shown")
    _legend(c, loc="upper center", ncols=min(3, len(errs) + 1))
    return _save(fig, out)


def _state_figure(runs, out: Path, t_max: float, pulse, column: str, scale: float, title: str,
                  ylabel: str, stat=None) -> Path:
    """One state overlaid for all runs: full flight on top, zooms underneath."""
    wins = _windows(t_max, pulse)
    fig = _new_figure(12.0, 7.6)
    gs = fig.add_gridspec(2, len(wins), height_ratios=[1.45, 1.0])
    top = fig.add_subplot(gs[0, :])
    fig.suptitle(title, fontsize=13)
    series = [(r, r.col(column) * scale) for r in runs if r.col(column) is not None]
    for r, y in series:
        _plot_run(top, r, y, r.legend(stat(r, y) if stat else ""))
    if not series:
        _no_data(top, f"no run records {column}")
    top.axhline(0.0, color="k", lw=0.6)
    _mark_pulse(top, pulse, t_max, label=True)
    _fit_ylim(top, series)
    _style(top, ylabel, (0.0, t_max), title="(a) whole flight")
    _legend(top)
    for j, (t0, t1, name) in enumerate(wins):
        ax = fig.add_subplot(gs[1, j])
        for r, y in series:
            _plot_run(ax, r, y, window=(t0, t1))
        ax.axhline(0.0, color="k", lw=0.6)
        _mark_pulse(ax, pulse, t_max)
        _fit_ylim(ax, series, t0, t1, shown=(t0, t1))
        _style(ax, ylabel if j == 0 else None, (t0, t1), title=f"({'bc'[j]}) zoom: {name}")
    return _save(fig, out)


def _grid_figure(fig, nrows: int, wins) -> list[list]:
    """nrows x (1 + zooms) axes; the whole-flight column is wider, rows share x per column."""
    gs = fig.add_gridspec(nrows, 1 + len(wins), width_ratios=[2.6] + [1.0] * len(wins))
    axes = []
    for i in range(nrows):
        row = []
        for j in range(1 + len(wins)):
            share = axes[0][j] if i else None
            row.append(fig.add_subplot(gs[i, j], sharex=share))
        axes.append(row)
    return axes


def _fig8(runs, out: Path, t_max: float, pulse) -> Path:
    cols = (("x_mu_r_rad_s", "x_μr (deg/s)", "x_μr ≈ dμ_r/dt"),
            ("x_theta_r_rad_s", "x_θr (deg/s)", "x_θr ≈ dθ_r/dt"),
            ("x_q_r_rad_s2", "x_qr (deg/s²)", "x_qr ≈ dq_r/dt"))
    have = [r for r in runs if r.has_signal(*(c[0] for c in cols))]
    wins = _windows(t_max, pulse)
    fig = _new_figure(15.0, 10.0)
    fig.suptitle("Differentiator (FTCD) outputs: time derivatives of the virtual control laws "
                 "(cf. Deng et al. 2020, Fig. 8)", fontsize=13)
    axes = _grid_figure(fig, 3, wins)
    for i, (col, ylabel, name) in enumerate(cols):
        series = [(r, r.col(col) * R2D) for r in have]
        unit = ylabel[ylabel.index("(") + 1:-1]
        a = axes[i][0]
        for r, y in series:
            late = _max_abs(y[r.t > ESO_STARTUP_S])
            _plot_run(a, r, y, r.legend(f"peak |·| for t > {ESO_STARTUP_S:g} s = "
                                        f"{_fmt_num(late, ' ' + unit)}"))
        a.axhline(0.0, color="k", lw=0.6)
        _mark_pulse(a, pulse, t_max, label=i == 0 and bool(have))
        _fit_ylim(a, series, t_from=ESO_STARTUP_S, unit=f" {unit}")
        _style(a, ylabel, (0.0, t_max), xlabel=i == 2,
               title=f"({'abc'[i]}) {name}" + (f" — axis fitted to t > {ESO_STARTUP_S:g} s"
                                               if i == 0 else ""))
        _legend(a, loc="upper right")
        for j, (t0, t1, wname) in enumerate(wins):
            z = axes[i][j + 1]
            for r, y in series:
                _plot_run(z, r, y, window=(t0, t1))
            z.axhline(0.0, color="k", lw=0.6)
            _mark_pulse(z, pulse, t_max)
            _fit_ylim(z, series, t0, t1, shown=(t0, t1))
            _style(z, None, (t0, t1), xlabel=i == 2, title=f"zoom: {wname}" if i == 0 else None)
        if not have:
            _no_data(a, "no run has differentiator (FTCD) outputs")
    return _save(fig, out)


def _fig9(runs, out: Path, t_max: float, pulse) -> Path:
    loops = (("d_mu_rad_s", "d_mu_hat_rad_s", "μ", "rad/s", "(a) flight-path-angle loop"),
             ("d_q_rad_s2", "d_q_hat_rad_s2", "q", "rad/s²", "(b) pitch-rate loop"))
    have = [r for r in runs if _has_eso(r)
            and r.col("d_mu_rad_s") is not None and r.col("d_q_rad_s2") is not None]
    wins = _windows(t_max, pulse)
    fig = _new_figure(15.0, 12.0)
    fig.suptitle("ESO outputs: compound disturbances and their estimates "
                 "(cf. Deng et al. 2020, Fig. 9)", fontsize=13)
    axes = _grid_figure(fig, 4, wins)
    for k, (true_c, hat_c, sym, unit, name) in enumerate(loops):
        sig_row, err_row = axes[2 * k], axes[2 * k + 1]
        truth_s = [(r, r.col(true_c)) for r in have]
        est_s = [(r, r.col(hat_c)) for r in have]
        err_s = [(r, r.col(true_c) - r.col(hat_c)) for r in have]
        for r, d in truth_s:
            _plot_run(sig_row[0], r, d, f"{r.label}: true d_{sym}", lw=3.0, alpha=0.4)
        for r, dh in est_s:
            _plot_run(sig_row[0], r, dh, f"{r.label}: estimate d̂_{sym}", lw=1.1, ls="--",
                      color=_darker(r.color))
        for r, e in err_s:
            late = r.t > ESO_STARTUP_S
            rms = float(np.sqrt(np.nanmean(e[late] ** 2))) if np.any(late) else float("nan")
            _plot_run(err_row[0], r, e, r.legend(f"RMS for t > {ESO_STARTUP_S:g} s = "
                                                 f"{_fmt_num(rms, ' ' + unit)}"))
        _fit_ylim(sig_row[0], truth_s, unit=f" {unit}")
        _fit_ylim(err_row[0], err_s, t_from=ESO_STARTUP_S, unit=f" {unit}")
        _style(sig_row[0], f"d_{sym} ({unit})", (0.0, t_max), xlabel=False,
               title=f"{name}: true compound disturbance d_{sym} and ESO estimate d̂_{sym}")
        _style(err_row[0], f"d_{sym} − d̂_{sym} ({unit})", (0.0, t_max), xlabel=k == 1,
               title=f"{name}: estimation error (axis fitted to t > {ESO_STARTUP_S:g} s)")
        _legend(sig_row[0], loc="upper right")
        _legend(err_row[0], loc="upper right")
        for j, (t0, t1, wname) in enumerate(wins):
            for row, series, fit in ((sig_row, est_s, truth_s), (err_row, err_s, err_s)):
                z = row[j + 1]
                if row is sig_row:
                    for r, d in truth_s:
                        _plot_run(z, r, d, window=(t0, t1), lw=3.0, alpha=0.4)
                    for r, dh in est_s:
                        _plot_run(z, r, dh, window=(t0, t1), lw=1.1, ls="--",
                                  color=_darker(r.color))
                else:
                    for r, e in err_s:
                        _plot_run(z, r, e, window=(t0, t1))
                _fit_ylim(z, fit + (series if row is sig_row else []), t0, t1, shown=(t0, t1))
                _style(z, None, (t0, t1), xlabel=k == 1 and row is err_row,
                       title=f"zoom: {wname}" if k == 0 and row is sig_row else None)
        for row in (sig_row, err_row):
            for ax in row:
                ax.axhline(0.0, color="k", lw=0.6)
                ax.axvline(ESO_STARTUP_S, color="0.3", ls=":", lw=1.0)
                _mark_pulse(ax, pulse, t_max, label=ax is sig_row[0] and k == 0 and bool(have))
        if not have:
            _no_data(sig_row[0], "no run has ESO disturbance estimates")
    if have:
        _legend(axes[0][0], loc="upper right")
    return _save(fig, out)


#: (estimate column, truth column, symbol, scale to the plotted unit, unit) of Figure 10.
_ESTIMATES = (("h_est_m", "h_m", "h", 1.0, "m"), ("mu_est_rad", "mu_rad", "μ", R2D, "deg"),
              ("theta_est_rad", "theta_rad", "θ", R2D, "deg"), ("q_est_rad_s", "q_rad_s", "q", R2D, "deg/s"))


def _fig10(runs, out: Path, t_max: float, pulse) -> Path:
    """Estimate − truth of each state the law flew on, per run (rows paired by step, as the
    metrics: ``est_*`` in metrics.json); axes fitted to t > 2 s, RMS there in the legend."""
    wins = _windows(t_max, pulse)
    fig = _new_figure(15.0, 12.0)
    fig.suptitle("Estimation error: estimate the law flew on − simulator truth", fontsize=13)
    axes = _grid_figure(fig, len(_ESTIMATES), wins)
    for k, (est_c, true_c, sym, scale, unit) in enumerate(_ESTIMATES):
        row = axes[k]
        series = [(r, (r.col(est_c) - r.col(true_c)) * scale) for r in runs
                  if r.col(est_c) is not None and r.col(true_c) is not None]
        for r, e in series:
            late = r.t > ESO_STARTUP_S
            rms = float(np.sqrt(np.nanmean(e[late] ** 2))) if np.any(late) else float("nan")
            _plot_run(row[0], r, e, r.legend(f"RMS for t > {ESO_STARTUP_S:g} s = {_fmt_num(rms, ' ' + unit)}"))
        if not series:
            _no_data(row[0], f"no run records {est_c}")
        _fit_ylim(row[0], series, t_from=ESO_STARTUP_S, unit=f" {unit}")
        _style(row[0], f"{sym}_est − {sym} ({unit})", (0.0, t_max), xlabel=k == len(_ESTIMATES) - 1,
               title=f"{sym}: estimate − truth (axis fitted to t > {ESO_STARTUP_S:g} s)")
        _legend(row[0], loc="upper right")
        for j, (t0, t1, wname) in enumerate(wins):
            z = row[j + 1]
            for r, e in series:
                _plot_run(z, r, e, window=(t0, t1))
            _fit_ylim(z, series, t0, t1, shown=(t0, t1))
            _style(z, None, (t0, t1), xlabel=k == len(_ESTIMATES) - 1, title=f"zoom: {wname}" if k == 0 else None)
        for ax in row:
            ax.axhline(0.0, color="k", lw=0.6)
            ax.axvline(ESO_STARTUP_S, color="0.3", ls=":", lw=1.0)
            _mark_pulse(ax, pulse, t_max, label=ax is row[0] and k == 0 and bool(series))
    return _save(fig, out)
