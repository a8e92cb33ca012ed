"""The runs of a flight report (:mod:`telemetry.report`): run directories read and checked, labelled and
coloured, their metric values as numbers and table cells, and the paper's claims (Section 5) they are
checked against."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from telemetry import rundir

#: Paper claims for the proposed controller (Section 5).
PAPER_MAX_ERROR_M = 0.5
PAPER_BAND_AFTER_20S_M = 0.2
PAPER_BAND_START_S = 20.0
PAPER_MAX_ELEVATOR_DEG = 11.1
ESO_STARTUP_S = 2.0
STARTUP_ZOOM_S = 5.0

_COLORS = ("tab:blue", "tab:red", "tab:green", "tab:orange", "tab:purple", "tab:brown",
           "tab:pink", "tab:olive", "tab:cyan", "tab:gray")
_REQUIRED_SIM = ("t_s", "h_m")
_REQUIRED_AP = ("h_d_m",)
_FILES = ("metrics.json", "config.json")     # and the two histories (rundir.missing_histories)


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
        elif self.metrics.get("stopped"):         # a flight stopped early (sitl.flight.stopped)
            s += f" — stopped at t = {self.t_end:.2f} s"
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


def _has_eso(r: _Run) -> bool:
    return r.has_signal("d_mu_hat_rad_s", "d_q_hat_rad_s2")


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
