"""Campaign report: per controller, the worst case, percentiles and envelopes (issue 7).

Cases flown by PX4 (factor ``autopilot = "px4"``, issue 19) are a group of their own, ``px4``,
beside the controllers of our autopilot: a campaign with both (``corners64-px4``) is the
paper law vs PX4 table, one line per metric and group.

:func:`make_report` takes the finished rows of a campaign (``sitl.campaign``: one dict
per case with ``factors``, ``status``, ``metrics``) and a function giving each case's
stored envelope (per time bucket, min/max of h − h_d [m] and δ1 [deg]), and writes::

    report.md              per-controller table (p50/p90/p99/max of the four metrics below,
                           worst case), paper-bound counts and the failed cases
    report.json            the same, machine-readable (NaN -> null)
    envelope_error.png     band of h − h_d over time across cases, one row per controller:
                           whole flight, and t > 20 s against the paper's ±0.2 m
    envelope_elevator.png  band of δ1 over time across cases, one row per controller

Percentiles and envelopes are over the completed cases (status ``ok``); diverged or failed
cases are listed apart (their flights stop at the divergence bound, so their figures are
not comparable). Figures use the Agg canvas directly, like :mod:`telemetry.report`.
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from telemetry.labels import format_value
from telemetry.report_runs import PAPER_BAND_AFTER_20S_M, PAPER_BAND_START_S, PAPER_MAX_ERROR_M, as_float
from telemetry.rundir import jsonable

#: (metric key, title, unit) summarised per controller.
METRICS = (("max_abs_error_m", "max \\|h − h_d\\|", "m"),
           ("max_abs_error_after_20s_m", "max \\|h − h_d\\|, t > 20 s", "m"),
           ("max_abs_elevator_deg", "max \\|δ1\\|", "deg"),
           ("elevator_total_variation_deg", "TV(δ1), t ≥ 2 s", "deg"),
           ("rms_error_m", "RMS h − h_d", "m"),
           ("pulse_settle_s", "settling after the pulse", "s"))
PERCENTILES = (50, 90, 99)
ORDER = ("eso", "acfb", "pid", "px4")
NAMES = {"eso": "ESO backstepping (proposed)", "acfb": "adaptive command-filtered backstepping",
         "pid": "cascaded PID", "px4": "PX4 v1.14 SITL (TECS + fixed-wing rate loop)"}
COLORS = {"eso": "tab:blue", "acfb": "tab:red", "pid": "tab:green", "px4": "tab:orange"}
FIGURES = ("envelope_error.png", "envelope_elevator.png")
_DPI = 120


def controller_of(row: dict) -> str:
    """The group a case is reported in: "px4" for a PX4 case, else its controller."""
    f = row.get("factors", {})
    if row.get("autopilot") == "px4" or f.get("autopilot") == "px4":
        return "px4"
    return str(f.get("controller", "eso"))


def varying(rows: list[dict]) -> list[str]:
    """Factors other than the controller whose value differs between cases (labels)."""
    names = list(dict.fromkeys(n for r in rows for n in r.get("factors", {})))
    out = []
    for n in names:
        if n in ("controller", "autopilot"):
            continue
        vals = {json.dumps(r.get("factors", {}).get(n), sort_keys=True) for r in rows}
        if len(vals) > 1:
            out.append(n)
    return out


def label(row: dict, names: list[str]) -> str:
    f = row.get("factors", {})
    s = " ".join(f"{n}={format_value(f[n], digits=4)}" for n in names if n in f)
    return s or f"case {row['index']}"


def summarise(rows: list[dict]) -> dict:
    """Per controller: counts, percentiles of METRICS over ok cases, worst case, failures."""
    names = varying(rows)
    groups: dict[str, list[dict]] = {}
    for r in sorted(rows, key=lambda r: r["index"]):
        groups.setdefault(controller_of(r), []).append(r)
    order = [k for k in ORDER if k in groups] + sorted(k for k in groups if k not in ORDER)
    out = {}
    for k in order:
        g = groups[k]
        ok = [r for r in g if r["status"] == "ok"]
        failed = [r for r in g if r["status"] != "ok"]
        stats = {}
        for key, _, _ in METRICS:
            v = np.array([as_float(r["metrics"].get(key)) for r in ok], dtype=float)
            v = v[np.isfinite(v)]
            stats[key] = {**{f"p{p}": float(np.percentile(v, p)) if v.size else float("nan")
                             for p in PERCENTILES},
                          "max": float(v.max()) if v.size else float("nan")}
        worst = max(ok, key=lambda r: as_float(r["metrics"].get("max_abs_error_m")), default=None)
        e = [as_float(r["metrics"].get("max_abs_error_m")) for r in ok]
        e20 = [as_float(r["metrics"].get("max_abs_error_after_20s_m")) for r in ok]
        out[k] = {
            "cases": len(g), "ok": len(ok), "failed": len(failed),
            "metrics": stats,
            "worst": None if worst is None else {
                "index": worst["index"], "case_id": worst["case_id"], "label": label(worst, names),
                **{key: as_float(worst["metrics"].get(key)) for key, _, _ in METRICS}},
            "outside_max_error_0.5m": int(sum(x >= PAPER_MAX_ERROR_M for x in e)),
            "outside_band_0.2m_after_20s": int(sum(x > PAPER_BAND_AFTER_20S_M for x in e20 if math.isfinite(x))),
            "failed_cases": [{"index": r["index"], "case_id": r["case_id"], "status": r["status"],
                              "label": label(r, names), "sim_seconds": as_float(r["metrics"].get("sim_seconds")),
                              "max_abs_error_m": as_float(r["metrics"].get("max_abs_error_m")),
                              "error": r.get("error")} for r in failed],
        }
    return {"cases": len(rows), "varying_factors": names, "controllers": out}


def _cell(x: float) -> str:
    if not math.isfinite(x):
        return "—"
    return f"{x:.3e}" if x != 0 and (abs(x) >= 1e5 or abs(x) < 1e-3) else f"{x:.4g}"


def table_md(summary: dict) -> str:
    """The per-controller percentile table (Markdown), one line per controller and metric."""
    lines = ["| controller | cases (failed) | metric | p50 | p90 | p99 | max | worst case |",
             "|---|---|---|---|---|---|---|---|"]
    for k, s in summary["controllers"].items():
        for i, (key, title, unit) in enumerate(METRICS):
            m = s["metrics"][key]
            first = i == 0
            worst = (f"#{s['worst']['index']} {s['worst']['label']}" if first and s["worst"] else "")
            counts = f"{s['cases']} ({s['failed']})" if first else ""
            lines.append(f"| {k if first else ''} | {counts} | "
                         f"{title} ({unit}) | {_cell(m['p50'])} | {_cell(m['p90'])} | {_cell(m['p99'])} | "
                         f"{_cell(m['max'])} | {worst} |")
    return "\n".join(lines)


def _settling_note() -> str:
    from telemetry import metrics as tm

    w, floor = tm.PULSE_WINDOW_S, tm.PULSE_SETTLE_FLOOR_M
    return (f"Settling after the pulse (start t_p): the time from t_p until |h − h_d| stays within "
            f"B = max({tm.PULSE_SETTLE_FACTOR:g} × max |h − h_d| over [t_p − {w:g} s, t_p), {floor:g} m) "
            f"up to t_p + {w:g} s "
            "(0: it never left B; cases still outside B then, or too short to reach the pulse, "
            "are left out of its percentiles). Group px4: PX4 SITL on our plant (raw sensors, 250 Hz, "
            "lockstep; docs/px4.md); the others our autopilot at the scenario's rate.")


def _report_md(summary: dict, title: str, description: str, figures: list[Path], out: Path) -> Path:
    ctrl = summary["controllers"]
    lines = [f"# {title}", ""]
    if description:
        lines += [description, ""]
    lines += [f"{summary['cases']} cases; varying: {', '.join(summary['varying_factors']) or 'nothing'}. "
              "Percentiles over the completed cases of each controller; the worst case is the one "
              "with the largest max |h − h_d|.", "", table_md(summary), "", _settling_note(), "",
              "## Against the paper's Section 5 bounds", "",
              "| controller | completed | max \\|e\\| ≥ 0.5 m | max \\|e\\| > 0.2 m for t > 20 s | failed |",
              "|---|---|---|---|---|"]
    for k, s in ctrl.items():
        lines.append(f"| {k} | {s['ok']} | {s['outside_max_error_0.5m']} | "
                     f"{s['outside_band_0.2m_after_20s']} | {s['failed']} |")
    failed = [(k, f) for k, s in ctrl.items() for f in s["failed_cases"]]
    lines += ["", "## Failed cases (diverged or raised)", ""]
    if failed:
        lines += ["| controller | case | id | factors | status | stopped at t (s) | max \\|e\\| (m) |",
                  "|---|---|---|---|---|---|---|"]
        for k, f in failed:
            lines.append(f"| {k} | {f['index']} | `{f['case_id']}` | {f['label']} | {f['status']} | "
                         f"{_cell(f['sim_seconds'])} | {_cell(f['max_abs_error_m'])} |")
    else:
        lines.append("None: every case flew its whole duration.")
    lines += ["", "## Figures", ""] + [f"- [{f.name}]({f.name})" for f in figures]
    out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return out


# ----------------------------------------------------------------------------- envelopes

def _bands(rows: list[dict], get_env: Callable[[str], dict | None], lo_key: str, hi_key: str):
    """(t edges, min, max, p10 of minima, p90 of maxima, n) across the ok cases, or None."""
    envs = [get_env(r["case_id"]) for r in rows if r["status"] == "ok"]
    envs = [e for e in envs if e is not None and e[lo_key].size]
    if not envs:
        return None
    bucket = float(envs[0]["bucket_s"])
    n = max(e[lo_key].size for e in envs)
    lo = np.full((len(envs), n), np.nan)
    hi = np.full((len(envs), n), np.nan)
    for i, e in enumerate(envs):
        lo[i, :e[lo_key].size] = e[lo_key]
        hi[i, :e[hi_key].size] = e[hi_key]
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)     # all-NaN buckets (shorter flights)
        out = (np.arange(n) * bucket, np.nanmin(lo, axis=0), np.nanmax(hi, axis=0),
               np.nanpercentile(lo, 10, axis=0), np.nanpercentile(hi, 90, axis=0), len(envs))
    return out


def _step(t: np.ndarray, y: np.ndarray, bucket: float):
    """Edges and values for a post-step drawing that closes the last bucket."""
    return np.r_[t, t[-1] + bucket], np.r_[y, y[-1]]


def _band_axes(ax, band, color: str, window=None, unit_scale: float = 1.0):
    t, lo, hi, p10, p90, n = band
    bucket = t[1] - t[0] if t.size > 1 else 1.0
    m = np.ones(t.size, bool) if window is None else (t + bucket > window[0]) & (t < window[1])
    if not np.any(m):
        return None
    tt = t[m]
    ax.fill_between(*_step(tt, lo[m], bucket), _step(tt, hi[m], bucket)[1], step="post", color=color,
                    alpha=0.22, lw=0, label=f"min–max over {n} case{'s' if n != 1 else ''}")
    ax.fill_between(*_step(tt, p10[m], bucket), _step(tt, p90[m], bucket)[1], step="post", color=color,
                    alpha=0.45, lw=0, label="10th pct of minima – 90th pct of maxima")
    ax.step(*_step(tt, hi[m], bucket), where="post", color=color, lw=0.8)
    ax.step(*_step(tt, lo[m], bucket), where="post", color=color, lw=0.8)
    f = np.r_[lo[m], hi[m]]
    f = f[np.isfinite(f)]
    return (float(f.min()), float(f.max())) if f.size else None


def _bound(ax, rng, bound: float, ls: str) -> None:
    """y-limits fitted to the band; the paper's ±bound drawn when in view, else named."""
    if not rng:
        return
    peak = max(abs(rng[0]), abs(rng[1]), 1e-12)
    lim = 1.2 * peak
    if bound <= 1.5 * peak:
        lim = max(lim, 1.1 * bound)
        for sgn in (1, -1):
            ax.axhline(sgn * bound, color="0.3", ls=ls, lw=1.0, label=f"±{bound:g} m (paper)" if sgn > 0 else None)
    else:
        ax.text(0.01, 0.97, f"paper bound ±{bound:g} m is {bound / peak:.0f}× the largest |error| here",
                transform=ax.transAxes, ha="left", va="top", fontsize=8, color="0.3", style="italic")
    ax.set_ylim(-lim, lim)


