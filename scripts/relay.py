"""Fault-injecting UDP relay: drops, delays, jitters, duplicates and reorders datagrams, and
models a serial line (baud rate, FIFO serialisation, transmit buffer, USB frames), seeded.

    client (e.g. the simulator, udpout) ──► LISTEN ══ relay ══ upstream socket ──► TARGET (autopilot, udpin)
                                        ◄──                                   ◄──

The relay binds ``listen``, learns the client's address from what arrives there (the latest
sender), forwards it to ``target`` from its own upstream socket, and forwards what comes back
on that socket to the client. Each direction has its own :class:`LinkFaults` and its own
random stream (``numpy`` Generators spawned from one seed), and every datagram consumes the
same four draws whatever happens to it, so a seed reproduces the same fault pattern for the
same traffic.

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

:class:`RelayCore` decides (sans-IO: ``plan(direction, now, nbytes)`` → release times); the
shell (:class:`Relay`) owns the sockets and the release timer, and measures and reports the
delay it actually added.

    saucer-sitl relay --listen 127.0.0.1:14561 --target 127.0.0.1:14560 --drop 0.05 --delay-ms 5 --seed 1
    saucer-sitl relay --listen 127.0.0.1:14561 --target 127.0.0.1:14560 --baud 921600 --usb-frame-ms 1
"""

from __future__ import annotations

import argparse
import enum
import heapq
import json
import math
import os
import select
import signal
import socket
import sys
import threading
import time
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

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
#: Largest MAVLink 2 frame [bytes] (a smaller transmit buffer could never send one).
FRAME_MAX_BYTES = 280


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


def parse_hostport(spec: str) -> tuple[str, int]:
    """``HOST:PORT`` (also ``udpin:HOST:PORT`` / ``udpout:HOST:PORT``) → (host, port)."""
    parts = spec.split(":")
    if len(parts) == 3 and parts[0] in ("udp", "udpin", "udpout"):
        parts = parts[1:]
    if len(parts) != 2 or not parts[0]:
        raise ValueError(f"address {spec!r}: expected HOST:PORT")
    try:
        port = int(parts[1])
    except ValueError:
        raise ValueError(f"address {spec!r}: port is not a number") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"address {spec!r}: port out of range")
    return parts[0], port


class Relay:
    """The I/O shell around :class:`RelayCore`: two sockets, two receiver threads, one release
    thread.

    Threads rather than asyncio, for a measured reason: the event loop's timers have 1 ms
    resolution (uvloop; the selector loop rounds its timeout up to whole ms), so at 4x speed a
    delayed datagram could only leave on a 4-control-period grid and replies would arrive in
    bursts. A ``threading.Condition`` wait releases to ~0.1 ms. Undelayed datagrams are sent
    from the receiver thread at once.
    """

    def __init__(self, core: RelayCore, listen: tuple[str, int], target: tuple[str, int],
                 upstream_port: int = 0) -> None:
        """``upstream_port``: the port the upstream socket binds (0: ephemeral); a launcher that
        chose it tells the target to accept datagrams from it only (HIL peer binding)."""
        self.upstream_port = upstream_port
        self.core = core
        self.listen = listen
        self.target = target
        self.client = None
        self.send_errors = 0
        self.delay_sum = dict.fromkeys(DIRECTIONS, 0.0)
        self.delay_max = dict.fromkeys(DIRECTIONS, 0.0)
        self.sent = dict.fromkeys(DIRECTIONS, 0)
        self._heap: list = []
        self._seq = 0
        self._cv = threading.Condition()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._lsock = self._usock = None

    @property
    def port(self) -> int:
        """The bound listen port (useful with port 0)."""
        return self._lsock.getsockname()[1]

    def start(self) -> None:
        self._lsock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._lsock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self._lsock.bind(self.listen)
        self._usock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._usock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self._usock.bind((self.listen[0], self.upstream_port))
        for sock in (self._lsock, self._usock):
            sock.settimeout(0.2)         # receiver threads look at the stop flag this often
        self._threads = [threading.Thread(target=self._receive, args=(self._lsock, UP), daemon=True),
                         threading.Thread(target=self._receive, args=(self._usock, DOWN), daemon=True),
                         threading.Thread(target=self._release, daemon=True)]
        for t in self._threads:
            t.start()

    def close(self) -> None:
        self._stop.set()
        with self._cv:
            self._cv.notify()
        for t in self._threads:
            t.join(timeout=2.0)
        for sock in (self._lsock, self._usock):
            if sock is not None:
                sock.close()

    def _receive(self, sock: socket.socket, direction: str) -> None:
        while not self._stop.is_set():
            try:
                data, addr = sock.recvfrom(65536)
            except TimeoutError:
                continue
            except OSError:              # ICMP unreachable from an earlier send, or closed
                if self._stop.is_set():
                    return
                continue
            self.on_datagram(direction, data, addr)

    def on_datagram(self, direction: str, data: bytes, addr) -> None:
        if direction == UP:
            self.client = addr
        elif self.client is None:
            return                       # nobody to hand it to yet
        now = time.perf_counter()
        with self._cv:
            times = self.core.plan(direction, now, len(data))
            later = [t for t in times if t > now]
            for t in later:
                heapq.heappush(self._heap, (t, self._seq, direction, data, now))
                self._seq += 1
            if later:
                self._cv.notify()
        for _ in range(len(times) - len(later)):
            self._send(direction, data, now)

    def _release(self) -> None:
        while not self._stop.is_set():
            with self._cv:
                while not self._heap and not self._stop.is_set():
                    self._cv.wait(0.2)
                if self._stop.is_set():
                    return
                wait = self._heap[0][0] - time.perf_counter()
                if wait > 0:
                    self._cv.wait(wait)  # a new, earlier datagram may wake us first
                    continue
                _, _, direction, data, arrived = heapq.heappop(self._heap)
            self._send(direction, data, arrived)

    def _send(self, direction: str, data: bytes, arrived: float) -> None:
        try:
            if direction == UP:
                self._usock.sendto(data, self.target)
            else:
                self._lsock.sendto(data, self.client)
        except OSError:
            self.send_errors += 1
            return
        self._delivered(direction, arrived)

    def _delivered(self, direction: str, arrived: float) -> None:
        """Count one datagram (or chunk) sent and the delay it was held [s]."""
        d = time.perf_counter() - arrived
        self.sent[direction] += 1
        self.delay_sum[direction] += d
        if d > self.delay_max[direction]:
            self.delay_max[direction] = d

    def report(self) -> dict:
        r = self.core.report()
        r["listen"] = f"{self.listen[0]}:{self.listen[1]}"
        r["target"] = f"{self.target[0]}:{self.target[1]}"
        r["send_errors"] = self.send_errors
        r["measured_delay_ms"] = {
            d: {"mean": self.delay_sum[d] / self.sent[d] * 1e3 if self.sent[d] else float("nan"),
                "max": self.delay_max[d] * 1e3} for d in DIRECTIONS}
        return r


