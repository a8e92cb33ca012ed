"""The byte-stream receive path (sans-IO: no socket, no clock): MAVLink frames out of a stream.

A serial line (or a pty, a TCP link) delivers bytes, not datagrams: a read may hold part of a
frame, several frames, or line noise between them. :class:`StreamParser` turns reads into
whole frames, exactly the bytes on the wire, in order; the cores then take each frame as if it
had come as one UDP datagram (``core.receive(frame, now)``), so everything after framing is
judged once, in one place.

    parser = StreamParser()
    for frame in parser.feed(os.read(fd, 4096)):
        reply = core.receive(frame, now)

What is a frame (MAVLink 1 and 2, pymavlink's constants and the dialect's CRC_EXTRA table,
``pymavlink.dialects.v20.common`` as in :mod:`sitl.link.hil` and the ground-station link):

    v2  0xFD len incompat compat seq sys comp msgid[3] payload[len] crc[2] (signature[13] if
        incompat & MAVLINK_IFLAG_SIGNED)
    v1  0xFE len seq sys comp msgid payload[len] crc[2]

A candidate starts at a start byte. It is returned when it is complete and its CRC (X.25
with the message's CRC_EXTRA, the compiled :func:`sitl.link.framing.x25`) is right; else its
start byte is skipped and the search resumes at the next start byte (resynchronisation).

Liveness. A candidate whose length asks for more bytes than have arrived is normally kept
until they do; but noise holding a start byte can claim up to 280 bytes, and in lockstep the
sender of the frame behind it waits for the answer: holding that frame would deadlock the
loop. So an incomplete head candidate is dropped as soon as a complete, CRC-valid frame starts
at a later byte of the buffer (``truncated``). The one frame this could lose is a genuine one
whose own payload carries a complete valid frame while its tail is still on the wire; the HIL
messages never do (nor does anything but a tunnelled MAVLink stream). It follows that the
buffer holds at most one incomplete candidate, less than :data:`FRAME_MAX` bytes.

The one ambiguity of the format: the CRC does not cover a signature block, so a signed frame
cut inside it takes the next frame's first bytes for its signature. When that next frame is
complete in the same read, it says so (a complete frame starting in the block) and wins;
when it is not, the signed frame is returned (its signature check then refuses it) and the
next frame is lost. Waiting instead would hold every genuine signed frame whose signature
holds a start byte (one in ten) until more bytes came: the lockstep deadlock again.

Drops the parser counts (:meth:`StreamParser.counters`, names as the UDP path's
:class:`sitl.link.contract.Drop` values where the kind is the same):

    garbage_bytes  every byte not returned in a frame and no longer held (noise, broken
                   frames, their skipped start bytes)
    bad_crc        a complete candidate of a known message whose CRC is wrong
    bad_length     unknown incompat flags, a MAVLink 2 payload of 0 bytes, or a payload longer
                   than its message (checked from the header, before the CRC, so that such a
                   candidate never waits for bytes)
    unknown_msgid  a message id the dialect does not define: its CRC cannot be checked
    truncated      an incomplete candidate dropped because a complete frame starts after it;
                   or a signed frame with a complete frame starting inside its signature block
                   (the CRC does not cover the block: the frame was cut in it)

Each start byte outside the frames returned is counted once, under one of these four kinds
(the scan resumes at the byte after it), except the one held for the next read.

and what passes: ``frames`` (``mavlink1`` and ``signed`` of them). The cores still count
what they judge on every frame, as on UDP: a CRC-valid frame that is MAVLink 1
(not_mavlink2), signed (signed_unexpected) or another message (unknown_msgid) on the HIL
link, from another system or component (wrong_source), NaN or impossible values
(not_finite, out_of_range) or old (stale_time). A signature is not checked here (that is
:mod:`sitl.link.signing`'s business). too_short and not_mavlink2 do not arise in a stream:
a stream has no datagram boundaries, so short or non-MAVLink bytes are garbage.

Speed: the scan, the header checks and the CRC run in one compiled call per read (measured
next to the UDP path's receive by ``saucer-sitl bench --what stream``); Python only slices the
frames out of the buffer.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from sitl.link.contract import Drop
from sitl.link.framing import (  # pymavlink's framing constants, one place (and the codec's dialect)
    CRC_LEN,
    DIALECT,
    FRAME_MAX,
    HEADER_V1,
    HEADER_V2,
    IFLAG_SIGNED,
    SIGNATURE_LEN,
    STX_V1,
    STX_V2,
    x25,
)

#: Counter names, in the order of the compiled counter array.
COUNTERS = ("frames", "mavlink1", "signed", "garbage_bytes", Drop.BAD_CRC.value, Drop.BAD_LENGTH.value,
            Drop.UNKNOWN_MSG.value, "truncated")
(_FRAMES, _V1, _SIGNED, _GARBAGE, _BAD_CRC, _BAD_LENGTH, _UNKNOWN, _TRUNCATED) = range(len(COUNTERS))
_INCOMPLETE = -1    # candidate status beside _FRAMES and the drop indices


def dialect_tables(dialect=DIALECT) -> tuple[np.ndarray, np.ndarray]:
    """(CRC_EXTRA, longest payload [bytes]) indexed by message id, −1 where the dialect defines
    no message; from pymavlink's generated classes (the longest payload includes extensions)."""
    top = max(dialect.mavlink_map) + 1
    extra, longest = np.full(top, -1, np.int64), np.full(top, -1, np.int64)
    for msgid, cls in dialect.mavlink_map.items():
        extra[msgid], longest[msgid] = cls.crc_extra, cls.unpacker.size
    return extra, longest


