"""The signed flag's CRC patch: a frame the compiled encoders framed unsigned, marked signed
for :meth:`sitl.link.signing.Signing.sign_frame` (and back), without a CRC pass."""

from __future__ import annotations

import numpy as np
from numba import njit

from sitl.link.framing import IFLAG_SIGNED, MIN_FRAME_V2, SIGNATURE_LEN, STX_V2, x25


@njit(cache=True)
def _signed_flag_crc_deltas() -> np.ndarray:
    """What setting ``incompat_flags`` bit 0 (IFLAG_SIGNED) does to a MAVLink 2 frame's CRC,
    per payload length n (0..255). The X.25 CRC is linear over GF(2): flipping one input bit
    changes the CRC by a value that depends only on how many bytes follow it (here n + 8:
    the rest of the header, the payload and CRC_EXTRA), not on the message or CRC_EXTRA."""
    out = np.zeros(256, np.int64)
    buf = np.zeros(12 + 255, np.uint8)
    for n in range(256):
        buf[2] = 0
        plain = x25(buf, 1, 10 + n, 0)
        buf[2] = IFLAG_SIGNED
        out[n] = plain ^ x25(buf, 1, 10 + n, 0)
    return out


#: The CRC change of the signed flag per payload length (:func:`_signed_flag_crc_deltas`).
SIGNED_FLAG_CRC_DELTA: tuple[int, ...] = tuple(int(d) for d in _signed_flag_crc_deltas())
_SIGNED_BYTE, _UNSIGNED_BYTE = bytes((IFLAG_SIGNED,)), bytes((0,))


def with_signed_flag(frame: bytes) -> bytes:
    """An unsigned MAVLink 2 frame with IFLAG_SIGNED set and its CRC changed to match: ready
    for :meth:`sitl.link.signing.Signing.sign_frame` to append the signature block (the
    compiled encoders frame unsigned; signing is the link's, not the codec's). Unchanged if
    not such a frame.

    Per frame on the hot path of a signed link, so no compiled call (a numba call taking
    bytes costs more than this whole function) and no CRC pass: the CRC is corrected by the
    flag's known delta. A wrong CRC stays wrong (the receiver still refuses it)."""
    if len(frame) < MIN_FRAME_V2 or frame[0] != STX_V2 or frame[2] != 0 or len(frame) != MIN_FRAME_V2 + frame[1]:
        return frame
    crc = (frame[-2] | frame[-1] << 8) ^ SIGNED_FLAG_CRC_DELTA[frame[1]]
    return b"".join((frame[:2], _SIGNED_BYTE, frame[3:-2], crc.to_bytes(2, "little")))


def without_signature(frame: bytes) -> bytes:
    """A signed MAVLink 2 frame (its signature already checked) as the unsigned frame the
    cores parse: block dropped, IFLAG_SIGNED cleared, CRC changed to match (as
    :func:`with_signed_flag`; a wrong CRC stays wrong, and the core refuses it). Unchanged if
    not such a frame."""
    if (len(frame) < MIN_FRAME_V2 + SIGNATURE_LEN or frame[0] != STX_V2 or frame[2] != IFLAG_SIGNED
            or len(frame) != MIN_FRAME_V2 + SIGNATURE_LEN + frame[1]):
        return frame
    crc = (frame[-15] | frame[-14] << 8) ^ SIGNED_FLAG_CRC_DELTA[frame[1]]
    return b"".join((frame[:2], _UNSIGNED_BYTE, frame[3:-15], crc.to_bytes(2, "little")))