class PtyRelay(Relay):
    """The relay between two pseudo-terminal pairs: a serial cable you can try before buying it.

        simulator ── /dev/pts/A (slave) ══ master A ── relay ── master B ══ /dev/pts/B (slave) ── autopilot

    Each process opens its slave as a serial device (:mod:`sitl.serial_link`); the relay reads
    the byte stream from one master and writes it to the other through :class:`RelayCore`'s
    serial-line model (``baud``: bytes × 10 / baud on the line, FIFO; ``usb_frame_s``;
    transmit buffer), so the wire time, the throughput limit and the queueing are what a cable
    at that baud rate gives. A read is whatever bytes the writer has put in so far (usually
    one frame); the model times each byte, so the cut points do not matter. The slaves are
    put in raw mode at once (a pty echoes by default), and held open for the relay's life so
    a process that closes its end and reopens it finds the line still there.
    """

    def __init__(self, core: RelayCore, masters: tuple[int, int], names: tuple[str, str] = ("A", "B")) -> None:
        super().__init__(core, ("pty", 0), ("pty", 0))
        self.masters = masters
        self.names = names
        self.client = names[0]
        for fd in masters:
            os.set_blocking(fd, False)
        self.overflowed_bytes = dict.fromkeys(DIRECTIONS, 0)

    @property
    def port(self) -> int:
        return 0

    def start(self) -> None:
        self._threads = [threading.Thread(target=self._run, daemon=True)]
        self._threads[0].start()

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)

    def _run(self) -> None:
        """One thread: ``select`` on both masters with the next release as its timeout (no
        hand-offs between threads: under load each one was a wake-up that could wait)."""
        fds = {self.masters[0]: UP, self.masters[1]: DOWN}
        heap = self._heap
        while not self._stop.is_set():
            now = time.perf_counter()
            while heap and heap[0][0] <= now:
                _, _, direction, data, arrived = heapq.heappop(heap)
                self._send(direction, data, arrived)
            timeout = min(0.2, heap[0][0] - now) if heap else 0.2
            try:
                ready, _, _ = select.select(list(fds), [], [], max(0.0, timeout))
            except InterruptedError:
                continue
            for fd in ready:
                try:
                    data = os.read(fd, 4096)
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError:    # EIO: no process has the slave open (held open: not expected)
                    time.sleep(0.001)
                    continue
                if not data:
                    continue
                direction = fds[fd]
                now = time.perf_counter()
                for t in self.core.plan(direction, now, len(data)):
                    if t > now:
                        heapq.heappush(heap, (t, self._seq, direction, data, now))
                        self._seq += 1
                    else:
                        self._send(direction, data, now)

    def _send(self, direction: str, data: bytes, arrived: float) -> None:
        fd = self.masters[1] if direction == UP else self.masters[0]
        try:
            n = os.write(fd, data)
        except (BlockingIOError, OSError):   # the reader's input queue is full: bytes lost
            n = 0
        if n < len(data):
            self.send_errors += 1
            self.overflowed_bytes[direction] += len(data) - n
            if n == 0:
                return
        self._delivered(direction, arrived)

    def report(self) -> dict:
        r = super().report()
        r["listen"], r["target"] = self.names
        r["overflowed_bytes"] = self.overflowed_bytes
        return r


