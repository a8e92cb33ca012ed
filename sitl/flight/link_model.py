"""The relay's link model, sans-IO: drops, delays, jitters, duplicates and reorders datagrams, and
models a serial line (baud rate, FIFO serialisation, transmit buffer, USB frames), seeded.

Each direction has its own :class:`LinkFaults` and its own
random stream (``numpy`` Generators spawned from one seed), and every datagram consumes the
same four draws whatever happens to it, so a seed reproduces the same fault pattern for the
same traffic (the relay shells: :mod:`sitl.flight.relay`; in memory:
:mod:`sitl.flight.memory_link`).

What one direction does to a datagram arriving at ``now`` (:meth:`RelayCore.plan`):

* **loss**: dropped with probability ``drop``;
* **jitter**: an extra delay drawn on [0, ``jitter_s``): uniform (mean J/2) or a truncated
  exponential of scale J/4 (mean J (1/4 − e⁻⁴/(1 − e⁻⁴)) = 0.2313 J; most datagrams are
  barely delayed, a few by up to J, like a scheduler's or a USB host's latency);
* **UDP network** (``baud`` 0, no USB framing): released at now + jitter + ``delay_s``. Each
  datagram's jitter is independent, so jitter larger than the gap between datagrams
  reorders them, as a network with several paths may; ``in_order`` forbids that (a datagram
  never leaves before one that arrived earlier: a single queue). ``reorder`` holds a
  datagram back a further ``reorder_s``, ``duplicate`` sends a second copy;
* **serial line** (``baud`` > 0 and/or ``usb_frame_s`` > 0): never reorders or duplicates.
  The frame is written at now + jitter (in order), waits for the frames queued before it
  and occupies the line for bytes × 10 / baud (8N1: 10 bits a byte; full duplex, one line
  per direction), so throughput limits show as queueing delay; a frame that does not fit
  in the transmit buffer (``tx_buffer_bytes`` still unsent, default 4096 as Linux's serial
  core) is lost and counted ``overflowed``. With ``usb_frame_s`` (USB CDC: 1 ms full-speed
  frames) its last byte is delivered at the next frame boundary (multiples of usb_frame_s
  on the relay's clock; without a baud rate, USB alone: no line time). Then ``delay_s``.

Every datagram is forwarded whatever it holds (HIL frames, TIMESYNC, heartbeats), so a
TIMESYNC round trip measured across the relay includes the delay it adds.

:class:`RelayCore` decides (sans-IO: ``plan(direction, now, nbytes)`` → release times).
"""

from __future__ import annotations

import enum
import math
from collections import Counter
from dataclasses import asdict, dataclass

import numpy as np

from sitl.link.framing import FRAME_MAX as FRAME_MAX_BYTES  # a smaller transmit buffer never sends one

UP, DOWN = "up", "down"          # client → target, target → client
DIRECTIONS = (UP, DOWN)
_BLOCK = 1024                    # random rows drawn at a time (4 uniforms per datagram)


class Jitter(str, enum.Enum):
    """Distribution of the extra delay per datagram on [0, jitter_s)."""

    UNIFORM = "uniform"        # mean J/2
    EXPONENTIAL = "exp"        # truncated exponential, scale J/4: mean 0.2313 J


#: Mean of the truncated exponential jitter over its bound J [-]: 1/4 − e⁻⁴ / (1 − e⁻⁴).
EXP_JITTER_MEAN = 0.25 - math.exp(-4.0) / (1.0 - math.exp(-4.0))
#: Bits on the line per byte: 8N1 (start bit, 8 data bits, stop bit).
BITS_PER_BYTE = 10
#: Default transmit buffer [bytes]: Linux's serial core (UART_XMIT_SIZE, one 4 KiB page).
TX_BUFFER_BYTES = 4096


