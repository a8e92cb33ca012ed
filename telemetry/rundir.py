"""Run directories: what one flight leaves on disk.

    RUN_DIR/
      sim.parquet        simulator time history: float64 columns telemetry.history.SIM_COLUMNS
                         (SI), one row per control step
      autopilot.parquet  autopilot time history: float64 columns autopilot.signals.NAMES (SI),
                         one row per state answered, and int64 ``time_usec``: the time of the
                         state each row answers (sim clock); rows of the two histories are paired
                         on it (telemetry.history.pair_rows). An in-process flight has no
                         ``time_usec`` (its rows are the steps).
      sensors.parquet    sensors mode only: every HIL_SENSOR the simulator sent (and the last
                         HIL_GPS), float64 columns sitl.history.SENSOR_COLUMNS (SI, units in the
                         schema), one row per sample, steps 0 to the last: what each sensor read
                         and ``fields_updated``, which of them were new (docs/sensors.md)
      metrics.json       the metrics of telemetry.metrics plus run facts (wall time, RTF, ...)
      config.json        scenario and controller parameters used (for reproduction)

Each Parquet field carries its unit in its metadata (``{"unit": "rad/s"}``, UDUNITS strings,
"1" dimensionless; the tables are telemetry.history.SIM_TABLE and autopilot.signals.COLUMNS)
and the schema says which history it holds (``{"history": "sim"}``). float64 is stored as
float64, so a run read back is bit-identical to the arrays written (NaN and -0.0 included).
Files are written under a temporary name and renamed: a writer killed half-way leaves no
truncated history. A process that streams its history as it flies (:func:`open_stream`,
:mod:`telemetry.history_stream`) leaves ``sim.arrows`` / ``autopilot.arrows`` until its clean
end makes the Parquet file of it; the readers here read such a stream (every complete chunk)
when the Parquet file is absent, so a process killed outright loses only its last chunk.
``saucer-sitl export RUN_DIR --csv`` writes the CSV files this module
wrote before (sim.csv, autopilot.csv, autopilot_time.csv; :func:`write_csv`, repr precision,
also bit-exact), and the readers still read a run directory of CSV files.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import os
import typing
from pathlib import Path

import numpy as np

# imported with this module, so a process that writes a history pays for the import when it
# starts, not in the 0.6 s a stopped child has between SIGTERM and SIGKILL
import pyarrow as pa
import pyarrow.parquet as pq

from autopilot.signals import NAMES as AP_COLUMNS
from autopilot.signals import UNITS as AP_UNITS
from sitl.history import SENSOR_COLUMNS, SENSOR_UNITS
from telemetry import history_stream as hs
from telemetry.history import SIM_COLUMNS, SIM_UNITS

SIM_FILE = "sim.parquet"
SIM_REPORT_FILE = "sim_report.json"
AP_FILE = "autopilot.parquet"
SENSORS_FILE = "sensors.parquet"
_FILES = {"sim": SIM_FILE, "autopilot": AP_FILE, "sensors": SENSORS_FILE}
#: the autopilot history's time column (int64, the sim clock of the state each row answers)
AP_TIME = "time_usec"
AP_TIME_UNIT = "us"
#: the CSV files of ``export --csv`` (and of run directories written before Parquet)
SIM_CSV, AP_CSV, AP_TIME_CSV = "sim.csv", "autopilot.csv", "autopilot_time.csv"

#: Parquet writer options. Measured on the 100 s 1 kHz paper flight (docs/run-directories.md).
_PARQUET = {"compression": "zstd", "compression_level": 1, "use_dictionary": False}


#: Strings :func:`jsonable` writes for non-finite floats (and reads as null with ``nonfinite=None``).
_NONFINITE = ("nan", "inf", "-inf", "infinity", "-infinity")


def jsonable(obj, nonfinite=str):
    """``obj`` in JSON's types, for ``json.dumps``: dataclasses as objects of their fields,
    enums by lower-case name, keys as strings, tuples as lists, bytes as hex, numpy scalars
    as Python numbers, any other object as its ``str``.

    A non-finite float becomes ``nonfinite(x)``: by default ``"nan"`` / ``"inf"`` /
    ``"-inf"``, which :func:`from_jsonable` reads back; with ``nonfinite=None`` JSON null, and
    so do those strings (a report of run directories written with the default).
    """
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: jsonable(getattr(obj, f.name), nonfinite) for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return obj.name.lower()
    if isinstance(obj, dict):
        return {str(k): jsonable(v, nonfinite) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(o, nonfinite) for o in obj]
    if isinstance(obj, str):
        return None if nonfinite is None and obj.strip().lower() in _NONFINITE else obj
    if obj is None or isinstance(obj, (bool, int)):
        return obj
    if isinstance(obj, float):
        if math.isfinite(obj):
            return obj
        return None if nonfinite is None else nonfinite(obj)
    if isinstance(obj, bytes):
        return obj.hex()
    if isinstance(obj, np.generic):
        return jsonable(obj.item(), nonfinite)
    try:
        return jsonable(float(obj), nonfinite)
    except (TypeError, ValueError):
        return str(obj)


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
    """One history as CSV: a header line, then ``repr`` of each value (exact when read back)."""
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


def schema(history: str) -> pa.Schema:
    """The Arrow schema of a history ("sim", "autopilot" or "sensors"): float64 fields with
    their units, the autopilot's int64 ``time_usec`` (the stream files of
    :mod:`telemetry.history_stream` carry it too)."""
    columns, units = {"sim": (SIM_COLUMNS, SIM_UNITS), "autopilot": (AP_COLUMNS, AP_UNITS),
                      "sensors": (SENSOR_COLUMNS, SENSOR_UNITS)}[history]
    fields = [pa.field(c, pa.float64(), nullable=False, metadata={"unit": units[c]}) for c in columns]
    if history == "autopilot":
        fields.append(pa.field(AP_TIME, pa.int64(), nullable=False, metadata={"unit": AP_TIME_UNIT}))
    return pa.schema(fields, metadata={"history": history})


def _write_parquet(path: Path, history: str, columns, units: dict, data, time_us=None) -> None:
    data = np.asarray(data, dtype=np.float64)
    if data.ndim != 2 or data.shape[1] != len(columns):
        raise ValueError(f"{history} history: {data.shape} values for {len(columns)} columns")
    full = schema(history)
    arrays = [pa.array(col) for col in np.ascontiguousarray(data.T)]
    if time_us is not None:
        arrays.append(pa.array(np.asarray(time_us, dtype=np.int64)))
    elif AP_TIME in full.names:          # an in-process flight: its rows are the steps, no times
        full = full.remove(full.get_field_index(AP_TIME))
    table = pa.Table.from_arrays(arrays, schema=full)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    pq.write_table(table, tmp, use_byte_stream_split=list(columns), **_PARQUET)
    os.replace(tmp, path)
    hs.stream_path(path).unlink(missing_ok=True)    # the complete history replaces a stream of it


def _table(path: Path) -> pa.Table:
    """A history's table: its Parquet file, else the rows its stream file holds (a process
    killed before it consolidated: every complete chunk)."""
    if path.exists() or not hs.stream_path(path).exists():
        return pq.read_table(path)
    # a stream cut before its first chunk (the schema goes with it) holds no rows
    history = {v: k for k, v in _FILES.items()}.get(path.name, "autopilot")
    return hs.stream_table(hs.stream_path(path), schema(history))


def _read_parquet(path: Path) -> tuple[list[str], np.ndarray, np.ndarray | None]:
    table = _table(path)
    names = [n for n in table.column_names if n != AP_TIME]
    for n in names:
        if table.schema.field(n).type != pa.float64():
            raise ValueError(f"{path}: column {n} is {table.schema.field(n).type}, not float64")
    data = (np.column_stack([table.column(n).to_numpy() for n in names]) if names
            else np.zeros((table.num_rows, 0)))
    t = table.column(AP_TIME).to_numpy().astype(np.int64) if AP_TIME in table.column_names else None
    return names, data, t


def write_sim(run_dir: str | Path, sim: np.ndarray) -> Path:
    """RUN_DIR/sim.parquet (the directory is created); returns the file."""
    d = Path(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    _write_parquet(d / SIM_FILE, "sim", SIM_COLUMNS, SIM_UNITS, sim)
    return d / SIM_FILE


def write_sensors(run_dir: str | Path, rows: np.ndarray) -> Path:
    """RUN_DIR/sensors.parquet (sensors mode: the rows of :meth:`sitl.simulator.SimulatorCore.
    sensors_flown`); returns the file."""
    d = Path(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    _write_parquet(d / SENSORS_FILE, "sensors", SENSOR_COLUMNS, SENSOR_UNITS, rows)
    return d / SENSORS_FILE


def read_sensors(run_dir: str | Path) -> tuple[list[str], np.ndarray, dict[str, str]] | None:
    """(columns, rows, units) of RUN_DIR's sensors history (or its stream), None when the run
    has none (a state-mode flight)."""
    path = Path(run_dir) / SENSORS_FILE
    if not _has(path):
        return None
    table = _table(path)
    names = table.column_names
    units = {n: table.schema.field(n).metadata[b"unit"].decode() for n in names}
    return names, np.column_stack([table.column(n).to_numpy() for n in names]), units


def write_simulator_run(run_dir: str | Path, sim: np.ndarray, report: dict) -> None:
    """What a simulator process leaves in RUN_DIR: its history (:func:`write_sim`) and its
    report, ``sim_report.json`` (the directory is created)."""
    write_sim(run_dir, sim)
    write_simulator_report(run_dir, report)


def write_simulator_report(run_dir: str | Path, report: dict) -> None:
    """RUN_DIR/sim_report.json: the simulator process's counters (after its history)."""
    (Path(run_dir) / SIM_REPORT_FILE).write_text(json.dumps(report, indent=2) + "\n")


