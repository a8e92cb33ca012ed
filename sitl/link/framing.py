"""MAVLink framing: start bytes, header lengths and the signed flag, from pymavlink.

The one place this project takes framing constants from (the HIL codec, the serial stream
parser, the ground-station filter, signing, the tlog writer)::

    v2  0xFD len incompat compat seq sys comp msgid[3] payload[len] crc[2] (signature[13] if
        incompat & IFLAG_SIGNED)
    v1  0xFE len seq sys comp msgid payload[len] crc[2]

pymavlink exports each of them (``PROTOCOL_MARKER_V2``, ``MAVLINK_IFLAG_SIGNED``, ...); they
are bound here to plain module-level ints, which the compiled codec and parser (numba) read
as compile-time constants. The dialect is pymavlink's v20 ``common``, the codec's. The
X.25 checksum (CRC-16/MCRF4XX) is here too, compiled, for the codec, the stream parser and
the ground-station filter.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from pymavlink.dialects.v20 import common as DIALECT

STX_V1 = DIALECT.PROTOCOL_MARKER_V1            # 0xFE
STX_V2 = DIALECT.PROTOCOL_MARKER_V2            # 0xFD
IFLAG_SIGNED = DIALECT.MAVLINK_IFLAG_SIGNED    # incompat_flags bit 0
HEADER_V1 = DIALECT.HEADER_LEN_V1              # bytes before the payload, start byte included: 6
HEADER_V2 = DIALECT.HEADER_LEN_V2              # 10
SIGNATURE_LEN = DIALECT.MAVLINK_SIGNATURE_BLOCK_LEN   # link id, 6-byte timestamp, 6-byte signature: 13
CRC_LEN = 2                                    # X.25 checksum [bytes] (pymavlink has no constant for it)
MIN_FRAME_V1 = HEADER_V1 + CRC_LEN             # a MAVLink 1 frame with an empty payload: 8 bytes
MIN_FRAME_V2 = HEADER_V2 + CRC_LEN             # 12 (MAVLink 2 keeps at least one payload byte)
#: Longest frame on the wire [bytes]: MAVLink 2, 255-byte payload, signed.
FRAME_MAX = HEADER_V2 + 255 + CRC_LEN + SIGNATURE_LEN
assert (STX_V1, STX_V2, IFLAG_SIGNED, HEADER_V1, HEADER_V2, SIGNATURE_LEN, FRAME_MAX) == (
    0xFE, 0xFD, 0x01, 6, 10, 13, 280)


def frame_length(buf: bytes | memoryview, i: int = 0) -> int:
    """Length of the MAVLink frame starting at ``buf[i]`` [bytes], or 0 when there is none
    (not a start byte, or the frame is cut short)."""
    n = len(buf) - i
    if n < 2:
        return 0
    stx = buf[i]
    if stx == STX_V2:
        if n < 3:
            return 0
        length = HEADER_V2 + buf[i + 1] + CRC_LEN + (SIGNATURE_LEN if buf[i + 2] & IFLAG_SIGNED else 0)
    elif stx == STX_V1:
        length = HEADER_V1 + buf[i + 1] + CRC_LEN
    else:
        return 0
    return length if length <= n else 0


def msgid_of(data: bytes) -> int | None:
    """The message id of the MAVLink frame at the start of ``data``, or None (no whole header)."""
    if len(data) >= HEADER_V2 and data[0] == STX_V2:
        return data[7] | data[8] << 8 | data[9] << 16
    if len(data) >= HEADER_V1 and data[0] == STX_V1:
        return data[5]
    return None


@njit(cache=True)
def x25(buf: np.ndarray, start: int, stop: int, extra: int) -> int:
    """MAVLink's X.25 CRC of ``buf[start:stop]`` followed by the byte ``extra``."""
    crc = 0xFFFF
    for i in range(start, stop + 1):
        b = buf[i] if i < stop else extra
        tmp = (b ^ crc) & 0xFF
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


def x25_crc(data: bytes) -> int:
    """CRC-16/MCRF4XX (MAVLink's X.25) of ``data`` (:func:`x25`)."""
    if not data:
        return 0xFFFF
    return x25(np.frombuffer(data, np.uint8), 0, len(data) - 1, data[-1])


__all__ = ["DIALECT", "STX_V1", "STX_V2", "IFLAG_SIGNED", "HEADER_V1", "HEADER_V2", "SIGNATURE_LEN",
           "CRC_LEN", "MIN_FRAME_V1", "MIN_FRAME_V2", "FRAME_MAX", "frame_length", "msgid_of",
           "x25", "x25_crc"]