def open_pty_pair() -> tuple[int, int, str]:
    """One pseudo-terminal: (master fd, slave fd, slave path), the slave raw (no echo, no line
    editing: a pty starts as a terminal and would echo frames back)."""
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    return master, slave, os.ttyname(slave)


def run_pty_relay(up: LinkFaults, down: LinkFaults | None = None, seed: int = 0,
                  report_path: str | None = None, duration_s: float | None = None,
                  masters: tuple[int, int] | None = None) -> dict:
    """Relay between two ptys until SIGTERM/SIGINT (or ``duration_s``). ``masters``: inherited
    master fds (the launcher made the pairs and holds the slaves); without, make two pairs and
    print their slave paths."""
    slaves = ()
    if masters is None:
        (ma, sa, pa), (mb, sb, pb) = open_pty_pair(), open_pty_pair()
        masters, slaves, names = (ma, mb), (sa, sb), (pa, pb)
        print(f"relay: serial ends {pa} (simulator) and {pb} (autopilot)", file=sys.stderr, flush=True)
    else:
        names = ("pty A", "pty B")
    relay = PtyRelay(RelayCore(up, down, seed), masters, names)
    stop = _stop_on_signals()
    relay.start()
    print(f"relay: {names[0]} <-> {names[1]}, seed {seed}, up {relay.core.faults[UP]}, "
          f"down {relay.core.faults[DOWN]}", file=sys.stderr, flush=True)
    rep = _serve(relay, stop, duration_s, report_path)
    for fd in (*masters, *slaves):
        os.close(fd)
    return rep


def _stop_on_signals() -> threading.Event:
    """An event SIGTERM and SIGINT set (the relay's main thread waits on it)."""
    stop = threading.Event()
    for sig_ in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig_, lambda *_: stop.set())
    return stop


def _serve(relay: Relay, stop: threading.Event, duration_s: float | None, report_path: str | None) -> dict:
    """Relay until ``stop`` (or ``duration_s``), close, then write and return the report."""
    end = math.inf if duration_s is None else time.monotonic() + duration_s
    while not stop.wait(0.2) and time.monotonic() < end:
        pass
    relay.close()
    rep = relay.report()
    if report_path:
        Path(report_path).parent.mkdir(parents=True, exist_ok=True)
        Path(report_path).write_text(json.dumps(rep, indent=2) + "\n")
    c = rep["counts"]
    print(f"relay: up {c[UP]}, down {c[DOWN]}", file=sys.stderr, flush=True)
    return rep


def run_relay(listen: tuple[str, int], target: tuple[str, int], up: LinkFaults,
              down: LinkFaults | None = None, seed: int = 0, report_path: str | None = None,
              duration_s: float | None = None, allow_remote: bool = False, upstream_port: int = 0) -> dict:
    """Relay until SIGTERM/SIGINT (or ``duration_s``); returns (and writes) the report.

    Both sockets bind the listen host, so it and the target must be on loopback unless
    ``allow_remote`` (:mod:`sitl.endpoints`; EndpointError otherwise)."""
    from sitl import endpoints

    endpoints.check_exposure("relay --listen", listen[0], allow_remote)
    endpoints.check_exposure("relay --target", target[0], allow_remote,
                             " (the upstream socket binds the listen host, which must reach it)")
    relay = Relay(RelayCore(up, down, seed), listen, target, upstream_port)
    stop = _stop_on_signals()
    relay.start()
    print(f"relay: {listen[0]}:{relay.port} ({endpoints.exposure(listen[0])}) <-> {target[0]}:{target[1]}, "
          f"seed {seed}, up {relay.core.faults[UP]}, down {relay.core.faults[DOWN]}", file=sys.stderr, flush=True)
    if line := endpoints.warning("relay", f"--listen {listen[0]}:{relay.port}", listen[0]):
        print(line, file=sys.stderr, flush=True)
    return _serve(relay, stop, duration_s, report_path)


# ---------------------------------------------------------------- command line