def write_autopilot(run_dir: str | Path, ap: np.ndarray, time_us=None) -> Path:
    """RUN_DIR/autopilot.parquet, with the ``time_usec`` column when ``time_us`` is given."""
    d = Path(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    if time_us is not None and len(time_us) != len(ap):
        # the core appends a row and its time together; a child stopped between the two appends
        # keeps the rows both have (a writer raising here would lose the whole flight)
        n = min(len(time_us), len(ap))
        ap, time_us = ap[:n], time_us[:n]
    _write_parquet(d / AP_FILE, "autopilot", AP_COLUMNS, AP_UNITS, ap, time_us)
    return d / AP_FILE


def open_stream(run_dir: str | Path, history: str) -> hs.HistoryStream:
    """A stream of RUN_DIR's ``history`` ("sim", "autopilot" or "sensors") that a process appends chunks
    to as it flies (:mod:`telemetry.history_stream`); :func:`finish_stream` makes it the
    Parquet file. Until then the readers here read the stream (every complete chunk)."""
    d = Path(run_dir)
    name = _FILES[history]
    (d / name).unlink(missing_ok=True)    # an older run's file would shadow the stream
    return hs.HistoryStream(hs.stream_path(d / name), schema(history))


def chunk_rows(period_us: int) -> int:
    """Rows per chunk a shell writes to its stream (:data:`telemetry.history_stream.CHUNK_S`)."""
    return hs.chunk_rows(period_us)


def finish_stream(stream: hs.HistoryStream) -> Path:
    """The stream's Parquet file (sim.parquet, autopilot.parquet or sensors.parquet beside it), written from the
    stream in row groups; the stream file is removed."""
    return stream.finish(stream.path.with_suffix(".parquet"), _PARQUET)


def read_sim(run_dir: str | Path) -> tuple[list[str], np.ndarray]:
    """(columns, rows) of RUN_DIR's simulator history (sim.parquet, else an older sim.csv)."""
    d = Path(run_dir)
    if _has(d / SIM_FILE) or not (d / SIM_CSV).exists():
        return _read_parquet(d / SIM_FILE)[:2]
    return read_csv(d / SIM_CSV)


def read_autopilot(run_dir: str | Path) -> tuple[list[str], np.ndarray, np.ndarray | None]:
    """(columns, rows, time_usec or None) of RUN_DIR's autopilot history (autopilot.parquet,
    else an older autopilot.csv and autopilot_time.csv)."""
    d = Path(run_dir)
    if _has(d / AP_FILE) or not (d / AP_CSV).exists():
        return _read_parquet(d / AP_FILE)
    cols, ap = read_csv(d / AP_CSV)
    t = d / AP_TIME_CSV
    return cols, ap, np.loadtxt(t, skiprows=1, ndmin=1, dtype=np.int64) if t.exists() else None


def read_ap_time(run_dir: str | Path) -> np.ndarray | None:
    """The autopilot rows' time_usec, or None when the run has none."""
    d = Path(run_dir)
    if (d / AP_FILE).exists():
        if AP_TIME not in pq.read_schema(d / AP_FILE).names:
            return None
        return pq.read_table(d / AP_FILE, columns=[AP_TIME]).column(AP_TIME).to_numpy().astype(np.int64)
    if _has(d / AP_FILE):
        return read_autopilot(d)[2]
    return read_autopilot(d)[2] if (d / AP_CSV).exists() else None


def history_extent(run_dir: str | Path, history: str) -> tuple[int, int | None, str]:
    """(rows, time_usec of the last row or None, where: "parquet", "stream", "stream, cut
    short", "csv" or "absent") of one history ("sim" or "autopilot"), without reading it
    whole: what a stopped flight kept."""
    d = Path(run_dir)
    path = d / (SIM_FILE if history == "sim" else AP_FILE)
    stream = hs.stream_path(path)
    if path.is_file():
        rows = pq.read_metadata(path).num_rows
        if history == "sim" or not rows or AP_TIME not in pq.read_schema(path).names:
            return rows, None, "parquet"
        return rows, int(pq.read_table(path, columns=[AP_TIME]).column(AP_TIME)[-1].as_py()), "parquet"
    if stream.is_file():
        _, batches, complete = hs.read_stream(stream)
        rows = sum(b.num_rows for b in batches)
        last = (int(batches[-1].column(AP_TIME)[-1].as_py())
                if history == "autopilot" and batches and batches[-1].num_rows else None)
        return rows, last, "stream" if complete else "stream, cut short"
    csv = d / (SIM_CSV if history == "sim" else AP_CSV)
    if csv.is_file():
        with open(csv) as f:
            return sum(1 for _ in f) - 1, None, "csv"
    return 0, None, "absent"


def missing_histories(run_dir: str | Path) -> list[str]:
    """The histories RUN_DIR lacks (Parquet, or the CSV of an older run): [] when it has both."""
    d = Path(run_dir)
    return [f"{new} (or {old})" for new, old in ((SIM_FILE, SIM_CSV), (AP_FILE, AP_CSV))
            if not (_has(d / new) or (d / old).is_file())]


def _has(path: Path) -> bool:
    """A Parquet history is there, or the stream file it is consolidated from."""
    return path.is_file() or hs.stream_path(path).is_file()


def export_csv(run_dir: str | Path, out_dir: str | Path | None = None) -> list[Path]:
    """RUN_DIR's histories as the CSV files of :func:`write_csv` (in ``out_dir``, default
    RUN_DIR); autopilot_time.csv only when the run has times. Returns the files written."""
    d = Path(run_dir)
    out = Path(out_dir) if out_dir is not None else d
    sim_cols, sim = read_sim(d)
    ap_cols, ap, t = read_autopilot(d)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / SIM_CSV, sim_cols, sim)
    write_csv(out / AP_CSV, ap_cols, ap)
    files = [out / SIM_CSV, out / AP_CSV]
    if t is not None:
        write_ap_time(out / AP_TIME_CSV, t)
        files.append(out / AP_TIME_CSV)
    return files