def _new_figure(width: float, height: float):
    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _style(ax, ylabel: str, title: str, xlabel: bool) -> None:
    ax.grid(True, alpha=0.35)
    ax.set_ylabel(ylabel)
    ax.set_title(title, loc="left", fontsize=10)
    if xlabel:
        ax.set_xlabel("time t (s)")


def _mark_pulse(ax, pulse) -> None:
    if pulse:
        ax.axvspan(pulse[0], pulse[0] + pulse[1], color="0.55", alpha=0.25, lw=0, label="pitch-moment pulse")


def _no_data(ax, msg: str) -> None:
    ax.text(0.5, 0.5, msg, transform=ax.transAxes, ha="center", va="center", fontsize=11, color="0.4")


def _ctrl_title(k: str, s: dict) -> str:
    extra = f", {s['failed']} failed (excluded from the bands)" if s["failed"] else ""
    return f"{k}: {NAMES.get(k, k)} — {s['ok']} completed{extra}"


def _fig_error(summary, groups, get_env, out: Path, pulse) -> Path:
    ks = list(summary["controllers"])
    # column (b), t > 20 s against the paper's band, only when some flight gets there
    late = any(as_float(r["metrics"].get("sim_seconds")) > PAPER_BAND_START_S for g in groups.values() for r in g)
    fig = _new_figure(13.0 if late else 9.0, 3.2 * len(ks) + 0.6)
    fig.suptitle("Tracking error h − h_d across the campaign (envelope per controller)", fontsize=13)
    axes = fig.subplots(len(ks), 2 if late else 1, squeeze=False,
                        gridspec_kw={"width_ratios": [1.35, 1.0]} if late else None)
    for i, k in enumerate(ks):
        s = summary["controllers"][k]
        a, b = axes[i][0], (axes[i][1] if late else None)
        color = COLORS.get(k, "tab:purple")
        band = _bands(groups[k], get_env, "e_min_m", "e_max_m")
        last = i == len(ks) - 1
        _style(a, "h − h_d (m)", "(a) " + _ctrl_title(k, s), last)
        if b is not None:
            _style(b, "h − h_d (m)", f"(b) t > {PAPER_BAND_START_S:g} s, paper band ±{PAPER_BAND_AFTER_20S_M} m",
                   last)
        if band is None:
            for ax in (a, b):
                if ax is not None:
                    _no_data(ax, "no completed case")
            continue
        t_end = float(band[0][-1] + (band[0][1] - band[0][0] if band[0].size > 1 else 0))
        _mark_pulse(a, pulse)
        _bound(a, _band_axes(a, band, color), PAPER_MAX_ERROR_M, ":")
        a.axhline(0, color="k", lw=0.6)
        a.set_xlim(0, t_end)
        a.legend(fontsize=8, loc="upper right", framealpha=0.85)
        if b is None:
            continue
        if t_end > PAPER_BAND_START_S:
            _mark_pulse(b, pulse)
            rng = _band_axes(b, band, color, window=(PAPER_BAND_START_S, np.inf))
            _bound(b, rng, PAPER_BAND_AFTER_20S_M, "--")
            b.axhline(0, color="k", lw=0.6)
            b.set_xlim(PAPER_BAND_START_S, t_end)
        else:
            _no_data(b, f"these flights end before t = {PAPER_BAND_START_S:g} s")
    return _save(fig, out)


