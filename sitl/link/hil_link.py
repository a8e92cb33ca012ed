"""Who may speak on the HIL link: one peer per flight, and MAVLink 2 signing (sans-IO).

Both process shells put a :class:`HilLinkGuard` between their socket and their core: every
datagram passes :meth:`HilLinkGuard.accept` before the core sees it, and every frame the
core (or the shell) sends passes :meth:`HilLinkGuard.seal`. The guard owns no socket and
reads no clock: the shell passes the address a datagram came from and ``now`` (its monotonic
clock [s]); a test flies two cores through two guards in memory with literal times.

* **One peer.** ``peer`` (host, port) is the address the launcher started the other process
  on (it chose both ends, or the relay's upstream port when a relay sits between them);
  standalone, the guard is unbound until the shell calls :meth:`HilLinkGuard.handshake`
  with the first peer that completed the handshake (the autopilot: the first sound state it
  answered; the simulator: the first actuator it took, or the heartbeat that told a udpin
  simulator where to send). From then on a datagram from any other (host, port) is dropped
  as ``wrong_peer`` before it reaches the core: it never changes the flight.
* **Signing.** With a :class:`sitl.link.signing.Signing` (the ground-station link's signer,
  reused: one implementation of the spec), every incoming frame must be signed with the
  flight's key, newer than the last one of its stream and not more than a minute behind our
  clock (``unsigned``, ``bad_signature``, ``replayed``, ``stale_signature``). With
  ``signed_core`` (the processes: their cores are built ``signed``, and their compiled
  decoders skip the checked block) it reaches the core as it came, else as the unsigned frame
  it carried (:func:`sitl.link.hil.without_signature`). Every outgoing frame is signed as it
  leaves (a re-sent state gets a new timestamp, so it is not a replay); a signed core's
  compiled encoders frame with the flag and room for the block. Attached to the core
  (:meth:`HilLinkGuard.attach_core`, the processes), its step kernel fills the block in the
  call that framed the frame (:mod:`sitl.link.sign_kernel`), and the guard passes on a frame
  newer than anything it sent. The frame the kernel signed in its last call, while nothing was
  stamped since and it was not sent yet, the shells send without :meth:`HilLinkGuard.seal`
  (:meth:`HilLinkGuard.is_fresh`, then :meth:`HilLinkGuard.sent_fresh` after the send: the
  bookkeeping off the hand-over, 3 µs a lockstep step); anything else (a repeated reply, a re-sent state) it fills
  itself, stamped on the kernel's counter (:meth:`sitl.link.signing.Signing.fill_at`; not
  attached: :meth:`sitl.link.signing.Signing.fill_signature`). Attached, it also checks the
  peer's stream in one compiled call (:func:`sitl.link.sign_kernel.verify_frame`: the clock
  word the kernel stamps with set, the signature, then the timestamp against the stream's
  last, which it keeps in the core's signing words too), and any other stream, or a first frame, in
  Python (:meth:`sitl.link.signing.Signing.check`), which it then follows: one SHA-256 a frame each way,
  nothing re-framed. Frames framed unsigned (TIMESYNC, forwarded commands) get the flag's
  CRC patch first (:func:`sitl.link.hil.with_signed_flag`).

The address is checked before the signature: a stranger's datagram costs a tuple compare,
not a SHA-256.

* **A peer that comes back from another address** (an autopilot restarted by hand on an
  ephemeral port, issue 24): a peer bound by the handshake (never one the launcher chose)
  that has been silent for ``rebind_after_s`` may be replaced by a sender whose frame is
  signed with the flight's key and passes the stream rules above (newer than the last
  timestamp of its (link, sysid, compid) stream: a restarted peer signs with its wall clock,
  so its timestamps continue the dead one's; a replayed frame does not). Unsigned links never
  rebind: nothing tells a returning peer from a spoofer there. While the peer is silent a
  stranger's datagram costs a SHA-256; never otherwise.
"""

from __future__ import annotations

import enum
from collections import Counter

from sitl.kernel_entry import entry_point
from sitl.link import hil, sign_kernel
from sitl.link.framing import IFLAG_SIGNED, SIGNATURE_LEN
from sitl.link.signing import EPOCH_2015_UNIX_S, TICKS_PER_S, Signing, Verdict, frame_timestamp