@dataclass(frozen=True)
class LinkFaults:
    """What the relay does to the datagrams of one direction (see the module docstring).

    drop: probability a datagram is lost [-]; delay_s: added fixed delay [s]; jitter_s: bound
    of the extra delay per datagram [s], drawn from ``jitter_dist``; in_order: jitter never
    reorders (always so on a serial line); duplicate: probability it is sent twice (the copy
    ``duplicate_gap_s`` later) [-]; reorder: probability it is held back a further
    ``reorder_s`` so that later datagrams overtake it [-]; baud: serial line rate [bit/s]
    (0: none); usb_frame_s: USB frame period the line delivers on [s] (0: none);
    tx_buffer_bytes: serial transmit buffer [bytes].
    """

    drop: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    duplicate: float = 0.0
    duplicate_gap_s: float = 0.0
    reorder: float = 0.0
    reorder_s: float = 0.002
    jitter_dist: Jitter = Jitter.UNIFORM
    in_order: bool = False
    baud: float = 0.0
    usb_frame_s: float = 0.0
    tx_buffer_bytes: int = TX_BUFFER_BYTES

    def __post_init__(self) -> None:
        for name in ("drop", "duplicate", "reorder"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"{name} must be a probability in [0, 1], got {v!r}")
        for name in ("delay_s", "jitter_s", "duplicate_gap_s", "reorder_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 10.0):
                raise ValueError(f"{name} must be in [0, 10] s, got {v!r}")
        object.__setattr__(self, "jitter_dist", Jitter(self.jitter_dist))   # ValueError if unknown
        if not (math.isfinite(self.baud) and 0.0 <= self.baud <= 1e9):
            raise ValueError(f"baud must be in [0, 1e9] bit/s (0: no serial line), got {self.baud!r}")
        if not (math.isfinite(self.usb_frame_s) and 0.0 <= self.usb_frame_s <= 1.0):
            raise ValueError(f"usb_frame_s must be in [0, 1] s, got {self.usb_frame_s!r}")
        if int(self.tx_buffer_bytes) != self.tx_buffer_bytes or self.tx_buffer_bytes < FRAME_MAX_BYTES:
            raise ValueError(f"tx_buffer_bytes must be a whole number >= {FRAME_MAX_BYTES} (one MAVLink 2 "
                             f"frame), got {self.tx_buffer_bytes!r}")
        if self.serial and (self.reorder or self.duplicate):
            raise ValueError("a serial line neither reorders nor duplicates: reorder and duplicate must be 0 "
                             "with baud or usb_frame_s")
        if self.in_order and self.reorder:
            raise ValueError("in_order forbids reorder > 0")

    @property
    def serial(self) -> bool:
        """A serial line (or USB) is modelled: FIFO, no reordering."""
        return self.baud > 0.0 or self.usb_frame_s > 0.0

    @property
    def clean(self) -> bool:
        return self == LinkFaults()

    def jitter(self, u: float) -> float:
        """Extra delay [s] for a uniform draw ``u`` in [0, 1): on [0, jitter_s) (inverse CDF)."""
        j = self.jitter_s
        if j == 0.0:
            return 0.0
        if self.jitter_dist is Jitter.UNIFORM:
            return j * u
        scale = j / 4.0
        return -scale * math.log1p(-u * -math.expm1(-j / scale))


class RelayCore:
    """Per-datagram fault decisions, no I/O: release times for a datagram arriving at ``now``."""

    def __init__(self, up: LinkFaults, down: LinkFaults | None = None, seed: int = 0) -> None:
        self.faults = {UP: up, DOWN: up if down is None else down}
        self.seed = seed
        gens = np.random.SeedSequence(seed).spawn(len(DIRECTIONS))
        self._rng = {d: np.random.default_rng(g) for d, g in zip(DIRECTIONS, gens, strict=True)}
        self._draws = {d: np.empty((0, 4)) for d in DIRECTIONS}
        self._next = dict.fromkeys(DIRECTIONS, 0)
        self.counts = {d: Counter() for d in DIRECTIONS}
        self._last_release = dict.fromkeys(DIRECTIONS, -math.inf)   # in_order: latest release [s]
        self._last_write = dict.fromkeys(DIRECTIONS, -math.inf)     # serial: latest write [s]
        self._line_free = dict.fromkeys(DIRECTIONS, -math.inf)      # serial: line idle from [s]
        self._busy_s = dict.fromkeys(DIRECTIONS, 0.0)               # serial: line time used [s]
        self._max_wait_s = dict.fromkeys(DIRECTIONS, 0.0)           # serial: longest queueing [s]
        self._added_sum = dict.fromkeys(DIRECTIONS, 0.0)            # release − arrival [s]
        self._added_max = dict.fromkeys(DIRECTIONS, 0.0)

    def _draw(self, direction: str) -> np.ndarray:
        i = self._next[direction]
        if i >= len(self._draws[direction]):
            self._draws[direction] = self._rng[direction].random((_BLOCK, 4))
            i = 0
        self._next[direction] = i + 1
        return self._draws[direction][i]

    def plan(self, direction: str, now: float, nbytes: int = 0) -> list[float]:
        """Release times [same clock as ``now``] of one datagram of ``nbytes`` bytes (what the
        serial line carries; unused without one); empty when it is dropped or overflows."""
        f = self.faults[direction]
        c = self.counts[direction]
        u_drop, u_jit, u_dup, u_re = self._draw(direction)
        c["received"] += 1
        if u_drop < f.drop:
            c["dropped"] += 1
            return []
        if f.serial:
            t = self._through_line(direction, f, now + f.jitter(u_jit), nbytes)
            if t is None:
                c["overflowed"] += 1
                return []
            times = [t]
        else:
            t = now + f.jitter(u_jit) + f.delay_s
            if u_re < f.reorder:
                c["reordered"] += 1
                t += f.reorder_s
            if f.in_order:
                t = max(t, self._last_release[direction])
            times = [t]
            if u_dup < f.duplicate:
                c["duplicated"] += 1
                times.append(t + f.duplicate_gap_s)
            self._last_release[direction] = max(self._last_release[direction], times[-1])
        c["forwarded"] += len(times)
        added = times[0] - now
        self._added_sum[direction] += added
        self._added_max[direction] = max(self._added_max[direction], added)
        return times

    def _through_line(self, direction: str, f: LinkFaults, t_write: float, nbytes: int) -> float | None:
        """Serial line: release time of a frame written at ``t_write`` (in order), or None
        when the transmit buffer cannot take it."""
        t_write = max(t_write, self._last_write[direction])
        self._last_write[direction] = t_write
        end = t_write
        if f.baud > 0.0:
            free = self._line_free[direction]
            unsent = max(free - t_write, 0.0) * f.baud / BITS_PER_BYTE       # bytes still queued
            if unsent + nbytes > f.tx_buffer_bytes + 1e-9:
                return None
            start = max(t_write, free)
            line_s = nbytes * BITS_PER_BYTE / f.baud
            end = start + line_s
            self._line_free[direction] = end
            self._busy_s[direction] += line_s
            self._max_wait_s[direction] = max(self._max_wait_s[direction], start - t_write)
        if f.usb_frame_s > 0.0:                  # the next frame boundary (within 1 ns: float)
            q = f.usb_frame_s
            end = math.ceil(end / q - 1e-9 / q) * q
        return end + f.delay_s

    def report(self) -> dict:
        forwarded = {d: self.counts[d]["forwarded"] - self.counts[d]["duplicated"] for d in DIRECTIONS}
        return {"seed": self.seed,
                "faults": {d: asdict(f) for d, f in self.faults.items()},
                "counts": {d: dict(c) for d, c in self.counts.items()},
                "added_delay_ms": {d: {"mean": self._added_sum[d] / forwarded[d] * 1e3 if forwarded[d]
                                       else float("nan"), "max": self._added_max[d] * 1e3}
                                   for d in DIRECTIONS},
                "line": {d: {"busy_s": self._busy_s[d], "max_wait_ms": self._max_wait_s[d] * 1e3}
                         for d in DIRECTIONS if self.faults[d].baud > 0.0}}
