"""Live telemetry to rerun from both processes into one recording (read out, never fed back).

The simulator logs ground truth, the autopilot logs what it knows; both log into the same
rerun recording (application ``saucer-sitl``, one recording id shared by the two
processes), so a viewer shows them together. Values are the run directory's time histories
unchanged: SI units and radians, one sample per control step.

Timelines: ``sim_time`` (duration, the step's simulation time, exact from the integer µs
clock) is the main one; ``wall_time`` (timestamp, when the step was done) the second. The
wall clock is read every 10 steps (10 ms of simulation time at 1 kHz; the first step has
its own stamp) and interpolated linearly in between, the last few steps continued at the
last rate: exact to well under a millisecond in lockstep, and in real time the steps are
evenly spaced on the wall clock anyway.

Entities, timelines and the blueprint are :mod:`telemetry.rerun_layout`; :mod:`telemetry.rerun_read`
reads a recording back.

Sinks (``--rerun``; ``--viewer`` is ``--rerun spawn``):

* ``save`` (headless default for CI and servers): an .rrd per process, ``--rrd FILE``, else
  ``RUN_DIR/<side>.rrd``, else ``./saucer-sitl-<recording id>.rrd``; the two sides of one
  in-process flight given the same path share one stream and one file. The launcher's
  children write ``RUN_DIR/sim.rrd`` and ``RUN_DIR/autopilot.rrd`` with the same recording
  id: ``rerun RUN_DIR/sim.rrd RUN_DIR/autopilot.rrd`` shows one recording, ``rerun rrd
  merge`` joins the files.
* ``spawn``: the autopilot side starts the venv's ``rerun`` viewer on 127.0.0.1:9876 (or
  reuses one listening there; needs a display), the simulator side connects to it. The
  viewer is started here with ``--bind 127.0.0.1`` (:func:`viewer_command`) rather than by
  ``rr.spawn``, whose viewer listens on every interface.
* ``serve``: the autopilot process serves gRPC on port 9876 for a viewer elsewhere
  (``rerun --connect rerun+http://HOST:9876/proxy``). rerun 0.41's ``serve_grpc`` binds every
  interface (0.0.0.0; it has no bind address), so ``serve`` needs ``--allow-remote`` like any
  socket off loopback (:mod:`sitl.link.endpoints`) and says so at start. The simulator connects to it, so one
  address carries both sides. The autopilot hosts because it exits last (the launcher
  stops it after the simulator); the server buffers from the start (up to 1 GiB), but a
  viewer must connect before the run ends.

The recording id is ``--recording-id``, else one generated per process (both in-process
sides share it); the launcher generates one and passes it to both children.

Cost (the control loop must not notice): per step a tap does one integer comparison, every
10 steps it reads the wall clock; the rows themselves are read from the core's own history
at batch time (the simulator's preallocated array, the autopilot's row list), never copied
per sample, never ``rr.log``. A batch closes when at least 100 ms of simulation time has
accumulated *and* 100 ms of wall time has passed since the previous one (so every 100 ms in
real time, ~100 rows; every 100 ms of wall time, a few thousand rows, in fast lockstep), or
at 20 000 rows. It goes out as one Arrow record batch holding both timelines and every
entity of the side (``rr.send_record_batch``, which rerun cuts into one chunk per entity:
the chunks one ``rr.send_columns`` per entity would make, at about a fifth of the cost).
Encoding and file or network I/O run on rerun's own threads; sending never blocks on an
absent viewer. ``close()`` sends the rest and flushes. Measured in a 1 kHz in-process
flight on a busy 2-vCPU machine: 1-3 µs per step for both sides together in the batch
sends (two thirds of it the autopilot's 17 entities), a longest batch of a few ms in fast
lockstep; the .rrd holds ~0.8 MB per simulated second for both sides.
"""

from __future__ import annotations

import shutil
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pyarrow as pa
import rerun as rr