_SIGNED_BYTE = bytes((IFLAG_SIGNED,))   # incompat_flags of a frame framed signed (with room)
_ROOM = bytes(SIGNATURE_LEN)            # a signature block before it is filled


class LinkDrop(enum.Enum):
    """Why the guard refused a datagram (counted per kind beside the core's :class:`sitl.link.hil.Drop`)."""

    WRONG_PEER = "wrong_peer"              # not from the flight's peer (host, port)
    UNSIGNED = "unsigned"                  # signing on: no signature block
    BAD_SIGNATURE = "bad_signature"        # another key, or altered
    REPLAYED = "replayed"                  # timestamp not newer than its stream's last
    STALE_SIGNATURE = "stale_signature"    # a new stream more than a minute behind our clock


_DROP_OF_VERDICT = {Verdict.UNSIGNED: LinkDrop.UNSIGNED, Verdict.BAD_SIGNATURE: LinkDrop.BAD_SIGNATURE,
                    Verdict.REPLAYED: LinkDrop.REPLAYED, Verdict.STALE: LinkDrop.STALE_SIGNATURE}


_RX_STREAM, _RX_LAST = sign_kernel.SIG_RX_STREAM, sign_kernel.SIG_RX_LAST   # the stream the check follows
_VERDICT_OF_CODE = {sign_kernel.V_UNSIGNED: Verdict.UNSIGNED, sign_kernel.V_BAD_SIGNATURE: Verdict.BAD_SIGNATURE,
                    sign_kernel.V_REPLAYED: Verdict.REPLAYED}


def _address(addr) -> tuple[str, int]:
    """(host, port) of a socket address (an IPv6 one has flow info and scope id after them)."""
    return addr[0], addr[1]


