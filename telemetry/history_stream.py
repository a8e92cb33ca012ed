"""Histories streamed to disk as a flight goes: an Arrow IPC stream per history, consolidated
into the run directory's Parquet file at a clean end (:mod:`telemetry.rundir`).

Why a stream first, not Parquet row groups: a Parquet file is readable only once its footer
is written, so a process killed with SIGKILL half-way leaves nothing readable. An Arrow IPC
stream (``sim.arrows``, ``autopilot.arrows``; the format's registered extension) is a schema
message followed by one message per record batch, and a reader takes every complete batch up
to a cut (:func:`read_stream`). Each batch is written with one ``write`` to the kernel (a
buffered stream flushed per batch), so a SIGKILL loses only the rows not yet handed over:
less than one chunk (:data:`CHUNK_S` of simulated flight) plus the batch being written.

Schema: the same fields as the Parquet file (float64 columns in SI with ``{"unit": ...}``,
the autopilot's int64 ``time_usec``, ``{"history": ...}``): :func:`telemetry.rundir.schema`.
Batches are uncompressed (a 1000-row batch of the autopilot's columns took ~0.4-0.9 ms to
write on a loaded 2-core machine, under 1 µs per step; lz4 or zstd compression doubled or
tripled that for 5 % less size); the Parquet file written at the end is
zstd-compressed as before, and the stream is removed once it is.

Consolidation (:func:`consolidate`) reads the stream memory-mapped and writes the Parquet
file in row groups of :data:`ROW_GROUP_ROWS` rows, so a one-hour history never sits in
memory whole; the file is written under a temporary name and renamed, then the stream is
removed: a process killed while consolidating leaves the stream, which the readers fall
back to.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.ipc as ipc
import pyarrow.parquet as pq

#: Simulated time per chunk [s]: what a SIGKILL can lose at most (plus the batch in flight).
CHUNK_S = 0.5
#: Rows per row group of the consolidated Parquet file (~43 MB of the autopilot's columns).
ROW_GROUP_ROWS = 1 << 17
#: Stream file of a Parquet history: ``sim.parquet`` -> ``sim.arrows``.
SUFFIX = ".arrows"


def stream_path(parquet_path: Path) -> Path:
    """The stream file a Parquet history is consolidated from (``sim.parquet`` -> ``sim.arrows``)."""
    return parquet_path.with_suffix(SUFFIX)


def chunk_rows(period_us: int, chunk_s: float = CHUNK_S) -> int:
    """Rows per chunk: :data:`CHUNK_S` of steps of ``period_us`` (at least one)."""
    return max(1, int(round(chunk_s * 1e6 / period_us)))


class HistoryStream:
    """Append chunks of one history to its stream file (``RUN_DIR/sim.arrows``).

    ``write(rows, time_us=None)``: ``rows`` float64 [n, columns] (and the int64 times of
    the autopilot's rows); :meth:`close` ends the stream, :meth:`finish` also consolidates
    it into the Parquet file. ``rows_written``: rows handed to the kernel so far.
    """

    def __init__(self, path: str | Path, schema: pa.Schema) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.schema = schema
        self.names = [f.name for f in schema]
        self._raw = pa.OSFile(str(self.path), "wb")
        self._buf = pa.BufferedOutputStream(self._raw, 1 << 20)
        self._w = ipc.new_stream(self._buf, schema)
        self._buf.flush()   # (pyarrow writes the schema with the first batch: an empty file has no rows)
        self.rows_written = 0
        self.batches = 0
        self.closed = False

    def write(self, rows: np.ndarray, time_us=None) -> None:
        if not len(rows):
            return
        cols = np.ascontiguousarray(np.asarray(rows, dtype=np.float64).T)
        arrays = [pa.array(c) for c in cols]
        if time_us is not None:
            arrays.append(pa.array(np.asarray(time_us, dtype=np.int64)))
        self._w.write_batch(pa.RecordBatch.from_arrays(arrays, schema=self.schema))
        self._buf.flush()                     # one write to the kernel: survives a SIGKILL
        self.rows_written += len(rows)
        self.batches += 1

    def close(self) -> None:
        """End the stream (its end-of-stream marker) and close the file."""
        if self.closed:
            return
        self.closed = True
        self._w.close()
        self._buf.close()

    def finish(self, parquet_path: str | Path, parquet_options: dict) -> Path:
        """:meth:`close`, then :func:`consolidate` into ``parquet_path`` (a history without a
        row, as a flight that never started, gives a file of no rows)."""
        self.close()
        return consolidate(self.path, Path(parquet_path), parquet_options, self.schema)


def read_stream(path: str | Path) -> tuple[pa.Schema | None, list[pa.RecordBatch], bool]:
    """(schema, every complete batch, complete) of a stream file; ``complete`` False when it
    was cut short (a killed writer): the batches up to the cut are returned. A file cut
    inside its schema gives (None, [], False)."""
    src = pa.memory_map(str(path), "r")
    try:
        reader = ipc.open_stream(src)
    except (pa.ArrowInvalid, OSError, EOFError):
        return None, [], False
    batches = []
    while True:
        try:
            batches.append(reader.read_next_batch())
        except StopIteration:
            return reader.schema, batches, _ended(path)
        except (pa.ArrowInvalid, OSError, EOFError):
            return reader.schema, batches, False


def _ended(path: str | Path) -> bool:
    """The stream ends with its end-of-stream marker (0xFFFFFFFF then a zero length)."""
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        if f.tell() < 8:
            return False
        f.seek(-8, os.SEEK_END)
        return f.read(8) == b"\xff\xff\xff\xff\x00\x00\x00\x00"


def stream_table(path: str | Path, schema: pa.Schema | None = None) -> pa.Table:
    """The rows of a stream file (up to a cut) as one table; ``schema`` when it has none yet."""
    got, batches, _ = read_stream(path)
    got = got if got is not None else schema
    if got is None:
        raise ValueError(f"{path}: not an Arrow IPC stream (cut before its schema)")
    return pa.Table.from_batches(batches, schema=got)


def stream_rows(path: str | Path) -> int:
    """Rows readable from a stream file (0 when it has none)."""
    return sum(b.num_rows for b in read_stream(path)[1])


def consolidate(stream: Path, parquet_path: Path, parquet_options: dict, schema: pa.Schema | None = None) -> Path:
    """Write the stream's rows to ``parquet_path`` (row groups of :data:`ROW_GROUP_ROWS`,
    under a temporary name renamed when complete), then remove the stream. ``schema``: the
    history's, for a stream cut before its first batch (pyarrow writes the schema with it)."""
    got, batches, _ = read_stream(stream)
    schema = got if got is not None else schema
    if schema is None:
        raise ValueError(f"{stream}: not an Arrow IPC stream (cut before its schema)")
    floats = [f.name for f in schema if f.type == pa.float64()]
    tmp = parquet_path.with_name(f".{parquet_path.name}.tmp-{os.getpid()}")
    with pq.ParquetWriter(tmp, schema, use_byte_stream_split=floats, **parquet_options) as w:
        group: list[pa.RecordBatch] = []
        n = 0
        for b in batches:
            group.append(b)
            n += b.num_rows
            if n >= ROW_GROUP_ROWS:
                w.write_table(pa.Table.from_batches(group, schema=schema), row_group_size=n)
                group, n = [], 0
        if group or not batches:
            w.write_table(pa.Table.from_batches(group, schema=schema), row_group_size=max(n, 1))
    os.replace(tmp, parquet_path)
    stream.unlink(missing_ok=True)
    return parquet_path
