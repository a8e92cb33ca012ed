"""Serial HIL links: a device at a baud rate as the shells' HIL "socket", and the wire arithmetic.

A serial line is a byte stream, not a datagram link: frames arrive split and glued together,
with line noise between them, at ``baud / 10`` bytes per second (8N1: a start bit, eight data
bits, a stop bit). :class:`SerialLink` reads what the device holds, cuts it into MAVLink frames
with the stream parser (:class:`sitl.link.stream.StreamParser`: partial frames kept, noise skipped
by resynchronising on the next start byte, each kind of drop counted) and offers them one at a
time through the same three calls the shells make on a UDP socket (``recvfrom``, ``sendto``,
``fileno``), so the hot paths of both processes are the same code over UDP and over serial.
What a read brought beyond the first frame waits in :attr:`SerialLink.pending`; a shell that
answers one datagram per readable event asks it before returning (the event loop only calls
again when *new* bytes arrive).

Connection strings (:func:`sitl.link.endpoints.parse`), as pymavlink and MAVProxy write them::

    /dev/ttyACM0,921600        DEVICE,BAUD (MAVProxy's --master); also DEVICE:BAUD
    serial:/dev/ttyUSB0:57600  serial:DEVICE:BAUD (also serial:DEVICE,BAUD)
    /dev/ttyACM0               DEVICE alone: pymavlink's default 115200 baud
    COM3,57600                 a Windows port

The device is opened with pyserial, exclusively (a second process opening it fails with "busy"),
raw, non-blocking. A device that does not exist, is busy, may not be opened (not in the
``dialout`` group) or refuses the baud rate is a :class:`sitl.link.endpoints.EndpointError` naming
which (exit status 2).

Wire arithmetic (:func:`wire_time_s`, :func:`max_rate_hz`): a frame of n bytes occupies the
line n × 10 / baud seconds. The uplink (autopilot → simulator) is the busier direction:
HIL_ACTUATOR_CONTROLS is 93 bytes on the wire (81 payload + 12 header/CRC; 106 signed) against
HIL_STATE's 68, plus TIMESYNC requests (10 Hz in flight). 93 bytes at 921600 baud take
1.01 ms, so not even 921600 baud carries a 1 kHz loop in real time; at 57600 baud one frame
takes 16.1 ms (about 60 Hz). In lockstep the line's time only slows the flight down (each step
waits for both frames), so any rate flies there.
"""

from __future__ import annotations

import errno
import math
import os
from collections import deque
from dataclasses import dataclass

from sitl.link.framing import MIN_FRAME_V2, SIGNATURE_LEN

#: pymavlink's default baud rate for a device named without one (mavutil.mavlink_connection)
DEFAULT_BAUD = 115200
#: bits per byte on the wire: 8N1 (start, 8 data, stop)
BITS_PER_BYTE = 10
#: highest share of the line a real-time loop may use: periodic frames queue without bound at
#: 100 %, and the ground station, retransmissions and timing jitter need the rest
MAX_UTILISATION = 0.9
#: reads per readable event [bytes]: more than a frame burst at 921600 baud in 1 ms (~92 bytes)
READ_SIZE = 4096


@dataclass(frozen=True)
class SerialEndpoint:
    """A serial device at a baud rate (``mode`` "serial": shells ask this before UDP fields)."""

    device: str
    baud: int
    mode: str = "serial"

    def __str__(self) -> str:
        return f"{self.device},{self.baud}"

    @property
    def is_loopback(self) -> bool:
        """A serial device is not reachable from the network (no exposure check)."""
        return True


def wire_time_s(nbytes: int, baud: float) -> float:
    """Time a frame of ``nbytes`` occupies a line at ``baud`` [s] (8N1: 10 bits a byte)."""
    return nbytes * BITS_PER_BYTE / baud


#: Rates whose period is a whole number of µs (divisors of 10^6: 2^a 5^b), highest first: what
#: a refusal proposes.
ROUND_RATES_HZ = sorted({2 ** a * 5 ** b for a in range(7) for b in range(7) if 2 ** a * 5 ** b <= 10_000},
                        reverse=True)


