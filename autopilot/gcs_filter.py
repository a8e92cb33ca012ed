"""What the ground-station link accepts before it parses (sans-IO; no socket, no clock).

A UDP datagram carries whole MAVLink frames, so it is judged whole: :func:`classify` walks
its frames and returns the first reason to refuse it, or None; a refused datagram is
dropped entirely (none of its frames is parsed) and counted once, under that kind.

    too_short      fewer bytes than the smallest frame (8: MAVLink 1, empty payload)
    not_mavlink    no MAVLink 1 (0xFE) or 2 (0xFD) start byte where a frame must begin
    bad_length     a frame cut short, bytes after the last frame, unknown incompat flags,
                   or a payload longer than its message
    unknown_msgid  a message id the dialect (pymavlink ``common``) does not define: its
                   CRC cannot be checked
    bad_crc        checksum wrong (CRC_EXTRA of the message included)
    wrong_source   a frame claiming the autopilot's own sysid/compid (a loop or a spoof)

Accepted: MAVLink 2, signed or not (a signature is the business of the link's signing
setup, not of framing), and MAVLink 1, which ground stations may still speak (counted as
``rx_mavlink1`` per frame by the caller; answers stay MAVLink 2). Values inside frames
(NaN, out of range, wrong target) are judged later, message by message.
"""

from __future__ import annotations

import enum

from pymavlink.dialects.v20 import common as mav

from sitl.link.framing import HEADER_V1, HEADER_V2, IFLAG_SIGNED, MIN_FRAME_V2, SIGNATURE_LEN, STX_V1, STX_V2
from sitl.link.framing import MIN_FRAME_V1 as MIN_FRAME  # the smallest frame: MAVLink 1, empty payload
from sitl.link.hil import x25_crc

#: msgid -> (CRC_EXTRA, longest payload: every field, extensions included) [bytes]
_MSGS: dict[int, tuple[int, int]] = {i: (c.crc_extra, c.unpacker.size) for i, c in mav.mavlink_map.items()}


class GcsDrop(enum.Enum):
    """Why a ground-station datagram was dropped unparsed."""

    TOO_SHORT = "too_short"
    NOT_MAVLINK = "not_mavlink"
    BAD_LENGTH = "bad_length"
    UNKNOWN_MSG = "unknown_msgid"
    BAD_CRC = "bad_crc"
    WRONG_SOURCE = "wrong_source"
    #: parsed, but every frame in it failed the signature check (:mod:`sitl.link.signing`,
    #: counted there per verdict); returned by ``GroundStation.receive_datagram`` only
    SIGNING_REJECTED = "signing_rejected"


def classify(data: bytes, own: tuple[int, int]) -> tuple[GcsDrop | None, int]:
    """(why ``data`` is refused or None, number of MAVLink 1 frames in it); never raises.

    ``own``: the autopilot's (sysid, compid) on this link."""
    n = len(data)
    if n < MIN_FRAME:
        return GcsDrop.TOO_SHORT, 0
    i = v1 = 0
    while i < n:
        stx = data[i]
        if stx == STX_V2:
            if n - i < MIN_FRAME_V2:
                return GcsDrop.BAD_LENGTH, v1
            plen, incompat = data[i + 1], data[i + 2]
            if incompat & ~IFLAG_SIGNED:
                return GcsDrop.BAD_LENGTH, v1
            end = i + MIN_FRAME_V2 + plen + (SIGNATURE_LEN if incompat & IFLAG_SIGNED else 0)
            if end > n:
                return GcsDrop.BAD_LENGTH, v1
            msgid = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
            src, head = (data[i + 5], data[i + 6]), HEADER_V2
        elif stx == STX_V1:
            if n - i < MIN_FRAME:
                return GcsDrop.BAD_LENGTH, v1
            plen = data[i + 1]
            end = i + MIN_FRAME + plen
            if end > n:
                return GcsDrop.BAD_LENGTH, v1
            msgid = data[i + 5]
            src, head = (data[i + 3], data[i + 4]), HEADER_V1
        else:
            return (GcsDrop.NOT_MAVLINK if i == 0 else GcsDrop.BAD_LENGTH), v1   # junk, or bytes after a frame
        info = _MSGS.get(msgid)
        if info is None:
            return GcsDrop.UNKNOWN_MSG, v1
        c = i + head + plen
        if x25_crc(bytes(data[i + 1:c]) + bytes((info[0],))) != (data[c] | data[c + 1] << 8):
            return GcsDrop.BAD_CRC, v1
        if plen > info[1]:
            return GcsDrop.BAD_LENGTH, v1
        if src == own:
            return GcsDrop.WRONG_SOURCE, v1
        if stx == STX_V1:
            v1 += 1
        i = end
    return None, v1


__all__ = ["GcsDrop", "classify", "MIN_FRAME"]
