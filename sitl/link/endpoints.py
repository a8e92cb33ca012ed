"""pymavlink-style connection strings for the UDP links, and their asyncio endpoints.

    udpin:HOST:PORT   bind HOST:PORT and answer whoever sends (peer learnt from traffic)
    udpout:HOST:PORT  send to HOST:PORT from an ephemeral local port
    udp:HOST:PORT     same as udpin (pymavlink's meaning)
    tcpin:HOST:PORT   listen on HOST:PORT and accept one TCP client (:mod:`sitl.link.tcp_link`; PX4
                      SITL connects to its simulator so, 127.0.0.1:4560 + instance)

    /dev/ttyACM0,921600 / serial:/dev/ttyUSB0:57600 / COM3,57600
                      a serial device at a baud rate (:mod:`sitl.link.serial_link`: a byte
                      stream cut into frames, offered to the shells as a socket)

Other schemes are refused with a message that lists these.

Loopback by default: every socket binds 127.0.0.1 unless told otherwise, and each process
names its addresses at start with "(loopback)". Any other binding — ``udpin:0.0.0.0:PORT``
(every interface, as PX4 and ArduPilot users write it), a LAN address, or ``udpout`` to
another host (whose socket then binds 0.0.0.0 to have a route, and so hears the network
too) — needs ``--allow-remote``; without it :func:`check_exposure` refuses with exit status
2, with it the start line says "NOT loopback" and a WARNING line follows (MAVLink here is
unauthenticated: anyone who can reach the port can command the vehicle).
"""

from __future__ import annotations

import asyncio
import ipaddress
import re
import socket
import time
from dataclasses import dataclass

from sitl.link.hil_link import HilLinkGuard
from sitl.link.serial_link import DEFAULT_BAUD, SerialEndpoint, SerialLink

#: HIL receive size [bytes]: a MAVLink 2 frame is at most 280 bytes (sitl.link.framing.FRAME_MAX);
#: anything longer is refused as BAD_LENGTH whether cut here or not. (Stock asyncio's
#: datagram transport reads 256 KiB per datagram.)
RECV_SIZE = 2048


class EndpointError(ValueError):
    """A connection string that cannot be used (exit status 2)."""


@dataclass(frozen=True)
class Endpoint:
    mode: str   # "in" or "out"
    host: str
    port: int

    def __str__(self) -> str:
        return f"udp{self.mode}:{self.host}:{self.port}"

    @property
    def is_loopback(self) -> bool:
        return is_loopback(self.host)

    @property
    def bind_host(self) -> str:
        """The local address the socket binds: HOST for udpin, else loopback or every interface."""
        if self.mode == "in":
            return self.host
        return "127.0.0.1" if self.is_loopback else "0.0.0.0"


def is_loopback(host: str) -> bool:
    """``host`` resolves to a loopback address (127.0.0.0/8)."""
    try:
        return ipaddress.ip_address(socket.gethostbyname(host)).is_loopback
    except (OSError, ValueError):
        return False


def check_exposure(what: str, host: str, allow_remote: bool, how: str = "") -> None:
    """Refuse (EndpointError, exit 2) to bind a non-loopback ``host`` without ``allow_remote``."""
    if allow_remote or is_loopback(host):
        return
    raise EndpointError(f"{what}{how} would bind {host}, which is not loopback: other hosts could reach it. "
                        f"Use 127.0.0.1, or pass --allow-remote to listen on other interfaces")


def check_endpoint(what: str, ep: Endpoint | SerialEndpoint, allow_remote: bool) -> None:
    """:func:`check_exposure` for a connection string's socket (a serial device has none)."""
    if ep.mode == "serial":
        return
    if ep.mode == "tcpin":
        check_exposure(f"{what} {ep}", ep.host, allow_remote)
        return
    how = "" if ep.mode == "in" else f" ({ep}: a socket that reaches another host binds every interface)"
    check_exposure(f"{what} {ep}" if ep.mode == "in" else what, ep.bind_host, allow_remote, how)


def exposure(host: str) -> str:
    """The start-line word for a socket bound to ``host``."""
    return "loopback" if is_loopback(host) else "NOT loopback"


def warning(who: str, what: str, host: str) -> str | None:
    """The WARNING line for a socket bound to a non-loopback ``host`` (None on loopback)."""
    if is_loopback(host):
        return None
    where = "every interface" if host in ("0.0.0.0", "") else host
    return (f"{who}: WARNING: {what} listens on {where} (--allow-remote): anyone who can reach it can send "
            f"MAVLink to this process")