_TABLES = np.stack(dialect_tables())     # [0] CRC_EXTRA, [1] longest payload, by message id


@njit(cache=True)
def _candidate(buf: np.ndarray, s: int, n: int, crc_extra: np.ndarray, longest: np.ndarray):
    """(status, frame length [bytes]) of the candidate at start byte ``buf[s]`` of ``buf[:n]``:
    status _FRAMES (complete and CRC-valid), _INCOMPLETE, or the drop counter's index."""
    have = n - s
    if buf[s] == STX_V2:
        if have < HEADER_V2:
            return _INCOMPLETE, 0
        plen = np.int64(buf[s + 1])
        incompat = buf[s + 2]
        if incompat & ~IFLAG_SIGNED or plen == 0:
            return _BAD_LENGTH, 0
        msgid = np.int64(buf[s + 7]) | (np.int64(buf[s + 8]) << 8) | (np.int64(buf[s + 9]) << 16)
        head = HEADER_V2
        total = HEADER_V2 + plen + CRC_LEN + (SIGNATURE_LEN if incompat & IFLAG_SIGNED else 0)
    else:
        if have < HEADER_V1:
            return _INCOMPLETE, 0
        plen = np.int64(buf[s + 1])
        msgid = np.int64(buf[s + 5])
        head = HEADER_V1
        total = HEADER_V1 + plen + CRC_LEN
    if msgid >= crc_extra.size or crc_extra[msgid] < 0:
        return _UNKNOWN, 0
    if plen > longest[msgid]:
        return _BAD_LENGTH, 0
    if have < total:
        return _INCOMPLETE, 0
    c = s + head + plen
    if x25(buf, s + 1, c, crc_extra[msgid]) != (np.int64(buf[c]) | (np.int64(buf[c + 1]) << 8)):
        return _BAD_CRC, 0
    return _FRAMES, total


@njit(cache=True)
def _next_start(buf: np.ndarray, i: int, n: int) -> int:
    while i < n and buf[i] != STX_V2 and buf[i] != STX_V1:
        i += 1
    return i


@njit(cache=True)
def _frame_in(buf: np.ndarray, i: int, stop: int, n: int, crc_extra: np.ndarray, longest: np.ndarray) -> int:
    """Start of the first complete CRC-valid frame of ``buf[:n]`` starting in ``buf[i:stop]``, or -1."""
    while True:
        i = _next_start(buf, i, stop)
        if i >= stop:
            return -1
        if _candidate(buf, i, n, crc_extra, longest)[0] == _FRAMES:
            return i
        i += 1


#: Frames one compiled call returns at most (a longer read takes another call).
SPANS = 64
N_COUNTERS = len(COUNTERS)


@njit(cache=True)
def spans_of(state: np.ndarray) -> np.ndarray:
    """The [start, stop) pairs of the frames of the last scan: a view int64[SPANS, 2] of ``state``."""
    return state[N_COUNTERS:].reshape((SPANS, 2))


