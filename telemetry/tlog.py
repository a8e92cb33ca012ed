"""MAVLink telemetry logs (.tlog) as QGroundControl, MAVProxy and pymavlink write them.

Format (pymavlink ``mavutil.mavlogfile``): a sequence of records, each an 8-byte big-endian
timestamp [µs since the Unix epoch, wall clock] followed by one raw MAVLink frame (v1 or
v2, exactly the bytes on the wire). pymavlink keeps the link number in the timestamp's two
low bits, so a timestamp is written as ``(t_us & ~3) | link``. Readable by
``mavutil.mavlink_connection(path)``, ``mavlogdump.py``, ``MAVExplorer.py``, QGC replay.

Nothing is decoded or re-encoded: the writer stores the bytes it is handed. A datagram may
hold several frames; :meth:`TlogWriter.write_datagram` splits it at frame boundaries (the
format cannot hold bytes that are not a frame; those are counted, not written).

Refused datagrams (a receiver's drops: junk, bad CRC, floods) go through
:meth:`TlogWriter.write_dropped`, which writes the first ``drop_budget`` of them that are
one whole frame (a bad CRC, a wrong id; 1000 by default: enough to see what an attack or a
broken client sent) as one record each, and counts the rest (and every datagram that is not
a frame) in ``dropped_unlogged``. So a flood cannot grow a log without bound: the dropped
ones add at most ``drop_budget`` records, ``drop_budget`` x MAX_RECORD = 288 kB (8 + 280,
the longest signed MAVLink 2 frame). Accepted traffic is all written; it is bounded by what
the receiver accepts and answers.

Cost: one ``struct.pack`` and one buffered ``write`` per frame (~0.5 µs here), no flush on the
hot path; :meth:`close` flushes.
"""

from __future__ import annotations

import struct
import time
from pathlib import Path

from sitl.link.framing import CRC_LEN, FRAME_MAX, HEADER_V2, IFLAG_SIGNED, SIGNATURE_LEN, STX_V1, STX_V2, frame_length

_pack = struct.Struct(">Q").pack
_time_ns = time.time_ns

DROP_BUDGET = 1000           # refused datagrams written per log (write_dropped)
MAX_RECORD = 8 + FRAME_MAX   # timestamp + the longest MAVLink frame (signed MAVLink 2) [bytes]


class TlogWriter:
    """Append MAVLink frames to a .tlog file.

    ``write(frame, t_usec=None, link=0)``: one frame; ``t_usec`` defaults to the wall clock
    now [µs since the epoch] (what every .tlog tool expects), ``link`` 0..3.
    """

    def __init__(self, path: str | Path, buffering: int = 1 << 20, drop_budget: int = DROP_BUDGET) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "wb", buffering=buffering)  # noqa: SIM115 - closed in close()
        self._write = self._f.write
        self.frames = 0
        self.skipped_bytes = 0
        self.drop_budget = drop_budget
        self.dropped_logged = 0      # refused datagrams written (at most drop_budget)
        self.dropped_unlogged = 0    # refused datagrams counted but not written

    def write_dropped(self, data: bytes, t_usec: int | None = None, link: int = 0) -> None:
        """Record a datagram the receiver refused as one record, if it is one whole frame and
        the drop budget lasts; else only count it."""
        if self.dropped_logged >= self.drop_budget or not 0 < frame_length(data) == len(data):
            self.dropped_unlogged += 1
            return
        self.dropped_logged += 1
        self.write(data, t_usec, link)

    def stats(self) -> dict:
        """Counters for a run report."""
        return {"frames": self.frames, "skipped_bytes": self.skipped_bytes, "dropped_logged": self.dropped_logged,
                "dropped_unlogged": self.dropped_unlogged}

    def write(self, frame: bytes, t_usec: int | None = None, link: int = 0) -> None:
        """Record one raw MAVLink frame."""
        t = _time_ns() // 1000 if t_usec is None else t_usec
        self._write(_pack((t & ~3) | (link & 3)) + frame)
        self.frames += 1

    def write_datagram(self, data: bytes, t_usec: int | None = None, link: int = 0) -> None:
        """Record every frame of one datagram (all with the same timestamp)."""
        n = len(data)
        if n > 2 and data[0] == STX_V2 and n == HEADER_V2 + CRC_LEN + data[1] + (
                SIGNATURE_LEN if data[2] & IFLAG_SIGNED else 0):
            self.write(data, t_usec, link)      # the usual case: one MAVLink 2 frame
            return
        t = _time_ns() // 1000 if t_usec is None else t_usec
        i = 0
        while i < n:
            m = frame_length(data, i)
            if m == 0:
                j = i + 1                       # resynchronise on the next start byte
                while j < n and data[j] not in (STX_V2, STX_V1):
                    j += 1
                self.skipped_bytes += j - i
                i = j
                continue
            self.write(data[i:i + m], t, link)
            i += m

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    @property
    def closed(self) -> bool:
        return self._f.closed

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def records(path: str | Path) -> list[tuple[int, bytes]]:
    """(timestamp field, frame) of every record of a .tlog; ValueError where one is not a frame."""
    buf = Path(path).read_bytes()
    out, i = [], 0
    while i < len(buf):
        m = frame_length(buf, i + 8)
        if m == 0:
            raise ValueError(f"{path}: no MAVLink frame in the record at byte {i}")
        out.append((struct.unpack_from(">Q", buf, i)[0], buf[i + 8:i + 8 + m]))
        i += 8 + m
    return out


__all__ = ["TlogWriter", "frame_length", "records", "DROP_BUDGET", "MAX_RECORD"]
