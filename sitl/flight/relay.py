"""The fault-injecting relay's I/O shells around :class:`~sitl.flight.link_model.RelayCore`:
UDP (:class:`Relay`) and two pseudo-terminals (:class:`PtyRelay`, a serial line).

    client (e.g. the simulator, udpout) ──► LISTEN ══ relay ══ upstream socket ──► TARGET (autopilot, udpin)
                                        ◄──                                   ◄──

The relay binds ``listen``, learns the client's address from what arrives there (the latest
sender), forwards it to ``target`` from its own upstream socket, and forwards what comes back
on that socket to the client. The core decides what the link does to each datagram
(:mod:`sitl.flight.link_model`); the shell owns the sockets and the release timer, and measures and reports the delay it
actually added.

    saucer-sitl relay --listen 127.0.0.1:14561 --target 127.0.0.1:14560 --drop 0.05 --delay-ms 5 --seed 1
    saucer-sitl relay --listen 127.0.0.1:14561 --target 127.0.0.1:14560 --baud 921600 --usb-frame-ms 1
"""

from __future__ import annotations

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
from pathlib import Path

from sitl.flight.link_model import DIRECTIONS, DOWN, UP, LinkFaults, RelayCore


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

    Each process opens its slave as a serial device (:mod:`sitl.link.serial_link`); the relay reads
    the byte stream from one master and writes it to the other through :class:`RelayCore`'s
    serial-line model (``baud``: bytes × 10 / baud on the line, FIFO; ``usb_frame_s``;
    transmit buffer), so the wire time, the throughput limit and the queueing are what a cable
    at that baud rate gives. A read is whatever bytes the writer has put in so far (usually
    one frame); the model times each byte, so the cut points do not matter. The slaves are
    put in raw mode at once (a pty echoes by default), and held open for the relay's life so
    a process that closes its end and reopens it finds the line still there.
    """

    def __init__(self, core: RelayCore, masters: tuple[int, int], names: tuple[str, str] = ("A", "B"),
                 replug: tuple[float, float, str] | None = None) -> None:
        """``replug`` (at_s, down_s, link[, end]): a USB replug of one end (issue 24), the
        simulator's (master A, the default) or ``end`` "autopilot" (master B, a flight
        controller's USB): ``at_s`` after the autopilot's first byte (its first reply: about
        simulated time in real time) that master is closed and the symlink ``link`` (that end's
        device, a stable name such as /dev/serial/by-id/…) removed; ``down_s`` later a new pty
        pair takes its place and ``link`` points at its slave. Bytes meanwhile are lost, as on a
        cable pulled out."""
        super().__init__(core, ("pty", 0), ("pty", 0))
        self.masters = list(masters)
        self.replug = replug
        self.replugs: list[dict] = []    # what was done, for the report
        self._first_down: float | None = None
        self._spare_slave: int | None = None   # the new pair's slave, held open as the launcher's are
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
            if self.replug is not None and self._first_down is not None:
                self._replug_step(fds, now)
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
                if direction == DOWN and self._first_down is None:
                    self._first_down = now
                for t in self.core.plan(direction, now, len(data)):
                    if t > now:
                        heapq.heappush(heap, (t, self._seq, direction, data, now))
                        self._seq += 1
                    else:
                        self._send(direction, data, now)

    def _replug_step(self, fds: dict, now: float) -> None:
        """Unplug the end's master at ``at_s``, plug a new pair in ``down_s`` later (``replug``)."""
        at_s, down_s, link, *end = self.replug
        i = 1 if end and end[0] == "autopilot" else 0
        t = now - self._first_down
        if not self.replugs and t >= at_s:
            del fds[self.masters[i]]
            os.close(self.masters[i])
            self.masters[i] = -1
            try:
                os.unlink(link)
            except FileNotFoundError:
                pass
            self.replugs.append({"unplugged_s": t})
            print(f"relay: replug: {link} unplugged", file=sys.stderr, flush=True)
        elif len(self.replugs) == 1 and "plugged_s" not in self.replugs[0] and t >= at_s + down_s:
            master, slave, path = open_pty_pair()
            os.set_blocking(master, False)
            self.masters[i], self._spare_slave = master, slave
            fds[master] = DOWN if i else UP
            tmp = f"{link}.new"
            os.symlink(path, tmp)
            os.replace(tmp, link)
            self.replugs[0].update(plugged_s=t, device=path)
            print(f"relay: replug: {link} back ({path})", file=sys.stderr, flush=True)

    def _send(self, direction: str, data: bytes, arrived: float) -> None:
        fd = self.masters[1] if direction == UP else self.masters[0]
        if fd < 0:                 # unplugged: the bytes fall on the floor
            self.overflowed_bytes[direction] += len(data)
            return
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
        if self.replug is not None:
            r["replugs"] = self.replugs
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
                  masters: tuple[int, int] | None = None, replug: tuple[float, float, str] | None = None) -> dict:
    """Relay between two ptys until SIGTERM/SIGINT (or ``duration_s``). ``masters``: inherited
    master fds (the launcher made the pairs and holds the slaves); without, make two pairs and
    print their slave paths. ``replug``: :class:`PtyRelay`'s."""
    slaves = ()
    if masters is None:
        (ma, sa, pa), (mb, sb, pb) = open_pty_pair(), open_pty_pair()
        masters, slaves, names = (ma, mb), (sa, sb), (pa, pb)
        if replug is not None and replug[3:] == ("autopilot",):   # the autopilot's stable name for its end
            os.symlink(pb, replug[2])
            pb = f"{replug[2]} ({pb})"
        elif replug is not None:   # the simulator's stable name for its end (what a USB replug keeps)
            os.symlink(pa, replug[2])
            pa = f"{replug[2]} ({pa})"
        print(f"relay: serial ends {pa} (simulator) and {pb} (autopilot)", file=sys.stderr, flush=True)
    else:
        names = ("pty A", "pty B")
    relay = PtyRelay(RelayCore(up, down, seed), masters, names, replug)
    stop = _stop_on_signals()
    relay.start()
    print(f"relay: {names[0]} <-> {names[1]}, seed {seed}, up {relay.core.faults[UP]}, "
          f"down {relay.core.faults[DOWN]}", file=sys.stderr, flush=True)
    rep = _serve(relay, stop, duration_s, report_path)
    for fd in (*relay.masters, *slaves, *([relay._spare_slave] if relay._spare_slave is not None else [])):
        if fd >= 0:
            os.close(fd)
    return rep


#: How often the relay's main thread looks at the stop flag [s] (a signal cuts the sleep short).
STOP_POLL_S = 0.1


def _stop_on_signals() -> list:
    """A flag (a list, true once appended to) that SIGTERM and SIGINT set; the relay's main
    thread polls it. Not a ``threading.Event``: its ``set()`` takes the lock its ``wait()``
    holds between two waits, and a handler runs in the main thread at whatever step the
    signal lands on, so a SIGTERM landing inside the wait deadlocked the relay until the
    launcher killed it 30 s later, with no report written (two tests of one CI run;
    tests/test_relay.py reproduces it)."""
    stop: list = []
    for sig_ in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig_, lambda *_: stop.append(True))
    return stop


def _serve(relay: Relay, stop: list, duration_s: float | None, report_path: str | None) -> dict:
    """Relay until ``stop`` (or ``duration_s``), close, then write and return the report."""
    end = math.inf if duration_s is None else time.monotonic() + duration_s
    while not stop and time.monotonic() < end:
        time.sleep(min(STOP_POLL_S, max(end - time.monotonic(), 0.0)))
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
    ``allow_remote`` (:mod:`sitl.link.endpoints`; EndpointError otherwise)."""
    from sitl.link import endpoints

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

