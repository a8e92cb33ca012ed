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
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure

from sitl.aircraft import R2D
from telemetry import metrics as tm
from telemetry import rundir

#: Paper claims for the proposed controller (Section 5).
PAPER_MAX_ERROR_M = 0.5
PAPER_BAND_AFTER_20S_M = 0.2
PAPER_BAND_START_S = 20.0
PAPER_MAX_ELEVATOR_DEG = 11.1
ESO_STARTUP_S = 2.0
STARTUP_ZOOM_S = 5.0

#: Points per plotted line at most (min/max envelope of MAX_POINTS // 2 buckets).
MAX_POINTS = 4000

FIGURES = ("fig3_altitude.png", "fig4_flight_path_angle.png", "fig5_angle_of_attack.png",
           "fig6_pitch_rate.png", "fig7_elevator.png", "fig8_differentiator_outputs.png",
           "fig9_disturbance_estimates.png", "fig10_estimation_error.png",
           "fig11_error_comparison.png")

_COLORS = ("tab:blue", "tab:red", "tab:green", "tab:orange", "tab:purple", "tab:brown",
           "tab:pink", "tab:olive", "tab:cyan", "tab:gray")
_REQUIRED_SIM = ("t_s", "h_m")
_REQUIRED_AP = ("h_d_m",)
_FILES = ("metrics.json", "config.json")     # and the two histories (rundir.missing_histories)
_DPI = 120


# ----------------------------------------------------------------------------- loading

@dataclass
class _Run:
    path: Path
    index: int         # position in the report (0 = drawn on top, its h_d is the reference)
    label: str
    color: str
    metrics: dict
    config: dict
    sim: dict          # column name -> 1-D array (common length with ap)
    ap: dict

    @property
    def t(self) -> np.ndarray:
        return self.sim["t_s"]

    @property
    def diverged(self) -> bool:
        return bool(self.metrics.get("diverged", False))

    @property
    def t_end(self) -> float:
        return float(self.t[-1]) if self.t.size else 0.0

    def col(self, name: str) -> np.ndarray | None:
        """A column of either history (simulator first), or None when absent."""
        if name in self.sim:
            return self.sim[name]
        return self.ap.get(name)

    def has_signal(self, *names: str) -> bool:
        """True when every column exists and at least one is not identically zero."""
        cols = [self.col(n) for n in names]
        if any(c is None for c in cols):
            return False
        return any(np.any(np.nan_to_num(c) != 0.0) for c in cols)

    def legend(self, extra: str = "", prefix: str = "") -> str:
        s = f"{self.label}: {prefix}" if prefix else self.label
        if extra:
            s += f" ({extra})"
        if self.diverged:
            s += f" — diverged at t = {self.t_end:.2f} s"
        return s


def as_float(v) -> float:
    """A metric value as float (JSON may hold NaN, 'nan', 'inf' strings, bools, None)."""
    if isinstance(v, bool) or v is None:
        return float("nan")
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")


def _load(path: str | Path) -> dict:
    d = Path(path)
    if not d.exists():
        raise ValueError(f"run directory does not exist: {d}")
    if not d.is_dir():
        raise ValueError(f"run directory is not a directory: {d}")
    missing = rundir.missing_histories(d) + [f for f in _FILES if not (d / f).is_file()]
    if missing:
        raise ValueError(f"invalid run directory {d}: missing {', '.join(missing)} "
                         f"(expected {rundir.SIM_FILE}, {rundir.AP_FILE}, {', '.join(_FILES)})")
    try:
        raw = rundir.read(d)
    except (OSError, ValueError) as e:          # json.JSONDecodeError is a ValueError
        raise ValueError(f"invalid run directory {d}: cannot read it ({e})") from e
    for key, cols, req in (("sim", "sim_columns", _REQUIRED_SIM),
                           ("ap", "ap_columns", _REQUIRED_AP)):
        arr, names = raw[key], raw[cols]
        absent = [c for c in req if c not in names]
        if absent:
            raise ValueError(f"invalid run directory {d}: {key} history lacks column(s) "
                             f"{', '.join(absent)}")
        if arr.ndim != 2 or arr.shape[1] != len(names):
            raise ValueError(f"invalid run directory {d}: {key} history has {arr.shape} values "
                             f"for {len(names)} columns")
        if arr.shape[0] == 0:
            raise ValueError(f"invalid run directory {d}: {key} history has no samples")
    if not isinstance(raw["metrics"], dict) or not isinstance(raw["config"], dict):
        raise ValueError(f"invalid run directory {d}: metrics.json and config.json must hold "
                         "JSON objects")
    return raw


def _default_label(d: Path, metrics: dict, config: dict) -> str:
    for v in (config.get("label"), metrics.get("controller")):
        if isinstance(v, str) and v.strip():
            return v.strip()
    return d.resolve().name or str(d)


def _runs(run_dirs, labels) -> list[_Run]:
    if isinstance(run_dirs, (str, Path)):
        run_dirs = [run_dirs]
    run_dirs = list(run_dirs)
    if not run_dirs:
        raise ValueError("make_report needs at least one run directory")
    if labels is not None and len(labels) != len(run_dirs):
        raise ValueError(f"got {len(labels)} labels for {len(run_dirs)} run directories")
    raws = [_load(d) for d in run_dirs]
    names = [str(labels[i]) if labels is not None else
             _default_label(Path(d), r["metrics"], r["config"])
             for i, (d, r) in enumerate(zip(run_dirs, raws, strict=True))]
    # Keep labels unique so legends and the summary stay unambiguous.
    for i, n in enumerate(names):
        if names.count(n) > 1:
            names[i] = f"{n} [{Path(run_dirs[i]).resolve().name}]"
    for i, n in enumerate(names):
        if names.count(n) > 1:
            names[i] = f"{n} #{i + 1}"
    runs = []
    for i, (d, r, name) in enumerate(zip(run_dirs, raws, names, strict=True)):
        n = min(r["sim"].shape[0], r["ap"].shape[0])
        sim = {c: r["sim"][:n, j] for j, c in enumerate(r["sim_columns"])}
        ap = {c: r["ap"][:n, j] for j, c in enumerate(r["ap_columns"])}
        metrics = dict(r["metrics"])
        if "diverged" not in metrics:        # older/foreign runs: infer from the histories
            metrics["diverged"] = not bool(np.all(np.isfinite(r["sim"][:n])))
        runs.append(_Run(Path(d), i, name, _COLORS[i % len(_COLORS)], metrics, r["config"],
                         sim, ap))
    return runs


# ----------------------------------------------------------------------------- helpers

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


# ----------------------------------------------------------------------------- figures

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


# ----------------------------------------------------------------------------- summary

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


def _has_eso(r: _Run) -> bool:
    return r.has_signal("d_mu_hat_rad_s", "d_q_hat_rad_s2")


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


def _cell(v) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if v is None:
        return "—"
    if isinstance(v, (int, float)) or (isinstance(v, str) and _is_number(v)):
        x = float(v)
        if not math.isfinite(x):
            return "—"
        if x != 0 and (abs(x) >= 1e5 or abs(x) < 1e-3):
            return f"{x:.3e}"
        return f"{x:.4g}"
    return str(v).replace("|", "\\|")


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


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


# ----------------------------------------------------------------------------- entry point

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