def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--listen", metavar="HOST:PORT", help="where the client (simulator) sends")
    p.add_argument("--target", metavar="HOST:PORT", help="where to forward (autopilot)")
    p.add_argument("--upstream-port", type=int, default=0, metavar="PORT",
                   help="the port datagrams to the target are sent from (default: an ephemeral one)")
    p.add_argument("--pty", action="store_true",
                   help="relay between two pseudo-terminals instead (a serial line: give --baud); "
                        "prints their paths for sim --hil and autopilot --hil")
    p.add_argument("--pty-fds", metavar="A,B", help=argparse.SUPPRESS)   # the launcher's inherited masters
    p.add_argument("--drop", type=float, default=0.0, help="loss probability per datagram, each direction")
    p.add_argument("--delay-ms", type=float, default=0.0, help="added delay per direction [ms]")
    p.add_argument("--jitter-ms", type=float, default=0.0,
                   help="extra delay per datagram on [0, J) [ms], drawn from --jitter-dist")
    p.add_argument("--baud", type=float, default=0.0,
                   help="serial line rate [bit/s]: bytes x 10 / baud per frame, FIFO (0: no serial line)")
    add_link_model_arguments(p)
    p.add_argument("--duplicate", type=float, default=0.0, help="duplicate probability per datagram")
    p.add_argument("--reorder", type=float, default=0.0, help="probability a datagram is held back")
    p.add_argument("--reorder-ms", type=float, default=2.0, help="how long a reordered datagram is held [ms]")
    p.add_argument("--direction", choices=("both", UP, DOWN), default="both",
                   help="which direction gets the faults (up: client to target)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, default=None, help="stop after this long [s] (default: on SIGTERM)")
    p.add_argument("--report", metavar="FILE", help="write the counts here as JSON on exit")
    p.add_argument("--json", action="store_true", help="print the report on stdout on exit")
    p.add_argument("--allow-remote", action="store_true",
                   help="allow addresses off loopback (the relay binds the listen host; see README)")


def add_link_model_arguments(p: argparse.ArgumentParser) -> None:
    """The jitter distribution and serial-line options but ``--baud`` (shared with
    ``saucer-sitl faults``, where the delay, jitter and baud rate are lists)."""
    p.add_argument("--jitter-dist", choices=[j.value for j in Jitter], default=Jitter.UNIFORM.value,
                   help="uniform on [0, J) (mean J/2) or exp: truncated exponential of scale J/4 "
                        "(mean 0.231 J)")
    p.add_argument("--jitter-order", choices=("any", "fifo"), default="any",
                   help="any: jitter may reorder datagrams (a UDP network); fifo: never (a serial line "
                        "always is)")
    p.add_argument("--usb-frame-ms", type=float, default=0.0,
                   help="deliver on USB frame boundaries of this period [ms] (USB CDC: 1); 0: none")
    p.add_argument("--tx-buffer", type=int, default=TX_BUFFER_BYTES,
                   help=f"serial transmit buffer [bytes] (default {TX_BUFFER_BYTES}); a frame that does "
                        "not fit is lost")


def link_model_kwargs(args) -> dict:
    """LinkFaults keywords of :func:`add_link_model_arguments` (baud apart: it may be a list)."""
    return {"jitter_dist": Jitter(args.jitter_dist), "in_order": args.jitter_order == "fifo",
            "usb_frame_s": args.usb_frame_ms * 1e-3, "tx_buffer_bytes": args.tx_buffer}


def faults_from_args(args) -> tuple[LinkFaults, LinkFaults]:
    f = LinkFaults(drop=args.drop, delay_s=args.delay_ms * 1e-3, jitter_s=args.jitter_ms * 1e-3,
                   duplicate=args.duplicate, reorder=args.reorder, reorder_s=args.reorder_ms * 1e-3,
                   baud=args.baud, **link_model_kwargs(args))
    clean = LinkFaults()
    return (f if args.direction in ("both", UP) else clean, f if args.direction in ("both", DOWN) else clean)


def run_cli(args) -> int:
    from scripts.cli import UsageError

    if args.pty or args.pty_fds:
        if args.listen or args.target:
            raise UsageError("--pty relays between two pseudo-terminals: drop --listen and --target")
        try:
            up, down = faults_from_args(args)
            masters = tuple(int(x) for x in args.pty_fds.split(",")) if args.pty_fds else None
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        rep = run_pty_relay(up, down, args.seed, args.report, args.duration, masters)
        if args.json:
            print(json.dumps(rep, sort_keys=True))
        return 0
    if not (args.listen and args.target):
        raise UsageError("relay needs --listen HOST:PORT and --target HOST:PORT (or --pty)")
    try:
        listen, target = parse_hostport(args.listen), parse_hostport(args.target)
        up, down = faults_from_args(args)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    rep = run_relay(listen, target, up, down, args.seed, args.report, args.duration, args.allow_remote,
                    args.upstream_port)
    if args.json:
        print(json.dumps(rep, sort_keys=True))
    return 0