def write(run_dir: str | Path, sim: np.ndarray, ap: np.ndarray, metrics: dict, config: dict,
          ap_time_us=None) -> Path:
    """Write one run; returns the directory."""
    d = Path(run_dir)
    write_sim(d, sim)
    write_autopilot(d, ap, ap_time_us)
    write_facts(d, metrics, config)
    return d


def write_facts(run_dir: str | Path, metrics: dict, config: dict) -> None:
    """RUN_DIR/metrics.json and config.json (a stopped flight's launcher writes them beside
    the histories the processes left)."""
    d = Path(run_dir)
    (d / "metrics.json").write_text(json.dumps(jsonable(metrics), indent=2, sort_keys=True) + "\n")
    (d / "config.json").write_text(json.dumps(jsonable(config), indent=2, sort_keys=True) + "\n")


def read(run_dir: str | Path) -> dict:
    """{'sim': array, 'ap': array, 'ap_time_us': array or None, 'sim_columns', 'ap_columns',
    'metrics', 'config'}."""
    d = Path(run_dir)
    sim_cols, sim = read_sim(d)
    ap_cols, ap, t = read_autopilot(d)
    return {"sim": sim, "ap": ap, "ap_time_us": t, "sim_columns": sim_cols, "ap_columns": ap_cols,
            "metrics": json.loads((d / "metrics.json").read_text()),
            "config": json.loads((d / "config.json").read_text())}