from telemetry.rerun_layout import (
    _COLUMNS,
    ENTITIES,
    SIDES,
    SIM_TIMELINE,
    WALL_TIMELINE,
    Entity,
    _color,
    blueprint,
    entities,
)

APP_ID = "saucer-sitl"
GRPC_PORT = 9876
GRPC_URL = f"rerun+http://127.0.0.1:{GRPC_PORT}/proxy"
#: A batch closes after at least this much simulation time ...
BATCH_SIM_S = 0.1
#: ... and at least this much wall time since the previous batch, or at this many rows.
BATCH_WALL_S = 0.1
BATCH_MAX_ROWS = 20_000
#: Rows between two wall-clock stamps (rows in between are interpolated).
STAMP_ROWS = 10
#: Entities per record batch when a batch is sent in pieces (:attr:`_Tap.defer`): a whole
#: autopilot batch (17 entities) holds the caller ~1 ms, a piece of 3 ~0.1-0.2 ms (measured).
PIECE_ENTITIES = 3

for _ent in ENTITIES:
    assert _ent.column in _COLUMNS[_ent.side], _ent

_process_recording_id: str | None = None
_shared: dict[tuple, list] = {}       # sink key -> [RecordingStream, users]


def recording_id(args) -> str:
    """``args.recording_id``, else one id generated once per process (shared by both sides)."""
    global _process_recording_id
    rid = getattr(args, "recording_id", None)
    if rid:
        return str(rid)
    if _process_recording_id is None:
        _process_recording_id = str(uuid.uuid4())
    return _process_recording_id


def rrd_path(side: str, args) -> Path:
    """Where ``--rerun save`` writes for ``side`` (see module docstring)."""
    if getattr(args, "rrd", None):
        return Path(args.rrd)
    if getattr(args, "out", None):
        return Path(args.out) / f"{side}.rrd"
    return Path.cwd() / f"saucer-sitl-{recording_id(args)}.rrd"


def viewer_executable() -> str:
    """The ``rerun`` viewer next to this interpreter (the venv's, which matches the SDK), else
    the one on PATH; ValueError when there is none."""
    here = Path(sys.executable).parent / "rerun"
    exe = str(here) if here.exists() else shutil.which("rerun")
    if exe is None:
        raise ValueError("--rerun spawn: no rerun viewer executable found (pip install rerun-sdk); "
                         "use --rerun save or --rerun serve")
    return exe


def viewer_command(port: int = GRPC_PORT) -> list[str]:
    """The viewer's command line for ``spawn``: its gRPC server on loopback only."""
    return [viewer_executable(), "--port", str(port), "--bind", "127.0.0.1", "--memory-limit", "75%",
            "--expect-data-soon"]


def _port_in_use(port: int) -> bool:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0


def _spawn_viewer(rec: rr.RecordingStream, bp) -> None:
    import subprocess

    if not _port_in_use(GRPC_PORT):
        subprocess.Popen(viewer_command(), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                         start_new_session=True)
        print(f"rerun: viewer started on 127.0.0.1:{GRPC_PORT} (loopback)", file=sys.stderr, flush=True)
    rec.connect_grpc(GRPC_URL, default_blueprint=bp)


def _open(side: str, args) -> tuple[tuple, rr.RecordingStream]:
    mode = args.rerun
    rid = recording_id(args)
    if mode == "save":
        path = rrd_path(side, args).resolve()
        key = ("save", str(path), rid)
    elif mode in ("spawn", "serve"):
        key = (mode, side, rid)
    else:
        raise ValueError(f"unknown rerun mode {mode!r} (choose save, spawn or serve)")
    if key in _shared:
        _shared[key][1] += 1
        return key, _shared[key][0]
    rec = rr.RecordingStream(APP_ID, recording_id=rid)
    bp = blueprint()
    if mode == "save":
        path.parent.mkdir(parents=True, exist_ok=True)
        rec.save(path, default_blueprint=bp)
        print(f"rerun: {side} telemetry -> {path} (recording {rid})", file=sys.stderr, flush=True)
    elif side == "autopilot" and mode == "spawn":
        _spawn_viewer(rec, bp)
    elif side == "autopilot":
        url = rec.serve_grpc(grpc_port=GRPC_PORT, default_blueprint=bp)
        print(f"rerun: serving gRPC on 0.0.0.0:{GRPC_PORT} (NOT loopback) at {url} (recording {rid}); "
              f"view with: rerun --connect {url}", file=sys.stderr, flush=True)
        print(f"rerun: WARNING: the telemetry server listens on every interface (--allow-remote): anyone who "
              f"can reach port {GRPC_PORT} can watch this flight", file=sys.stderr, flush=True)
    else:
        rec.connect_grpc(GRPC_URL, default_blueprint=bp)
    _shared[key] = [rec, 1]
    return key, rec


