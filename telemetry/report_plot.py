"""Plot helpers of the flight report (:mod:`telemetry.report`): min/max decimation, axis limits and styling,
the pulse and its zoom windows, the Agg canvas and PNG saving."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure

from telemetry.report_runs import STARTUP_ZOOM_S, _Run, as_float

#: Points per plotted line at most (min/max envelope of MAX_POINTS // 2 buckets).
MAX_POINTS = 4000

_DPI = 120


def decimate_min_max(t: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS):
    """(t, y) reduced to at most ~max_points samples keeping each bucket's min and max.

    Unlike plain decimation this keeps peaks and the width of any chattering band.
    """
    n = y.size
    if n <= max_points:
        return t, y
    nb = max(1, max_points // 2)
    bs = -(-n // nb)
    idx = np.minimum(np.arange(nb * bs), n - 1)
    big = np.finfo(float).max
    blocks = np.nan_to_num(y[idx], nan=0.0, posinf=big, neginf=-big).reshape(nb, bs)
    base = np.arange(nb) * bs
    keep = np.concatenate((base + blocks.argmin(axis=1), base + blocks.argmax(axis=1), [0, n - 1]))
    keep = np.unique(np.minimum(keep, n - 1))
    bad = np.flatnonzero(~np.isfinite(y))   # keep NaN rows so a line breaks where data does
    if bad.size:
        keep = np.union1d(keep, bad[:max_points])
    return t[keep], y[keep]


def _finite_range(y: np.ndarray) -> tuple[float, float] | None:
    f = y[np.isfinite(y)]
    return (float(f.min()), float(f.max())) if f.size else None


def _max_abs(a: np.ndarray) -> float:
    a = a[np.isfinite(a)]
    return float(np.max(np.abs(a))) if a.size else float("nan")


def _fmt_num(v: float, unit: str = "") -> str:
    return "n/a" if not math.isfinite(v) else f"{v:.3g}{unit}"


def _note(ax, text: str) -> None:
    ax.text(1.0, 1.01, text, transform=ax.transAxes, ha="right", va="bottom", fontsize=8,
            color="0.35", style="italic")


def _fit_ylim(ax, series, t_from: float = -np.inf, t_to: float = np.inf, pad: float = 0.08,
              unit: str = "", what: str = "start-up", shown=(-np.inf, np.inf)) -> None:
    """Fit the y-axis to the healthy runs' data in [t_from, t_to].

    Diverged runs are left out when healthy ones exist (their blow-up would flatten
    everything else). Whatever of the data shown (time window ``shown``) is cut off is
    said in a note on the axes.
    """
    healthy = [(r, y) for r, y in series if not r.diverged] or list(series)
    rng = [_finite_range(y[(r.t >= t_from) & (r.t <= t_to)]) for r, y in healthy]
    rng = [x for x in rng if x]
    if not rng:
        return
    lo, hi = min(x[0] for x in rng), max(x[1] for x in rng)
    span = hi - lo if hi > lo else max(abs(hi), 1e-9)
    lo, hi = lo - pad * span, hi + pad * span
    full = [_finite_range(y[(r.t >= shown[0]) & (r.t <= shown[1])]) for r, y in series]
    full = [x for x in full if x]
    flo, fhi = min(x[0] for x in full), max(x[1] for x in full)
    if flo >= lo and fhi <= hi:
        return                              # nothing would be cut: leave autoscaling alone
    ax.set_ylim(lo, hi)
    peak = max(abs(flo), abs(fhi))
    if any(r.diverged for r, _ in series) and healthy != list(series):
        _note(ax, "diverged run clipped")
    else:
        _note(ax, f"{what} clipped (peak |·| = {peak:.3g}{unit})")


def _pulse(runs: list[_Run]) -> tuple[float, float] | None:
    """(start, duration) of the scenario's pitch-moment pulse, if any run's config has one."""
    for r in runs:
        sc = r.config.get("scenario")
        dist = sc.get("disturbances") if isinstance(sc, dict) else None
        if not isinstance(dist, dict):
            continue
        t0 = as_float(dist.get("pulse_start_s"))
        dt = as_float(dist.get("pulse_duration_s"))
        mom = as_float(dist.get("pulse_moment_Nm"))
        if math.isfinite(t0) and math.isfinite(dt) and dt > 0 and math.isfinite(mom) and mom != 0:
            return t0, dt
    return None


def _windows(t_max: float, pulse) -> list[tuple[float, float, str]]:
    """Zoom windows: the start-up and, when the flight reaches it, the moment pulse."""
    w = [(0.0, min(STARTUP_ZOOM_S, t_max) if t_max > 0 else STARTUP_ZOOM_S,
          f"start-up, 0–{min(STARTUP_ZOOM_S, t_max):.3g} s")]
    if pulse and pulse[0] < t_max:
        t0, t1 = max(0.0, pulse[0] - 1.0), min(t_max, pulse[0] + pulse[1] + 3.5)
        w.append((t0, t1, f"pitch-moment pulse at t = {pulse[0]:g} s"))
    return w


def _new_figure(width: float, height: float):
    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _style(ax, ylabel: str | None, xlim: tuple[float, float], xlabel: bool = True,
           title: str | None = None) -> None:
    ax.grid(True, alpha=0.35)
    if ylabel:
        ax.set_ylabel(ylabel)
    ax.set_xlim(xlim[0], xlim[1] if xlim[1] > xlim[0] else xlim[0] + 1.0)
    if xlabel:
        ax.set_xlabel("time t (s)")
    if title:
        ax.set_title(title, loc="left", fontsize=10.5)


def _mark_pulse(ax, pulse, t_max: float, label: bool = False) -> None:
    if pulse and pulse[0] < t_max:
        ax.axvspan(pulse[0], pulse[0] + pulse[1], color="0.55", alpha=0.22, lw=0,
                   label="pitch-moment pulse" if label else None)


def _plot_run(ax, r: _Run, y: np.ndarray, label: str | None = None,
              window: tuple[float, float] | None = None, **kw) -> None:
    t = r.t
    if window is not None:
        m = (t >= window[0]) & (t <= window[1])
        t, y = t[m], y[m]
    kw.setdefault("lw", 1.4)
    kw.setdefault("zorder", 2.5 - 0.01 * r.index)     # first run (the proposed law) on top
    color = kw.pop("color", r.color)
    if t.size:
        ax.plot(*decimate_min_max(t, y), color=color, label=label, **kw)
    elif label:
        ax.plot([], [], color=color, label=label, **kw)
    if r.diverged and t.size and (window is None or window[1] >= r.t_end):
        f = np.flatnonzero(np.isfinite(y))              # mark where the run stopped
        if f.size:
            ax.plot(t[f[-1]], y[f[-1]], "x", color=color, ms=9, mew=2, zorder=kw["zorder"])


def _no_data(ax, msg: str) -> None:
    ax.text(0.5, 0.5, msg, transform=ax.transAxes, ha="center", va="center", fontsize=11,
            color="0.4")


def _legend(ax, **kw) -> None:
    h, _ = ax.get_legend_handles_labels()
    if h:
        kw.setdefault("loc", "best")
        kw.setdefault("fontsize", 9)
        ax.legend(framealpha=0.88, **kw)


def _darker(color: str, f: float = 0.55):
    return tuple(f * c for c in to_rgb(color))


def _save(fig, out: Path) -> Path:
    fig.savefig(out, dpi=_DPI)
    return out