def max_rate_hz(baud: float, step_bytes: int, extra_bytes_per_s: float = 0.0,
                utilisation: float = MAX_UTILISATION) -> float:
    """Highest control rate [Hz] a line at ``baud`` carries in real time: ``step_bytes`` each
    step (the busier direction) plus ``extra_bytes_per_s`` (TIMESYNC), within ``utilisation``."""
    return max(0.0, (utilisation * baud / BITS_PER_BYTE - extra_bytes_per_s) / step_bytes)


def highest_round_rate_hz(limit_hz: float) -> int | None:
    """The highest rate with a whole-µs period not above ``limit_hz`` (None: none fits)."""
    return next((r for r in ROUND_RATES_HZ if r <= limit_hz), None)


def frame_bytes(payload_len: int, signed: bool = False) -> int:
    """A MAVLink 2 frame's length on the wire [bytes]: 10 header + payload + 2 CRC (+ 13 signed).
    The longest case: trailing zero bytes of a payload are cut on the wire (MAVLink 2)."""
    return MIN_FRAME_V2 + payload_len + (SIGNATURE_LEN if signed else 0)


def hil_step_bytes(signed: bool = False) -> dict[str, int]:
    """Bytes each control step puts on each direction of the HIL line (HIL_STATE down to the
    autopilot, HIL_ACTUATOR_CONTROLS up), at their longest."""
    from sitl.link import hil

    return {"state": frame_bytes(hil.HIL_STATE.length, signed),
            "controls": frame_bytes(hil.HIL_ACTUATOR_CONTROLS.length, signed),
            "timesync": frame_bytes(hil.TIMESYNC.length, signed)}


def rate_limit_hz(baud: float, signed: bool = False, timesync_hz: float = 10.0) -> float:
    """The highest control rate [Hz of wall time] the busier direction (controls plus TIMESYNC
    requests) carries at ``baud`` in real time (:data:`MAX_UTILISATION`)."""
    b = hil_step_bytes(signed)
    return max_rate_hz(baud, b["controls"], timesync_hz * b["timesync"])


def check_serial_rate(baud: float, rate_hz: float, speed: float = 1.0, signed: bool = False) -> None:
    """Refuse (EndpointError, exit 2) a real-time rate the line cannot carry, naming the highest
    one that fits. ``speed``: the real-time factor (at 2x, twice the frames per wall second)."""
    from sitl.link.endpoints import EndpointError

    limit = rate_limit_hz(baud, signed) / speed
    if rate_hz <= limit:
        return
    b = hil_step_bytes(signed)
    best = highest_round_rate_hz(limit)
    fits = f"--rate {best}" if best else "no rate"
    raise EndpointError(
        f"a {rate_hz:g} Hz loop does not fit a {baud:g} baud line in real time"
        f"{f' at {speed:g}x' if speed != 1 else ''}: HIL_ACTUATOR_CONTROLS is {b['controls']} bytes "
        f"({wire_time_s(b['controls'], baud) * 1e3:.2f} ms on the wire) each step, plus TIMESYNC; at most "
        f"{limit:.0f} Hz fits ({MAX_UTILISATION:.0%} of the line). Use {fits}, a faster baud rate, or lockstep")



#: What a control's round trip holds besides the two frames' wire time [s]: a TIMESYNC queued
#: ahead of a frame, the relay, both processes' wake-ups and the tick's lateness on a loaded
#: machine. Measured at 115200 baud (docs/serial-and-hardware.md): 100 Hz unsigned diverges with
#: D = 20 ms (30 ms from state to slot, 16 ms above the 14 ms of wire time; 2.5 % of the slots
#: missed) and flies with 30 ms (26 ms above); 80 Hz signed flies with 25 ms (37.5 ms from state
#: to slot, 21 ms above its 16.2 ms; 0.05-0.5 % missed).
LOOP_DELAY_SLACK_S = 0.020