def parse(spec: str) -> Endpoint | SerialEndpoint:
    """Parse ``udpin:HOST:PORT`` / ``udpout:HOST:PORT`` / ``udp:HOST:PORT``, or a serial device
    (``DEVICE,BAUD``, ``DEVICE:BAUD``, ``serial:DEVICE:BAUD``, ``DEVICE``; :mod:`sitl.link.serial_link`)."""
    if spec.startswith("serial:") or spec.startswith("/") or re.match(r"(?i)^com\d+", spec):
        return parse_serial(spec)
    if spec.startswith("tcpin:"):            # a TCP server, PX4 SITL's simulator side (sitl/link/tcp_link.py)
        from sitl.link.tcp_link import parse_tcp

        try:
            return parse_tcp(spec)
        except ValueError as exc:
            raise EndpointError(str(exc)) from None
    try:
        scheme, host, port_s = spec.split(":")
    except ValueError:
        raise EndpointError(f"connection string {spec!r}: expected udpin:HOST:PORT or udpout:HOST:PORT") from None
    modes = {"udpin": "in", "udp": "in", "udpout": "out"}
    if scheme not in modes:
        raise EndpointError(f"connection string {spec!r}: scheme {scheme!r} not supported (use udpin or udpout)")
    try:
        port = int(port_s)
    except ValueError:
        raise EndpointError(f"connection string {spec!r}: port {port_s!r} is not a number") from None
    if not 0 <= port <= 65535 or (port == 0 and modes[scheme] == "out"):
        raise EndpointError(f"connection string {spec!r}: port {port} out of range")
    if not host:
        raise EndpointError(f"connection string {spec!r}: empty host")
    return Endpoint(modes[scheme], host, port)


def parse_serial(spec: str) -> SerialEndpoint:
    """``DEVICE,BAUD`` / ``DEVICE:BAUD`` / ``serial:DEVICE[:,]BAUD`` / ``DEVICE`` (115200 baud)."""
    rest = spec.removeprefix("serial:")
    m = re.fullmatch(r"(?P<dev>[^,:]+)(?:[,:](?P<baud>[^,:]*))?", rest)
    if not m or not m["dev"]:
        raise EndpointError(f"serial device {spec!r}: expected DEVICE,BAUD (e.g. /dev/ttyACM0,921600) "
                            f"or serial:DEVICE:BAUD")
    baud_s = m["baud"]
    if baud_s is None:
        return SerialEndpoint(m["dev"], DEFAULT_BAUD)
    try:
        baud = int(baud_s)
    except ValueError:
        raise EndpointError(f"serial device {spec!r}: baud rate {baud_s!r} is not a whole number") from None
    if not 50 <= baud <= 20_000_000:
        raise EndpointError(f"serial device {spec!r}: baud rate {baud} out of range (50 .. 20000000)")
    return SerialEndpoint(m["dev"], baud)


def open_link(ep: Endpoint | SerialEndpoint, local_port: int = 0):
    """The HIL "socket" of ``ep``: a UDP socket (:func:`udp_socket`) or a :class:`SerialLink`."""
    if ep.mode == "serial":
        return SerialLink(ep)
    return udp_socket(ep, local_port=local_port)


def describe(ep: Endpoint | SerialEndpoint, sock) -> tuple[str, str]:
    """(where, exposure word) for a start line: ``127.0.0.1:5760``/``loopback``, or the device."""
    if ep.mode == "serial":
        return f"{ep.device} at {ep.baud} baud", "serial"
    host, port = sock.getsockname()[:2]
    return f"{host}:{port}", exposure(host)


def udp_socket(ep: Endpoint, rcvbuf: int = 1 << 20, local_port: int = 0) -> socket.socket:
    """A non-blocking UDP socket bound (udpin) or connected-less with an ephemeral port (udpout;
    ``local_port`` instead: the launcher chose it, so the peer knows whom to accept)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    sock.bind((ep.bind_host, ep.port if ep.mode == "in" else local_port))
    sock.setblocking(False)
    return sock


def resolve(host: str, port: int) -> tuple[str, int]:
    """(IPv4 address, port) that ``recvfrom`` reports for datagrams from ``host``:``port``."""
    return socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)[0][4][:2]


async def open_datagram(ep: Endpoint, protocol_factory) -> tuple[asyncio.DatagramTransport, asyncio.DatagramProtocol]:
    """asyncio datagram endpoint for ``ep`` on a pre-made socket."""
    loop = asyncio.get_running_loop()
    return await loop.create_datagram_endpoint(protocol_factory, sock=udp_socket(ep))


def install_event_loop_policy() -> str:
    """Use uvloop when available (measured faster per datagram); returns the loop's name."""
    try:
        import uvloop

        asyncio.set_event_loop_policy(uvloop.EventLoopPolicy())
        return "uvloop"
    except ImportError:  # pragma: no cover
        return "asyncio"


def prepare_hil_guard(guard: HilLinkGuard, ep: Endpoint | SerialEndpoint) -> None:
    """Before the HIL link opens: signing timestamps are Unix time (the offset from the
    monotonic clock, set once), and a serial device binds its one other end."""
    if guard.signing is not None:
        guard.set_unix_offset(time.time() - time.monotonic())
    if ep.mode == "serial" and guard.peer is None:   # a cable has one other end
        guard.peer, guard.bound_by = (ep.device, ep.baud), "serial device"
