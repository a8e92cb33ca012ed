"""The autopilot's input journal (``RUN_DIR/autopilot_journal.bin``): every call its shell
made into :class:`autopilot.core.AutopilotCore`, with the exact clock value it passed and
what the core returned, so a run replays bit for bit (:mod:`sitl.flight.replay`).

Why not a second .tlog: a tlog timestamp is whole microseconds with the link number in its
two low bits, and the core's ``now`` is a float64 of ``time.monotonic()`` [s]. The TIMESYNC
round trip (and from it the prediction horizon) and the stale-stream timer are computed
from ``now``; rounded to 4 µs a replay could pick another horizon than the flight did. The
journal keeps ``now`` as the float64 the core saw, and the configuration the core was built
with, in one file.

Layout (big-endian)::

    MAGIC (8 bytes) | header length (uint32) | header (UTF-8 JSON)
    record*         | END record

    record = kind (uint8) | now (float64 [s, the shell's clock]) | n_in (uint16) | n_out (uint16)
             | input (n_in bytes) | output (n_out bytes)

The header holds ``format``, ``scenario``, ``params`` and ``core`` (the constructor options of
:meth:`AutopilotCore.options`), as :func:`telemetry.rundir.jsonable` writes them (floats by
``repr``, so they read back bit for bit). Record kinds, :class:`Kind`:

* ``RECEIVE``  ``core.receive(input, now)`` returned ``output`` (empty: None).
* ``TIMER``    ``core.handle_timer(now)`` returned ``output`` (empty: None).
* ``SENT``     a frame of ``core.datagrams_to_send()`` (TIMESYNC requests), as ``output``.
* ``PARAMS``   ``core.set_params(p)`` between two steps, ``input`` the parameters as JSON.
* ``ALTITUDE`` ``core.set_altitude_target(a)``, ``input`` a as float64 [m].
* ``END``      written by :meth:`JournalWriter.close` (``input``: the record count as JSON);
  a journal without it was cut short (the process was killed, or the disk filled).

Cost: one ``struct.pack``, one concatenation and one buffered ``write`` per call (measured
~0.5 µs, as :class:`telemetry.tlog.TlogWriter`); the shell writes after the reply's
``sendto``, so the reply latency does not include it.
"""

from __future__ import annotations

import enum
import json
import struct
from dataclasses import dataclass
from pathlib import Path

MAGIC = b"SAUCERJ\x01"
FORMAT = 1
FILENAME = "autopilot_journal.bin"
_REC = struct.Struct(">BdHH")
_pack = _REC.pack
_F64 = struct.Struct(">d")


class Kind(enum.IntEnum):
    """What one journal record stands for (module docstring)."""

    RECEIVE = 1
    TIMER = 2
    SENT = 3
    PARAMS = 4
    ALTITUDE = 5
    END = 255


class JournalError(ValueError):
    """The journal is missing, not a journal, or cut short (the message says which and where)."""


@dataclass(frozen=True)
class Record:
    kind: Kind
    now: float            # the shell's clock [s] passed to the core (0.0 where none was)
    data: bytes           # input
    out: bytes            # what the core returned


class JournalWriter:
    """Append the core's inputs and outputs to a journal; :meth:`close` writes END and flushes.

    The methods are bound once (``self.receive = ...``) so a hot-path call is one Python
    call, one ``pack`` and one ``write``.
    """

    def __init__(self, path: str | Path, header: dict, buffering: int = 1 << 20) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "wb", buffering=buffering)  # noqa: SIM115 - closed in close()
        head = json.dumps({"format": FORMAT, **header}, sort_keys=True).encode()
        self._f.write(MAGIC + struct.pack(">I", len(head)) + head)
        self.records = 0
        write = self._f.write

        def receive(now: float, data: bytes, reply: bytes | None) -> None:
            out = reply or b""
            write(_pack(1, now, len(data), len(out)) + data + out)
            self.records += 1
        self.receive = receive

    def _write(self, kind: Kind, now: float, data: bytes = b"", out: bytes = b"") -> None:
        self._f.write(_pack(kind, now, len(data), len(out)) + data + out)
        self.records += 1

    def timer(self, now: float, out: bytes | None) -> None:
        self._write(Kind.TIMER, now, b"", out or b"")

    def sent(self, frame: bytes) -> None:
        self._write(Kind.SENT, 0.0, b"", frame)

    def params(self, now: float, params_json: dict) -> None:
        self._write(Kind.PARAMS, now, json.dumps(params_json, sort_keys=True).encode())

    def altitude(self, now: float, alt_m: float) -> None:
        self._write(Kind.ALTITUDE, now, _F64.pack(alt_m))

    def close(self) -> None:
        if self._f.closed:
            return
        self._write(Kind.END, 0.0, json.dumps({"records": self.records}).encode())
        self._f.close()

    @property
    def closed(self) -> bool:
        return self._f.closed


def read(path: str | Path, partial: bool = False) -> tuple[dict, list[Record]]:
    """(header, records without END) of a journal. Raises :class:`JournalError` when the
    file is missing or not a journal, and when it is cut short (a record incomplete, or no
    END record) unless ``partial``, which returns the complete records before the cut."""
    p = Path(path)
    try:
        buf = p.read_bytes()
    except OSError as exc:
        raise JournalError(f"{p}: {exc.strerror}") from None
    if buf[:len(MAGIC)] != MAGIC or len(buf) < len(MAGIC) + 4:
        raise JournalError(f"{p}: not an autopilot journal (no {MAGIC!r} at the start)")
    i = len(MAGIC)
    (n_head,) = struct.unpack_from(">I", buf, i)
    i += 4
    try:
        header = json.loads(buf[i:i + n_head])
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise JournalError(f"{p}: header unreadable (cut short at byte {len(buf)}?)") from None
    if header.get("format") != FORMAT:
        raise JournalError(f"{p}: journal format {header.get('format')!r}, this replay reads {FORMAT}")
    i += n_head
    out: list[Record] = []
    n = len(buf)
    while i < n:
        if i + _REC.size > n:
            break
        kind, now, n_in, n_out = _REC.unpack_from(buf, i)
        j = i + _REC.size
        if j + n_in + n_out > n:
            break
        try:
            k = Kind(kind)
        except ValueError:
            raise JournalError(f"{p}: unknown record kind {kind} at byte {i} (corrupt journal)") from None
        if k == Kind.END:
            expected = json.loads(buf[j:j + n_in]).get("records")
            if expected != len(out):
                raise JournalError(f"{p}: END says {expected} records, {len(out)} read (corrupt journal)")
            return header, out
        out.append(Record(k, now, bytes(buf[j:j + n_in]), bytes(buf[j + n_in:j + n_in + n_out])))
        i = j + n_in + n_out
    if partial:
        return header, out
    cut = f"record incomplete at byte {i}" if i < n else "no END record"
    raise JournalError(f"{p}: cut short after {len(out)} records ({cut}): the autopilot did not close "
                       f"its journal (killed, or the disk filled); --partial replays the records before the cut")


def f64(data: bytes) -> float:
    """The float64 of an ALTITUDE record's input."""
    return _F64.unpack(data)[0]


__all__ = ["FILENAME", "JournalError", "JournalWriter", "Kind", "Record", "f64", "read"]