def auto_loop_delay_periods(baud: float, period_s: float, signed: bool = False, usb_frame_s: float = 0.0,
                            speed: float = 1.0) -> int:
    """The constant loop delay n [periods] a real-time loop over this line flies at
    (:mod:`sitl.loop_delay`): the state of t_k leaves at the tick of t_k and its control flies
    from the tick of t_k + n T, (n + 1) T / ``speed`` of wall time later, so that must hold the
    round trip's wire time (HIL_STATE down, HIL_ACTUATOR_CONTROLS up, a USB frame each way)
    plus :data:`LOOP_DELAY_SLACK_S`: n = max(1, ⌈(wire + slack) × speed / T⌉ − 1). The shortest
    such D: the law's margin shrinks with D (at 80 Hz 37.5 ms already diverges in memory). E.g.
    115200 baud: 80 Hz signed (16.2 ms of wire) n = 2, 25 ms; 100 Hz unsigned (14.0 ms) n = 3, 30 ms."""
    b = hil_step_bytes(signed)
    wire_s = wire_time_s(b["state"] + b["controls"], baud) + 2 * usb_frame_s
    return max(1, math.ceil((wire_s + LOOP_DELAY_SLACK_S) * speed / period_s - 1e-9) - 1)

class SerialLink:
    """A serial device as a HIL "socket": ``recvfrom`` gives one whole frame, ``sendto`` writes one.

    ``addr`` is (device, baud) in both directions, shaped as a socket's (host, port): one peer,
    the other end of the cable.
    Reads are non-blocking; a read that brings several frames keeps the rest in a queue
    (:attr:`pending`). A write the device cannot take whole (its transmit buffer full) keeps
    the rest and sends it before the next frame, so the stream never carries half a frame
    followed by another; a frame that finds the rest still unsent is dropped and counted
    (``tx_dropped``, and ``sendto`` raises BlockingIOError as a full socket buffer does): the
    line is saturated, and a queued control would only arrive late.

    A device that goes away (a USB cable pulled, the other end of a pty closed) reads as a
    hang-up: :attr:`hung_up` becomes True and ``recvfrom`` raises ``ConnectionError``
    (an ``OSError``) once, so the shell stops reading it, logs it and fails safe.
    """

    def __init__(self, ep: SerialEndpoint, parser=None, port=None) -> None:
        from sitl.link.stream import StreamParser

        self.ep = ep
        self.port = port if port is not None else open_serial(ep)
        self.fd = self.port.fileno()
        self.parser = parser if parser is not None else StreamParser()
        self._frames: deque[bytes] = deque()
        self._tx = b""            # the unsent tail of a frame the device did not take whole
        self.rx_bytes = 0
        self.tx_bytes = 0
        self.tx_frames = 0
        self.tx_dropped = 0
        self.tx_partial = 0
        self.hung_up = False
        self.addr = (ep.device, ep.baud)

    # -- the socket calls the shells make --------------------------------------------------
    def fileno(self) -> int:
        return self.fd

    def getsockname(self) -> tuple[str, int]:
        return (self.ep.device, self.ep.baud)

    @property
    def pending(self) -> bool:
        """Frames already read and not yet taken by ``recvfrom``."""
        return bool(self._frames)

    def recvfrom(self, _bufsize: int = 0) -> tuple[bytes, tuple[str, int]]:
        """The next whole frame and (device, baud); BlockingIOError when none is ready."""
        frames = self._frames
        if not frames:
            if self.hung_up:
                raise BlockingIOError
            try:
                data = os.read(self.fd, READ_SIZE)
            except (BlockingIOError, InterruptedError):
                raise BlockingIOError from None
            except OSError as exc:
                if exc.errno not in (errno.EIO, errno.ENXIO, errno.ENODEV):
                    raise
                data = b""
            if not data:          # EOF or EIO: the other end is gone
                self.hung_up = True
                raise ConnectionError(f"serial link {self.ep} hung up")
            self.rx_bytes += len(data)
            frames.extend(self.parser.feed(data))
            if not frames:
                raise BlockingIOError
        return frames.popleft(), self.addr

    def sendto(self, frame: bytes, _addr=None) -> int:
        """Write one frame (the address is ignored: a cable has one other end)."""
        if self._tx:
            self._flush()
            if self._tx:
                self.tx_dropped += 1
                raise BlockingIOError(errno.EAGAIN, f"serial line {self.ep} saturated: frame not written")
        try:
            n = os.write(self.fd, frame)
        except (BlockingIOError, InterruptedError):
            self.tx_dropped += 1
            raise BlockingIOError(errno.EAGAIN, f"serial line {self.ep} saturated: frame not written") from None
        self.tx_frames += 1
        self.tx_bytes += n
        if n < len(frame):
            self.tx_partial += 1
            self._tx = frame[n:]
        return n

    def _flush(self) -> None:
        try:
            n = os.write(self.fd, self._tx)
        except (BlockingIOError, InterruptedError):
            return
        self.tx_bytes += n
        self._tx = self._tx[n:]

    def close(self) -> None:
        try:
            self.port.close()
        except OSError:
            pass

    def report(self) -> dict:
        """Byte and frame counts of both directions and the stream parser's counters."""
        return {"device": self.ep.device, "baud": self.ep.baud, "rx_bytes": self.rx_bytes,
                "tx_bytes": self.tx_bytes, "tx_frames": self.tx_frames, "tx_dropped": self.tx_dropped,
                "tx_partial": self.tx_partial, "hung_up": self.hung_up, "parser": self.parser.counters()}