def _release(key: tuple) -> None:
    entry = _shared.get(key)
    if entry is None:
        return
    entry[1] -= 1
    if entry[1] > 0:
        return
    del _shared[key]
    rec = entry[0]
    try:
        rec.flush(timeout_sec=2.0)
    except Exception as exc:  # a viewer gone away must not fail the run
        print(f"rerun: flush at close failed: {exc!r}", file=sys.stderr)
    if key[0] != "serve":      # the server lives until the process exits
        rec.disconnect()


_time_ns = time.time_ns
_perf = time.perf_counter

_INDEX_META = {SIM_TIMELINE: pa.duration("ns"), WALL_TIMELINE: pa.timestamp("ns")}


def _schema(ents: tuple[Entity, ...]) -> pa.Schema:
    """One record batch per flush: both timelines and one ``Scalars`` column per entity."""
    fields = [pa.field(name, typ, metadata={b"rerun:kind": b"index", b"rerun:index_name": name.encode()})
              for name, typ in _INDEX_META.items()]
    for e in ents:
        fields.append(pa.field(f"{e.path}:Scalars:scalars", pa.float64(), metadata={
            b"rerun:kind": b"data", b"rerun:entity_path": e.path.encode(),
            b"rerun:archetype": b"rerun.archetypes.Scalars", b"rerun:component": b"Scalars:scalars",
            b"rerun:component_type": b"rerun.components.Scalar"}))
    return pa.schema(fields)