def _fig_elevator(summary, groups, get_env, out: Path, pulse) -> Path:
    ks = list(summary["controllers"])
    fig = _new_figure(11.0, 2.9 * len(ks) + 0.6)
    fig.suptitle("Elevator deflection δ1 across the campaign (envelope per controller)", fontsize=13)
    axes = fig.subplots(len(ks), 1, squeeze=False, sharex=True)[:, 0]
    for i, (ax, k) in enumerate(zip(axes, ks, strict=True)):
        s = summary["controllers"][k]
        band = _bands(groups[k], get_env, "d1_min_deg", "d1_max_deg")
        mx = s["metrics"]["max_abs_elevator_deg"]["max"]
        _style(ax, "δ1 (deg)", _ctrl_title(k, s) + (f"; max |δ1| = {mx:.3g}°" if math.isfinite(mx) else ""),
               i == len(ks) - 1)
        if band is None:
            _no_data(ax, "no completed case")
            continue
        _mark_pulse(ax, pulse)
        _band_axes(ax, band, COLORS.get(k, "tab:purple"))
        ax.axhline(0, color="k", lw=0.6)
        ax.legend(fontsize=8, loc="upper right", framealpha=0.85)
        ax.set_xlim(0, float(band[0][-1] + (band[0][1] - band[0][0] if band[0].size > 1 else 0)))
    return _save(fig, out)


