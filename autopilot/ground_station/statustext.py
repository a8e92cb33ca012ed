"""STATUSTEXT: chunking and the rate limit of what the link tells ground stations."""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mav

TEXT_BURST, TEXT_RATE_HZ = 20, 2.0   # WARNING and milder: a burst of this many, then this rate [1/s wall]
CHUNK = 50                           # STATUSTEXT.text is char[50]


class TextLimiter:
    """A token bucket of TEXT_BURST texts refilled at TEXT_RATE_HZ of wall time for WARNING
    and milder (a flood of refused requests is not a flood of texts; what was held back is
    counted and announced once the bucket refills), and the chunk ids of long texts."""

    def __init__(self) -> None:
        self.tokens = float(TEXT_BURST)
        self.t: float | None = None       # wall time of the last refill [s]
        self.suppressed = 0               # held back since the last announcement
        self.chunk_id = 0

    def refill(self, now: float | None) -> None:
        if now is not None:
            if self.t is not None and now > self.t:
                self.tokens = min(float(TEXT_BURST), self.tokens + (now - self.t) * TEXT_RATE_HZ)
            self.t = now

    def messages(self, severity: int, text: str, now: float | None) -> list:
        """The STATUSTEXT message(s) of ``text`` (in CHUNK-character chunks with an id if
        longer), or [] if the rate limit holds it back."""
        if severity >= mav.MAV_SEVERITY_WARNING:
            self.refill(now)
            if self.tokens < 1.0:
                self.suppressed += 1
                return []
            self.tokens -= 1.0
        data = text.encode("utf-8", "replace")
        if len(data) <= CHUNK:
            return [mav.MAVLink_statustext_message(severity, data, 0, 0)]
        self.chunk_id = self.chunk_id % 65535 + 1
        return [mav.MAVLink_statustext_message(severity, data[i:i + CHUNK], self.chunk_id, k)
                for k, i in enumerate(range(0, len(data), CHUNK))]

    def flood_note(self, now: float | None) -> str | None:
        """The announcement of what was held back, once the bucket has a token again."""
        self.refill(now)
        if self.suppressed and self.tokens >= 1.0:
            n, self.suppressed = self.suppressed, 0
            return f"{n} STATUSTEXT suppressed (flood)"
        return None
