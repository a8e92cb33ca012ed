"""A TCP server end of a MAVLink link (``tcpin:HOST:PORT``): the simulator's side of PX4 SITL.

PX4's ``simulator_mavlink`` is a TCP **client** (PX4 v1.14
``src/modules/simulation/simulator_mavlink/SimulatorMavlink.cpp``, ``SimulatorMavlink::run``:
``socket(AF_INET, SOCK_STREAM)``, ``TCP_NODELAY``, ``connect`` to 127.0.0.1:4560 + instance,
retried every 500 µs until a simulator listens), so the simulator listens and accepts one
connection, as Gazebo-classic's ``mavlink_interface.cpp`` (``MavlinkInterface::Load``: bind,
``listen``; ``acceptConnections``: the latest connection replaces the listening role).

A TCP connection is a byte stream: the reads go through :class:`sitl.link.stream.StreamParser`, and
:class:`TcpLink` offers the shells the same "socket" calls as :class:`sitl.link.serial_link.
SerialLink` (``recvfrom`` one whole frame, ``sendto`` one frame, ``fileno``, ``pending``,
``report``). One peer: once a client is accepted the listening socket is closed, so nothing
else can connect during the flight. Loopback by default (:func:`sitl.link.endpoints.check_exposure`).
"""

from __future__ import annotations

import errno
import socket
from collections import deque
from dataclasses import dataclass

READ_SIZE = 65536


@dataclass(frozen=True)
class TcpEndpoint:
    """``tcpin:HOST:PORT``: listen on HOST:PORT and accept one client."""

    host: str
    port: int
    mode: str = "tcpin"

    def __str__(self) -> str:
        return f"tcpin:{self.host}:{self.port}"

    @property
    def bind_host(self) -> str:
        return self.host


def parse_tcp(spec: str) -> TcpEndpoint:
    """``tcpin:HOST:PORT`` → :class:`TcpEndpoint` (ValueError with what to fix)."""
    try:
        scheme, host, port_s = spec.split(":")
    except ValueError:
        raise ValueError(f"connection string {spec!r}: expected tcpin:HOST:PORT") from None
    if scheme != "tcpin":
        raise ValueError(f"connection string {spec!r}: only tcpin (a TCP server) is supported")
    try:
        port = int(port_s)
    except ValueError:
        raise ValueError(f"connection string {spec!r}: port {port_s!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"connection string {spec!r}: port {port} out of range")
    if not host:
        raise ValueError(f"connection string {spec!r}: empty host")
    return TcpEndpoint(host, port)


def listen(ep: TcpEndpoint) -> socket.socket:
    """A non-blocking listening socket on ``ep`` (SO_REUSEADDR, as Gazebo's, so a restart does
    not wait for TIME_WAIT)."""
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind((ep.host, ep.port))
    srv.listen(1)
    srv.setblocking(False)
    return srv


class TcpLink:
    """An accepted TCP connection as a HIL "socket": ``recvfrom`` gives one whole frame.

    ``sendto`` writes one frame whole (``sendall`` on a blocking-with-timeout socket would
    stall the loop; a non-blocking send that takes part of a frame keeps the rest and sends
    it first next time, so the stream never interleaves half frames). A closed connection
    reads as ``ConnectionError`` once (:attr:`hung_up`).
    """

    def __init__(self, conn: socket.socket, peer: tuple, parser=None) -> None:
        from sitl.link.stream import StreamParser

        conn.setblocking(False)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)   # PX4's side sets it too
        self.sock = conn
        self.peer = peer
        self.parser = parser if parser is not None else StreamParser()
        self._frames: deque[bytes] = deque()
        self._tx = b""
        self.rx_bytes = self.tx_bytes = self.tx_frames = self.tx_partial = 0
        self.hung_up = False

    def fileno(self) -> int:
        return self.sock.fileno()

    def getsockname(self) -> tuple[str, int]:
        return self.sock.getsockname()[:2]

    @property
    def pending(self) -> bool:
        """Frames already read and not yet taken by ``recvfrom``."""
        return bool(self._frames)

    def recvfrom(self, _bufsize: int = 0) -> tuple[bytes, tuple]:
        """The next whole frame and the peer; BlockingIOError when none is ready."""
        frames = self._frames
        if not frames:
            if self.hung_up:
                raise ConnectionError(f"TCP peer {self.peer[0]}:{self.peer[1]} closed the connection")
            try:
                data = self.sock.recv(READ_SIZE)
            except (BlockingIOError, InterruptedError):
                raise BlockingIOError from None
            except OSError as exc:
                if exc.errno not in (errno.ECONNRESET, errno.EPIPE):
                    raise
                data = b""
            if not data:
                self.hung_up = True
                raise ConnectionError(f"TCP peer {self.peer[0]}:{self.peer[1]} closed the connection")
            self.rx_bytes += len(data)
            frames.extend(self.parser.feed(data))
            if not frames:
                raise BlockingIOError
        return frames.popleft(), self.peer

    def sendto(self, frame: bytes, _addr=None) -> int:
        """Queue ``frame`` after any unsent bytes and send what the socket takes now."""
        self._tx += frame
        self.tx_frames += 1
        self.flush()
        return len(frame)

    def flush(self) -> None:
        """Send the unsent bytes the socket takes now (the rest waits for the next call)."""
        if not self._tx:
            return
        try:
            n = self.sock.send(self._tx)
        except (BlockingIOError, InterruptedError):
            self.tx_partial += 1
            return
        except OSError as exc:
            if exc.errno in (errno.ECONNRESET, errno.EPIPE):
                self.hung_up = True
                self._tx = b""
                return
            raise
        self.tx_bytes += n
        if n < len(self._tx):
            self.tx_partial += 1
        self._tx = self._tx[n:]

    @property
    def unsent(self) -> int:
        """Bytes queued and not yet taken by the socket."""
        return len(self._tx)

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass

    def report(self) -> dict:
        return {"peer": f"{self.peer[0]}:{self.peer[1]}", "rx_bytes": self.rx_bytes, "tx_bytes": self.tx_bytes,
                "tx_frames": self.tx_frames, "tx_partial": self.tx_partial, "hung_up": self.hung_up,
                "parser": self.parser.counters()}


__all__ = ["TcpEndpoint", "TcpLink", "parse_tcp", "listen"]
