"""MAVLink FTP: every request is NAKed (MAVProxy then falls back to the parameter protocol at once)."""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mav

from autopilot.ground_station.events import Rx

FTP_NAK = 129
FTP_ERR_FAIL, FTP_ERR_UNKNOWN_COMMAND, FTP_ERR_FILE_NOT_FOUND = 1, 7, 10
FTP_FILE_OPCODES = (4, 6, 7, 15)   # OpenFileRO, CreateFile, WriteFile, BurstReadFile: "file not found"


def on_file_transfer_protocol(rx: Rx, m):
    """NAK ``m`` (FILE_TRANSFER_PROTOCOL): same session, seq + 1, the request's opcode, the error."""
    req = bytes(m.payload)
    seq = (int.from_bytes(req[0:2], "little") + 1) & 0xFFFF
    session, opcode = req[2], req[3]
    payload = bytearray(251)
    payload[0:2] = seq.to_bytes(2, "little")
    payload[2], payload[3], payload[4], payload[5] = session, FTP_NAK, 1, opcode
    payload[12] = FTP_ERR_FILE_NOT_FOUND if opcode in FTP_FILE_OPCODES else FTP_ERR_UNKNOWN_COMMAND
    rx.reply(mav.MAVLink_file_transfer_protocol_message(0, rx.src[0], rx.src[1], list(payload)))
