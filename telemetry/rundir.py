"""Run directories: what one flight leaves on disk.

    RUN_DIR/
      sim.csv        simulator time history (columns telemetry.history.SIM_COLUMNS, SI)
      autopilot.csv  autopilot time history (columns autopilot.signals.NAMES, SI), one row
                     per state answered
      autopilot_time.csv  time_usec of the state each autopilot row answers (sim clock);
                     rows of the two histories are paired on it (telemetry.history.pair_rows)
      metrics.json   the metrics of telemetry.metrics plus run facts (wall time, RTF, ...)
      config.json    scenario and controller parameters used (for reproduction)

CSV keeps the files readable by anything; values are written with repr precision so a run
read back is bit-identical to the arrays that were written.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import typing
from pathlib import Path

import numpy as np

from autopilot.signals import NAMES as AP_COLUMNS
from telemetry.history import SIM_COLUMNS


def _jsonable(obj):
    if dataclasses.is_dataclass(obj):
        return {f.name: _jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return obj.name.lower()
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(o) for o in obj]
    if isinstance(obj, float) and not np.isfinite(obj):
        return str(obj)
    return obj


jsonable = _jsonable


def from_jsonable(cls, obj):
    """The inverse of :func:`jsonable` for a (nested, frozen) dataclass type ``cls``: enums
    from their lower-case names, tuples from lists, ``"inf"``/``"nan"`` back to floats.
    Constructing runs each block's bounds checks (ParameterError / ValueError)."""
    if dataclasses.is_dataclass(cls):
        if not isinstance(obj, dict):
            raise ValueError(f"{cls.__name__}: expected an object, got {obj!r}")
        hints = typing.get_type_hints(cls)
        known = {f.name for f in dataclasses.fields(cls) if f.init}
        unknown = set(obj) - known
        if unknown:
            raise ValueError(f"{cls.__name__}: unknown field(s) {sorted(unknown)}")
        return cls(**{k: from_jsonable(hints[k], v) for k, v in obj.items()})
    origin = typing.get_origin(cls)
    if origin is tuple:
        args = typing.get_args(cls)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(from_jsonable(args[0], v) for v in obj)
        return tuple(from_jsonable(a, v) for a, v in zip(args, obj, strict=True))
    if isinstance(cls, type) and issubclass(cls, enum.Enum):
        return cls[obj.upper()] if isinstance(obj, str) else cls(obj)
    if cls is float:
        return float(obj)
    if cls is int:
        return int(obj)
    return obj


def write_csv(path: Path, columns, data: np.ndarray) -> None:
    with open(path, "w") as f:
        f.write(",".join(columns) + "\n")
        for row in data:
            f.write(",".join(repr(float(v)) for v in row) + "\n")


def read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    with open(path) as f:
        header = f.readline().strip().split(",")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2, dtype=np.float64)
    return header, data


def write_ap_time(path: Path, time_us) -> None:
    with open(path, "w") as f:
        f.write("time_usec\n")
        f.writelines(f"{int(v)}\n" for v in time_us)


def read_ap_time(path: Path) -> np.ndarray | None:
    """The autopilot rows' time_usec, or None when the run has none."""
    if not path.exists():
        return None
    return np.loadtxt(path, skiprows=1, ndmin=1, dtype=np.int64)


def write(run_dir: str | Path, sim: np.ndarray, ap: np.ndarray, metrics: dict, config: dict,
          ap_time_us=None) -> Path:
    """Write one run; returns the directory."""
    d = Path(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    write_csv(d / "sim.csv", SIM_COLUMNS, sim)
    write_csv(d / "autopilot.csv", AP_COLUMNS, ap)
    if ap_time_us is not None:
        write_ap_time(d / "autopilot_time.csv", ap_time_us)
    (d / "metrics.json").write_text(json.dumps(_jsonable(metrics), indent=2, sort_keys=True) + "\n")
    (d / "config.json").write_text(json.dumps(_jsonable(config), indent=2, sort_keys=True) + "\n")
    return d


def read(run_dir: str | Path) -> dict:
    """{'sim': array, 'ap': array, 'sim_columns', 'ap_columns', 'metrics', 'config'}."""
    d = Path(run_dir)
    sim_cols, sim = read_csv(d / "sim.csv")
    ap_cols, ap = read_csv(d / "autopilot.csv")
    return {"sim": sim, "ap": ap, "sim_columns": sim_cols, "ap_columns": ap_cols,
            "metrics": json.loads((d / "metrics.json").read_text()),
            "config": json.loads((d / "config.json").read_text())}