def _save(fig, out: Path) -> Path:
    fig.savefig(out, dpi=_DPI)
    return out


def make_report(rows: list[dict], get_envelope: Callable[[str], dict | None], out_dir: str | Path,
                title: str = "Campaign report", description: str = "",
                pulse: tuple[float, float] | None = None) -> dict:
    """Write report.md, report.json and the envelope figures; returns their paths and the summary.

    ``rows``: finished cases (``index``, ``case_id``, ``status``, ``factors``, ``metrics``);
    ``get_envelope(case_id)``: dict of arrays ``e_min_m``, ``e_max_m``, ``d1_min_deg``,
    ``d1_max_deg`` per bucket and ``bucket_s``, or None; ``pulse``: (start, duration) [s].
    """
    if not rows:
        raise ValueError("no finished cases to report on")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarise(rows)
    groups: dict[str, list[dict]] = {}
    for r in rows:
        groups.setdefault(controller_of(r), []).append(r)
    figs = [_fig_error(summary, groups, get_envelope, out / FIGURES[0], pulse),
            _fig_elevator(summary, groups, get_envelope, out / FIGURES[1], pulse)]
    md = _report_md(summary, title, description, figs, out / "report.md")
    js = out / "report.json"
    js.write_text(json.dumps(jsonable({"title": title, **summary, "figures": [f.name for f in figs]}, nonfinite=None),
                             indent=2, allow_nan=False) + "\n", encoding="utf-8")
    return {"report_md": md, "report_json": js, "figures": figs, "summary": jsonable(summary, nonfinite=None)}