def open_serial(ep: SerialEndpoint):
    """Open ``ep`` with pyserial: exclusive, raw, non-blocking; EndpointError naming what is wrong."""
    import serial

    from sitl.link.endpoints import EndpointError

    if not os.path.exists(ep.device) and not ep.device.upper().startswith("COM"):
        hint = " (is the board plugged in? see ls /dev/serial/by-id)" if ep.device.startswith("/dev/tty") else ""
        raise EndpointError(f"serial device {ep.device} does not exist{hint}")
    try:
        port = serial.Serial(ep.device, ep.baud, timeout=0, write_timeout=0, exclusive=True)
    except ValueError as exc:
        raise EndpointError(f"serial device {ep.device}: baud rate {ep.baud} refused: {exc}") from None
    except serial.SerialException as exc:
        text = str(exc)
        cause = exc.__cause__ or exc.__context__
        err = getattr(cause, "errno", None) or getattr(exc, "errno", None)
        if "exclusively lock" in text or err in (errno.EBUSY, errno.EAGAIN):
            raise EndpointError(f"serial device {ep.device} is busy: another process has it open "
                                f"(close it, e.g. a ground station or ModemManager)") from None
        if err == errno.EACCES or "Permission denied" in text:
            raise EndpointError(f"serial device {ep.device}: permission denied (add yourself to the "
                                f"dialout group: sudo usermod -aG dialout $USER, then log in again)") from None
        if err == errno.EINVAL or "Invalid argument" in text or "baud" in text.lower():
            raise EndpointError(f"serial device {ep.device}: the driver refused baud rate {ep.baud}: {text}") from None
        raise EndpointError(f"serial device {ep.device}: cannot open: {text}") from None
    _empty_read_would_block(port.fileno())
    return port


def _empty_read_would_block(fd: int) -> None:
    """VMIN 1: with pyserial's ``timeout=0`` (VMIN 0, VTIME 0) a read of an empty line returns
    b"" like a hang-up; with VMIN 1 on the non-blocking descriptor it raises EAGAIN, and b""
    means the other end is gone."""
    import termios

    attrs = termios.tcgetattr(fd)
    attrs[6][termios.VMIN] = 1
    attrs[6][termios.VTIME] = 0
    termios.tcsetattr(fd, termios.TCSANOW, attrs)