class HilLinkGuard:
    """Peer binding and signing of one process's HIL link (no I/O, no clock of its own).

    ``peer``: (host, port) to accept from, or None (bound by :meth:`handshake`);
    ``signing``: sign and require signatures, or None; ``link_id``: the signature's link id
    of what this side sends; ``signed_core``: accepted frames go to the core signed, as they
    came (a core built ``signed``), not re-framed unsigned."""

    def __init__(self, peer: tuple[str, int] | None = None, signing: Signing | None = None,
                 link_id: int = 0, rebind_after_s: float | None = None, signed_core: bool = False) -> None:
        self.peer = None if peer is None else _address(peer)
        self.bound_by = None if peer is None else "launcher"
        self.rebind_after_s = rebind_after_s   # signed, handshake-bound: re-bind after this silence [s]
        self.last_heard = -float("inf")        # ``now`` of the last frame accepted from the peer
        self.rebinds: list[tuple[str, int]] = []   # addresses re-bound to (the report; the shell logs)
        self.signing = signing
        self.link_id = link_id
        self.signed_core = signed_core
        self.rejected: Counter = Counter()
        self.last_drop: LinkDrop | None = None
        self.first_wrong_peer: tuple[str, int] | None = None   # for the report
        self.kernel_words = None       # a signed core's signing words (attach_core), else None
        self.sent_ts = 0               # timestamp of the last frame sealed (attached: on the wire;
                                       # a fresh one's booked lazily, _book_fresh)
        self.kernel_sealed = 0         # frames that left signed by the kernel that framed them
        self._kernel_frame = None      # attached: the core's slot of the frame its kernel signed last
        self._sent_fresh = None        # the last frame sent fresh, its stamp not in sent_ts yet

    def attach_core(self, words, kernel_frame: list | None = None) -> None:
        """Let a signed core's step kernels sign what they frame (:mod:`sitl.link.sign_kernel`):
        ``words`` is the core's view of its SIG_WORDS signing words, which this writes the key
        and link id into, keeps the clock word of at each datagram accepted, and shares the
        stamp counter with (a frame this side fills in Python is stamped after the kernel's).
        ``kernel_frame``: the core's one-slot list where it puts each frame its kernel framed
        and signed in one call (one frame a call), for :meth:`is_fresh`."""
        if self.signing is None or not self.signed_core:
            return
        words[:] = sign_kernel.sig_words(self.signing.key_bytes(), self.link_id)
        self.kernel_words = words
        sign_kernel.verify_frame(words, b"", 0.0)        # compiled (or loaded) now; V_UNSIGNED
        self._verify = entry_point(sign_kernel.verify_frame, (words, b"", 0.0))   # bytes: no typing per call
        self._unix_offset_s = self.signing.unix_offset_s
        self._kernel_frame = kernel_frame

    def set_unix_offset(self, offset_s: float) -> None:
        """Signing's Unix time = ``now`` + ``offset_s`` (the shell sets it as the link opens),
        for the guard's own stamps and for the clock word an attached core's kernel stamps with."""
        self.signing.unix_offset_s = offset_s
        self._unix_offset_s = offset_s

    def _check_other(self, code: int, data: bytes, now: float) -> Verdict:
        """The verdict on a frame the compiled check did not pass: its verdict, or for another
        stream (a first frame, a peer's new link id) Python's, which then becomes the stream
        followed (the one followed so far handed to Python's table with its last timestamp)."""
        rx = self.kernel_words
        if code != sign_kernel.V_OTHER_STREAM:
            return _VERDICT_OF_CODE[code]
        streams = self.signing.streams
        stream = int(rx[_RX_STREAM])
        if stream >= 0:                     # the followed stream's last timestamp, for Python's check
            streams[(stream >> 16, stream >> 8 & 0xFF, stream & 0xFF)] = int(rx[_RX_LAST])
        verdict = self.signing.check(data, now)
        if verdict is Verdict.OK:           # follow this stream from now on
            rx[_RX_STREAM] = data[-SIGNATURE_LEN] << 16 | data[5] << 8 | data[6]
            rx[_RX_LAST] = frame_timestamp(data)
        return verdict

    def accept(self, data: bytes, addr, now: float) -> bytes | None:
        """The frame for the core, or None (refused: counted, ``last_drop`` says why)."""
        if self.peer is not None and (addr[0] != self.peer[0] or addr[1] != self.peer[1]):
            if self._may_rebind(now) and self._check_any(data, now) is Verdict.OK:
                self.peer = _address(addr)       # the peer came back from another address
                self.rebinds.append(self.peer)
                self.last_heard = now
                self.last_drop = None
                return data if self.signed_core else hil.without_signature(data)
            if self.first_wrong_peer is None:
                self.first_wrong_peer = _address(addr)
            return self._refuse(LinkDrop.WRONG_PEER)
        if self.signing is None:
            self.last_drop = None
            self.last_heard = now
            return data
        words = self.kernel_words
        if words is not None:               # attached: the peer's stream verified in one compiled call
            # with the clock the core's kernel stamps with set in the same call: Signing.clock(now)
            code = (self._verify if data.__class__ is bytes else sign_kernel.verify_frame)(
                words, data, (now + self._unix_offset_s - EPOCH_2015_UNIX_S) * TICKS_PER_S)
            if code:
                verdict = self._check_other(code, data, now)
                if verdict is not Verdict.OK:
                    return self._refuse(_DROP_OF_VERDICT[verdict])
            self.last_drop = None
            self.last_heard = now
            return data
        verdict = self.signing.check(data, now)
        if verdict is not Verdict.OK:
            return self._refuse(_DROP_OF_VERDICT[verdict])
        self.last_drop = None
        self.last_heard = now
        return data if self.signed_core else hil.without_signature(data)

    def _check_any(self, data: bytes, now: float) -> Verdict:
        """:meth:`Signing.check`; attached, as :meth:`accept` checks (the compiled call first)."""
        if self.kernel_words is None:
            return self.signing.check(data, now)
        code = (self._verify if data.__class__ is bytes else sign_kernel.verify_frame)(
            self.kernel_words, data, (now + self._unix_offset_s - EPOCH_2015_UNIX_S) * TICKS_PER_S)
        return Verdict.OK if code == 0 else self._check_other(code, data, now)

    def _may_rebind(self, now: float) -> bool:
        """A signed link's handshake-bound peer silent for ``rebind_after_s`` (module docstring)."""
        return (self.rebind_after_s is not None and self.signing is not None and self.bound_by == "handshake"
                and now - self.last_heard >= self.rebind_after_s)

    def handshake(self, addr) -> bool:
        """The peer ``addr`` completed the handshake: bind it if none is bound; True if it was now."""
        if self.peer is not None:
            return False
        self.peer = _address(addr)
        self.bound_by = "handshake"
        return True

    def is_fresh(self, frame: bytes) -> bool:
        """True: ``frame`` is the one the core's kernel signed last, not sent yet, and nothing
        was stamped since, so it is newer than anything sent and goes on the wire as it is,
        without :meth:`seal`; the shell calls :meth:`sent_fresh` after sending it (the
        bookkeeping off the hand-over). Anything else goes through :meth:`seal`."""
        slot = self._kernel_frame
        return slot is not None and slot[0] is frame and self.sent_ts > 0   # the first frame: seal's check

    def sent_fresh(self) -> None:
        """The fresh frame (:meth:`is_fresh`) went out: sent again, it is stamped anew. Its
        stamp joins ``sent_ts`` when :meth:`seal` next needs it (:meth:`_book_fresh`): reading
        it here cost 0.3-0.4 µs a frame, every step, for a figure only a re-send reads."""
        slot = self._kernel_frame
        self._sent_fresh, slot[0] = slot[0], None
        self.kernel_sealed += 1

    def _book_fresh(self) -> None:
        """``sent_ts`` with the stamp of the last fresh frame sent (:meth:`sent_fresh`)."""
        frame, self._sent_fresh = self._sent_fresh, None
        if frame is not None:
            self.sent_ts = max(self.sent_ts, frame_timestamp(frame))

    def seal(self, frame: bytes, now: float) -> bytes:
        """``frame`` as it goes on the wire: signed (a new timestamp each time) or as it is."""
        signing = self.signing
        if signing is None:
            return frame
        words = self.kernel_words
        if words is None:
            if frame[2:3] == _SIGNED_BYTE:     # framed signed, the block zeroed (a signed core's frames)
                return signing.fill_signature(frame, now, self.link_id)
            return signing.sign_frame(hil.with_signed_flag(frame), now, self.link_id)
        self._book_fresh()
        slot = self._kernel_frame
        if slot is not None and slot[0] is frame:   # sent through here: not fresh any more
            slot[0] = None
        if frame[2:3] == _SIGNED_BYTE:
            ts = frame_timestamp(frame)
            if ts > self.sent_ts:              # signed by the kernel that framed it, newer than
                self.sent_ts = ts              # anything sent: it goes as it is
                self.kernel_sealed += 1
                return frame
        else:                                  # framed unsigned (TIMESYNC, forwarded commands)
            frame = hil.with_signed_flag(frame) + _ROOM
        # a zeroed block, or a kernel's frame sent again (a repeated reply, a re-sent state):
        # stamped after everything sent, on the counter the kernel stamps with
        ts = max(int(words[2]) + 1, signing.clock(now))
        words[2] = self.sent_ts = ts
        if slot is not None:                   # a kernel frame not sent yet is older than this now
            slot[0] = None
        return signing.fill_at(frame, ts, self.link_id)

    def as_framed(self, frame: bytes) -> bytes:
        """``frame`` as a core without the key frames it: a block its kernel signed zeroed
        again (the journal's record, which a replay reproduces bit for bit: the signature is
        the link's, its key and clock in no journal)."""
        if self.kernel_words is None or frame[2:3] != _SIGNED_BYTE:
            return frame
        return frame[:-SIGNATURE_LEN] + _ROOM

    def _refuse(self, kind: LinkDrop) -> None:
        self.rejected[kind] += 1
        self.last_drop = kind
        return None

    def counts(self) -> dict[str, int]:
        """Refusals per kind (for the process report's ``rejected``, beside the core's)."""
        return {k.value: v for k, v in self.rejected.items()}

    def report(self) -> dict:
        return {"peer": None if self.peer is None else f"{self.peer[0]}:{self.peer[1]}",
                "bound_by": self.bound_by, "signed": self.signing is not None,
                "key_fingerprint": None if self.signing is None else self.signing.fingerprint,
                "kernel_sealed": self.kernel_sealed,
                "rejected": self.counts(), "rebound_to": [f"{h}:{p}" for h, p in self.rebinds],
                "first_wrong_peer": None if self.first_wrong_peer is None else
                f"{self.first_wrong_peer[0]}:{self.first_wrong_peer[1]}"}