@njit(cache=True)
def scan(buf, i: int, tables: np.ndarray, state: np.ndarray):
    """Frames in ``buf`` (bytes, bytearray or uint8 array), scanned from ``i`` (a start or the end
    of a frame); ``tables``: :func:`dialect_tables` stacked. Returns (k, keep) with the frames'
    [start, stop) in ``state``'s spans (:func:`spans_of`) [:k], in order; scan again from
    ``keep`` if ``k`` = SPANS, else the bytes from ``keep`` on are kept for the next read. The
    counters (``state[:len(COUNTERS)]``) are incremented: each start byte outside the frames
    returned is counted once, under one drop kind, when it is judged (the one kept for the next
    read is not judged yet). ``state`` is the parser's, written in place as the cores' step
    kernels write theirs, and one array with the tables in another: no array is made or
    returned per read and the call takes four arguments (measured: each array made or passed
    costs a read about 0.1-0.3 µs, a frame's whole scan and CRC about as much)."""
    n = len(buf)
    crc_extra, longest = tables[0], tables[1]
    counts, spans = state[:N_COUNTERS], spans_of(state)
    k = 0
    after = -1      # start of the first complete frame after the incomplete head, once searched
    while k < spans.shape[0]:
        s = _next_start(buf, i, n)
        counts[_GARBAGE] += s - i
        if s >= n:
            return k, n
        status, total = _candidate(buf, s, n, crc_extra, longest)
        if status == _INCOMPLETE:
            if after <= s:
                after = _frame_in(buf, s + 1, n, n, crc_extra, longest)
            if after < 0:
                return k, s                  # wait for the rest of the head candidate
            status = _TRUNCATED              # the candidates up to ``after`` are judged in turn
        if status == _FRAMES and buf[s] == STX_V2 and buf[s + 2] & IFLAG_SIGNED:
            # the CRC does not cover the signature: a signed frame cut inside its block takes the
            # next frame's first bytes for it; a complete frame starting in the block says so
            end = s + total
            if _frame_in(buf, end - SIGNATURE_LEN, end, n, crc_extra, longest) >= 0:
                status = _TRUNCATED
        if status == _FRAMES:
            spans[k, 0] = s
            spans[k, 1] = s + total
            k += 1
            counts[_FRAMES] += 1
            if buf[s] == STX_V1:
                counts[_V1] += 1
            elif buf[s + 2] & IFLAG_SIGNED:
                counts[_SIGNED] += 1
            i = s + total
        else:
            counts[status] += 1
            counts[_GARBAGE] += 1
            i = s + 1
    return k, i


class StreamParser:
    """Whole MAVLink frames out of a byte stream (one per link direction; never raises)."""

    def __init__(self) -> None:
        self._buf = bytearray()         # the bytes held from earlier reads (< FRAME_MAX)
        self._state = np.zeros(N_COUNTERS + 2 * SPANS, np.int64)   # counters, then the spans
        self._spans = self._state[N_COUNTERS:].reshape(SPANS, 2)

    def feed(self, data: bytes) -> list[bytes]:
        """Every complete, CRC-valid frame completed by ``data``, oldest first, exactly as on the wire."""
        held = self._buf
        if held:
            held += data
            data = held
        elif not data:
            return []
        frames: list[bytes] = []
        n, i = len(data), 0
        while True:
            k, keep = scan(data, i, _TABLES, self._state)
            if k == 1 and self._spans[0, 1] - self._spans[0, 0] == n:
                frames.append(bytes(data))      # a read of one whole frame: no slicing (bytes: no copy)
            else:
                frames += [bytes(data[a:b]) for a, b in self._spans[:k].tolist()]
            if k < SPANS:
                break
            i = keep
        if data is held:
            del held[:keep]
        elif keep < n:
            held += data[keep:]
        return frames

    @property
    def buffered(self) -> int:
        """Bytes held for the next read (an incomplete candidate; < FRAME_MAX) [bytes]."""
        return len(self._buf)

    def counters(self) -> dict[str, int]:
        """Counts since construction, by name (:data:`COUNTERS`; see the module docstring)."""
        return dict(zip(COUNTERS, self._state[:N_COUNTERS].tolist(), strict=True))


__all__ = ["StreamParser", "COUNTERS", "FRAME_MAX", "dialect_tables", "scan"]
