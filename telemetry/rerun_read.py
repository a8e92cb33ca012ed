"""Reading a live-telemetry recording back (:mod:`telemetry.rerun_stream`): an .rrd read with rerun's own
reader, its blueprint's views and every Scalars entity on both timelines."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr

from telemetry.rerun_layout import SIM_TIMELINE, WALL_TIMELINE


def _blueprint_views(reader) -> dict[str, str]:
    """{view title: origin} of the time-series views in the file's blueprint(s)."""
    views = {}
    for bp in reader.blueprints():
        for chunk in reader.stream(store=bp):
            b = chunk.to_record_batch()
            if "ViewBlueprint:display_name" in b.schema.names and "ViewBlueprint:space_origin" in b.schema.names:
                for name, origin in zip(b.column("ViewBlueprint:display_name").to_pylist(),
                                        b.column("ViewBlueprint:space_origin").to_pylist(), strict=True):
                    if name and origin:
                        views[name[0]] = origin[0]
    return views


def read_rrd(path: str | Path) -> tuple[dict, dict[str, dict[str, np.ndarray]]]:
    """Read an .rrd with rerun's own reader: ({'recording_id', 'application_id', 'views'},
    {entity path: {'sim_time_ns', 'wall_time_ns', 'value'}}) for every Scalars entity."""
    reader = rr.chunk.RrdReader(str(path))
    recs = reader.recordings()
    if not recs:
        raise ValueError(f"{path}: no recording")
    info = {"recording_id": recs[0].recording_id, "application_id": recs[0].application_id,
            "views": _blueprint_views(reader)}
    parts: dict[str, list] = {}
    for chunk in reader.stream():
        if chunk.is_static:
            continue
        b = chunk.to_record_batch()
        names = b.schema.names
        if "Scalars:scalars" not in names or SIM_TIMELINE not in names:
            continue
        t = b.column(SIM_TIMELINE).cast("int64").to_numpy()
        w = b.column(WALL_TIMELINE).cast("int64").to_numpy()
        v = b.column("Scalars:scalars").flatten().to_numpy()
        parts.setdefault(chunk.entity_path, []).append((t, w, v))
    out = {}
    for path_, chunks in parts.items():
        t = np.concatenate([c[0] for c in chunks])
        order = np.argsort(t, kind="stable")
        out[path_] = {"sim_time_ns": t[order],
                      "wall_time_ns": np.concatenate([c[1] for c in chunks])[order],
                      "value": np.concatenate([c[2] for c in chunks])[order]}
    return info, out