class _Tap:
    """Common batching: a wall stamp every STAMP_ROWS rows; one columnar send per batch.

    A batch is one Arrow record batch holding both timelines and every entity of the side,
    sent with ``rr.send_record_batch`` (rerun cuts it into one chunk per entity, exactly what
    one ``rr.send_columns`` per entity would send). Measured here at 1 kHz: one call per
    batch costs ~0.2 ms + ~6 ns per entity-row, one ``send_columns`` per entity ~5x that.

    ``defer``: None sends a due batch from ``on_step``; a callable is called instead when a
    batch is due, and whoever it tells then calls :meth:`send_piece` until it returns False,
    each call sending PIECE_ENTITIES entities (the autopilot shell does, one piece per
    event-loop turn, so a batch never holds a HIL reply back for long). The data sent is the
    same either way.
    """

    side = ""

    def __init__(self, rec: rr.RecordingStream, key: tuple, core, period_us: int) -> None:
        self.rec = rec
        self.key = key
        self.core = core
        self.ents = entities(self.side)
        cols = _COLUMNS[self.side]
        self.col_index = np.array([cols.index(e.column) for e in self.ents])
        self.schemas = [_schema(self.ents[i:i + PIECE_ENTITIES]) for i in range(0, len(self.ents), PIECE_ENTITIES)]
        self.schema = _schema(self.ents)
        self.defer = None               # callable: batches are sent in pieces (send_piece)
        self._job = None                # the pieces of the batch being sent (a generator)
        self.every = max(1, int(round(BATCH_SIM_S * 1e6 / period_us)))
        self.mark_n: list[int] = []     # rows done ...
        self.mark_t: list[int] = []     # ... at this wall time [ns since the epoch]
        self.n_sent = 0                 # rows already sent
        self.next_mark = 1              # the first row gets a stamp of its own
        self.next_check = self.every
        self.last_flush = _perf()
        self.batches = 0
        self.send_s = 0.0               # wall time spent sending [s] (see stats())
        self.max_send_s = 0.0
        self.closed = False
        for e in self.ents:
            rec.log(e.path, rr.SeriesLines(names=f"{e.label} [{e.unit}]", colors=_color(e)), static=True)

    def _mark(self, n: int) -> None:
        """n rows are done now: stamp, and send a batch when one is due."""
        self.mark_n.append(n)
        self.mark_t.append(_time_ns())
        self.next_mark = n + STAMP_ROWS
        if n >= self.next_check:
            if _perf() - self.last_flush >= BATCH_WALL_S or n - self.n_sent >= BATCH_MAX_ROWS:
                if self.defer is None:
                    self._send(n)
                elif self._job is None:          # (one batch in flight at a time)
                    self._job = self._pieces(n)
                    self.defer()
            self.next_check = n + self.every

    def wall_ns(self, k0: int, k1: int) -> np.ndarray:
        """Wall time at which rows k0..k1 were done [ns since the epoch]: the stamps, linear in
        between, continued at the last stamps' rate after the last one."""
        mn = np.array(self.mark_n, dtype=np.float64)
        base = self.mark_t[0]
        mt = np.array(self.mark_t, dtype=np.int64) - base
        x = np.arange(k0 + 1, k1 + 1, dtype=np.float64)      # row i is done when i + 1 rows are
        y = np.interp(x, mn, mt.astype(np.float64))
        tail = x > mn[-1]
        if tail.any():
            rate = (mt[-1] - mt[-2]) / (mn[-1] - mn[-2]) if len(mn) > 1 else 0.0
            y[tail] = mt[-1] + rate * (x[tail] - mn[-1])
        return np.round(y).astype(np.int64) + base

    def _send(self, n: int) -> None:
        """Send rows n_sent..n as one record batch."""
        k0 = self.n_sent
        if n <= k0:
            return
        t0 = _perf()
        index, vals = self._arrays(k0, n)
        rr.send_record_batch(pa.RecordBatch.from_arrays(index + [pa.array(v) for v in vals], schema=self.schema),
                             recording=self.rec)
        self._sent(n, _perf() - t0)

    def _pieces(self, n: int):
        """Send rows n_sent..n in pieces of PIECE_ENTITIES entities, one per ``next()``."""
        k0 = self.n_sent
        if n <= k0:
            return
        t0 = _perf()
        index, vals = self._arrays(k0, n)
        for i, schema in enumerate(self.schemas):
            cols = vals[i * PIECE_ENTITIES:(i + 1) * PIECE_ENTITIES]
            rr.send_record_batch(pa.RecordBatch.from_arrays(index + [pa.array(v) for v in cols], schema=schema),
                                 recording=self.rec)
            t1 = _perf()
            self.send_s += t1 - t0
            self.max_send_s = max(self.max_send_s, t1 - t0)
            yield
            t0 = _perf()
        self._sent(n, 0.0)

    def send_piece(self) -> bool:
        """Deferred mode: send the next piece of the batch due; False when none is left."""
        if self._job is None:
            return False
        try:
            next(self._job)
            return True
        except StopIteration:
            self._job = None
            return False

    def _arrays(self, k0: int, k1: int) -> tuple[list, np.ndarray]:
        """([sim time, wall time] Arrow arrays, values [entity, row]) of rows k0..k1."""
        rows, t_ns = self._rows(k0, k1)
        wall = self.wall_ns(k0, k1)
        vals = np.ascontiguousarray(rows[:, self.col_index].T)   # one contiguous row per entity
        return [pa.array(t_ns.view("timedelta64[ns]")), pa.array(wall.view("datetime64[ns]"))], vals

    def _sent(self, n: int, dt_s: float) -> None:
        """Rows up to n are sent (in ``dt_s`` of one uninterrupted send, 0 when counted per piece)."""
        self.n_sent = n
        keep = max(0, len(self.mark_n) - 2)                   # the last two stamps give the rate
        while keep > 0 and self.mark_n[keep] > n:
            keep -= 1
        del self.mark_n[:keep], self.mark_t[:keep]
        self.batches += 1
        self.send_s += dt_s
        self.max_send_s = max(self.max_send_s, dt_s)
        self.last_flush = _perf()

    def stats(self) -> dict:
        """Rows and batches sent, wall time spent sending (total, and the longest uninterrupted
        send: a batch, or a piece of one when deferred) [s]."""
        return {"side": self.side, "rows": self.n_sent, "batches": self.batches,
                "send_seconds": self.send_s, "max_batch_seconds": self.max_send_s}

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            while self.send_piece():          # a deferred batch still in flight
                pass
            n = self._count()
            if n > self.n_sent:
                if not self.mark_n:
                    self.mark_n.append(n)
                    self.mark_t.append(_time_ns())
                self._send(n)
        finally:
            _release(self.key)


