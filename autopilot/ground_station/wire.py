"""MAVLink field helpers shared by the ground-station services (units stay MAVLink's here)."""

from __future__ import annotations

import math
import struct

from pymavlink.dialects.v20 import common as mav

REAL32 = mav.MAV_PARAM_TYPE_REAL32


def f32(v: float) -> float:
    """``v`` rounded to float32 (what a REAL32 parameter carries)."""
    return struct.unpack("<f", struct.pack("<f", v))[0]


def cstr(v) -> str:
    """A char[] field as text (up to its first NUL)."""
    if isinstance(v, bytes):
        v = v.decode("utf-8", "replace")
    return v.split("\x00", 1)[0]


def clamp_i32(v: float) -> int:
    """``v`` rounded into an int32 field (0 if not finite)."""
    if not math.isfinite(v):
        return 0
    return int(min(max(round(v), -2147483647), 2147483647))