class SimTap(_Tap):
    """Ground truth from :class:`sitl.simulator.SimulatorCore`: rows of ``core.history``."""

    side = "sim"

    def __init__(self, rec, key, core) -> None:
        super().__init__(rec, key, core, core.period_us)
        self.period_ns = core.period_us * 1000

    def on_step(self, core) -> None:
        if core.k >= self.next_mark:          # the hot path is this one comparison
            self._mark(core.k)

    def _count(self) -> int:
        return self.core.k

    def _rows(self, k0: int, k1: int):
        return self.core.history[k0:k1], np.arange(k0, k1, dtype=np.int64) * self.period_ns


class AutopilotTap(_Tap):
    """What the autopilot knows, from :class:`autopilot.core.AutopilotCore`: ``core.rows``,
    counted from the first row of the flight (``core.rows_taken`` of them may be on disk
    already; a repeated state answered again adds no row, so it adds no sample)."""

    side = "autopilot"

    def __init__(self, rec, key, core) -> None:
        super().__init__(rec, key, core, core.period_us)

    def on_step(self, core) -> None:
        n = len(core.rows) + core.rows_taken
        if n >= self.next_mark:               # the hot path is this one comparison
            self._mark(n)

    def _count(self) -> int:
        return len(self.core.rows) + self.core.rows_taken

    def _rows(self, k0: int, k1: int):
        # rows the shell streamed to disk are gone from the core; it takes none this tap has
        # not sent (autopilot.process.hil_reader.stream_history)
        off = self.core.rows_taken
        rows = np.concatenate(self.core.rows[k0 - off:k1 - off]).reshape(k1 - k0, -1)
        return rows, np.array(self.core.times_us[k0 - off:k1 - off], dtype=np.int64) * 1000


def taps_factory(side: str, args):
    """``factory(core) -> [tap]`` for ``side`` ("sim" or "autopilot") and the CLI options
    ``args.rerun`` (save/spawn/serve), ``args.rrd``, ``args.recording_id``, ``args.out``."""
    if side not in SIDES:
        raise ValueError(f"side must be one of {SIDES}, not {side!r}")
    if args.rerun not in ("save", "spawn", "serve"):
        raise ValueError(f"unknown rerun mode {args.rerun!r} (choose save, spawn or serve)")
    if args.rerun == "spawn":
        viewer_executable()              # fail before the flight, not in the middle
    if args.rerun == "serve" and side == "autopilot" and not getattr(args, "allow_remote", False):
        raise ValueError(f"--rerun serve: rerun's gRPC server listens on every interface (0.0.0.0:{GRPC_PORT}; "
                         "it cannot bind loopback only): pass --allow-remote, or use --rerun save or spawn")
    cls = SimTap if side == "sim" else AutopilotTap

    def factory(core) -> list:
        key, rec = _open(side, args)
        return [cls(rec, key, core)]

    return factory


__all__ = ["taps_factory", "recording_id", "rrd_path"]
