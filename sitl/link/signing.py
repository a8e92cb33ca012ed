"""MAVLink 2 message signing of the ground-station and HIL links (sans-IO: no clock, no socket, no file).

Follows the MAVLink 2 signing spec (mavlink.io/en/guide/message_signing.html) as ArduPilot
and PX4 implement it:

* A signed frame carries ``incompat_flags`` bit 0 and a 13-byte block after the CRC:
  link_id (1 byte), timestamp (6 bytes, little-endian, 10 µs units since 2015-01-01 00:00
  UTC) and signature = the first 6 bytes of SHA-256(key ‖ frame up to and including the
  timestamp).
* A frame is accepted when its signature is right and its timestamp is newer than the last
  one accepted on its stream (link_id, sysid, compid); a stream not seen before must not be
  more than one minute behind our clock. The signature is checked first, so a forged frame
  never moves a stream's timestamp (pymavlink updates it before checking: one forged frame
  with a future timestamp would lock a genuine client out).
* Outgoing frames are stamped max(last + 1, our clock): strictly increasing per link.

Key formats (the same for a key file and the environment variable): 64 hex digits are the
32-byte key itself; anything else is a passphrase turned into the key as MAVProxy's
``signing key PASSPHRASE`` does, SHA-256 of its bytes. Surrounding whitespace is ignored.

Our clock is the ``now`` the shell passes (its monotonic clock) plus ``unix_offset_s``, which
the shell sets once from the wall clock; this module never reads a clock.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import os
import re
import stat
import sys
from collections.abc import Mapping
from pathlib import Path

from sitl.link.framing import IFLAG_SIGNED, MIN_FRAME_V2, SIGNATURE_LEN, STX_V2

try:
    # CPython's own SHA-256 (C) for the per-frame signatures: in the two lockstep processes,
    # whose caches the other side's step has just run through, OpenSSL's per-call set-up cost
    # more than the hash (measured, perf_counter around the HIL link guard: accept 8.5-10.7
    # -> 5.4-6.3 us, seal 5.0-5.6 -> 4.3-4.7 us). The same SHA-256: tested against pymavlink.
    from _sha256 import sha256 as _frame_sha256
except ImportError:  # pragma: no cover - other Pythons (3.12 names it _sha2)
    try:
        from _sha2 import sha256 as _frame_sha256
    except ImportError:
        _frame_sha256 = hashlib.sha256

__all__ = ["Signing", "Verdict", "SigningKeyError", "parse_key", "fingerprint", "timestamp_of", "frame_timestamp",
           "KEY_ENV", "EPOCH_2015_UNIX_S"]

KEY_ENV = "SAUCER_SITL_SIGNING_KEY"
EPOCH_2015_UNIX_S = 1_420_070_400          # 2015-01-01 00:00:00 UTC [s since 1970]
TICKS_PER_S = 100_000                      # timestamp unit: 10 µs
NEW_STREAM_WINDOW = 60 * TICKS_PER_S       # a new stream may be this far behind our clock [ticks]
KEY_LEN = 32
_HEX_KEY = re.compile(r"[0-9a-fA-F]{64}")
_ROOM = bytes(SIGNATURE_LEN)               # a signature block before it is filled


class SigningKeyError(ValueError):
    """A key source that cannot be used (the message says what to fix, never the key)."""


class Verdict(enum.Enum):
    """Outcome of :meth:`Signing.check`; every value but OK names a drop counter."""

    OK = "ok"
    UNSIGNED = "unsigned"               # MAVLink 1, or MAVLink 2 without the signature block
    BAD_SIGNATURE = "bad_signature"     # signed with another key, or altered
    REPLAYED = "replayed"               # timestamp not newer than the stream's last one
    STALE = "stale"                     # new stream more than a minute behind our clock


def parse_key(text: str, where: str) -> bytes:
    """The 32-byte key of a key file's or the variable's ``text`` (``where`` names it in errors)."""
    s = text.strip()
    if not s:
        raise SigningKeyError(f"{where} is empty: put 64 hex digits (the key) or a passphrase in it")
    if "\n" in s or "\r" in s:
        raise SigningKeyError(f"{where} holds several lines: it must hold one line, "
                              "64 hex digits (the key) or a passphrase")
    if _HEX_KEY.fullmatch(s):
        return bytes.fromhex(s)
    return hashlib.sha256(s.encode("utf-8")).digest()


def looks_like_key(text: str) -> bool:
    """``text`` is 64 hex digits (a key given where a file name was expected)."""
    return _HEX_KEY.fullmatch(text.strip()) is not None


def fingerprint(key: bytes) -> str:
    """A short public name of ``key`` for logs: the first 8 hex digits of SHA-256(key)."""
    return hashlib.sha256(key).hexdigest()[:8]


def timestamp_of(unix_s: float) -> int:
    """Signing timestamp [10 µs since 2015-01-01] of a Unix time [s]."""
    return max(int((unix_s - EPOCH_2015_UNIX_S) * TICKS_PER_S), 0)


def frame_timestamp(frame: bytes) -> int:
    """The timestamp in a signed frame's signature block (6 bytes, little-endian, after the link id)."""
    return int.from_bytes(frame[-12:-6], "little")


class Signing:
    """Verifies incoming frames and signs outgoing ones with one key, on every link."""

    def __init__(self, key: bytes, unix_offset_s: float = 0.0) -> None:
        if len(key) != KEY_LEN:
            raise SigningKeyError(f"a signing key has {KEY_LEN} bytes, not {len(key)}")
        self._key = bytes(key)
        self.unix_offset_s = unix_offset_s      # Unix time = now + unix_offset_s (set by the shell)
        self.fingerprint = fingerprint(self._key)
        self.streams: dict[tuple[int, int, int], int] = {}   # (link_id, sysid, compid) -> last timestamp
        self._sent: dict[int, int] = {}         # link_id -> last timestamp signed (sign_frame)

    def __repr__(self) -> str:
        return f"Signing(fingerprint={self.fingerprint})"

    def clock(self, now: float) -> int:
        """Our signing timestamp at shell time ``now`` [s]."""
        return timestamp_of(now + self.unix_offset_s)

    def check(self, frame: bytes, now: float) -> Verdict:
        """Verdict on one whole frame (CRC already checked); an accepted one advances its stream."""
        if len(frame) < MIN_FRAME_V2 + SIGNATURE_LEN or frame[0] != STX_V2 or not frame[2] & IFLAG_SIGNED:
            return Verdict.UNSIGNED
        expected = _frame_sha256(self._key + frame[:-6]).digest()[:6]
        if not hmac.compare_digest(expected, frame[-6:]):
            return Verdict.BAD_SIGNATURE
        stream = (frame[-SIGNATURE_LEN], frame[5], frame[6])
        ts = frame_timestamp(frame)
        last = self.streams.get(stream)
        if last is not None and ts <= last:
            return Verdict.REPLAYED
        if last is None and ts + NEW_STREAM_WINDOW < self.clock(now):
            return Verdict.STALE
        self.streams[stream] = ts
        return Verdict.OK

    def sign_frame(self, frame: bytes, now: float, link_id: int = 0) -> bytes:
        """``frame`` with its signature block appended, for frames not packed by pymavlink nor
        framed with room for the block (the HIL link's cold frames: TIMESYNC, forwarded
        commands). ``frame`` must already carry IFLAG_SIGNED in its incompat_flags and the CRC
        computed with it (:func:`sitl.link.hil.with_signed_flag`); :meth:`fill_signature`."""
        return self.fill_signature(frame + _ROOM, now, link_id)

    def fill_signature(self, frame: bytes, now: float, link_id: int = 0) -> bytes:
        """``frame`` as the compiled encoders frame it for a signed link (IFLAG_SIGNED set and
        under the CRC, then the 13-byte block zeroed: :func:`sitl.link.codec._finish_frame`)
        with its block filled: link id, timestamp, and the signature, SHA-256(key ‖ frame up to
        the timestamp)[:6], one hash call; nothing re-framed. The timestamp is
        max(last + 1, our clock) per ``link_id``, as :meth:`stamp` gives pymavlink.

        Per frame on the hot path: :meth:`clock` inlined, one concatenation for the hash's
        input and one for the frame (a hasher copied from a key-primed one, or the block
        written into a bytearray through a memoryview, measured no faster: more calls)."""
        ts = self._sent.get(link_id, -1) + 1
        clock = int((now + self.unix_offset_s - EPOCH_2015_UNIX_S) * TICKS_PER_S)   # self.clock(now)
        if clock > ts:
            ts = clock
        self._sent[link_id] = ts
        return self.fill_at(frame, ts, link_id)

    def fill_at(self, frame: bytes, ts: int, link_id: int = 0) -> bytes:
        """``frame`` (framed signed, its block zeroed or to be replaced) with its block filled
        at timestamp ``ts``: the stamp is the caller's (:meth:`fill_signature`; a HIL link guard
        sharing its counter with a kernel that signs, :meth:`sitl.link.hil_link.HilLinkGuard.attach_core`)."""
        # link id and timestamp as one little-endian 7-byte number: per frame, one int op
        head = frame[:-SIGNATURE_LEN] + (ts << 8 | (link_id & 0xFF)).to_bytes(7, "little")
        return head + _frame_sha256(self._key + head).digest()[:6]

    def key_bytes(self) -> bytes:
        """The key, for a compiled kernel that signs with it (never for a log or a message)."""
        return self._key

    def setup_encoder(self, encoder, link_id: int) -> None:
        """Make a pymavlink ``MAVLink`` encoder sign what it packs as ``link_id``."""
        encoder.signing.secret_key = self._key
        encoder.signing.link_id = link_id & 0xFF
        encoder.signing.sign_outgoing = True

    def stamp(self, encoder, now: float | None) -> None:
        """Before packing: the encoder's next timestamp is at least our clock (it adds 1 per frame)."""
        if now is not None:
            encoder.signing.timestamp = max(encoder.signing.timestamp, self.clock(now))


# -- key files (the shells' edge: these read a file or a pipe; everything above reads nothing) --
# Moved from autopilot/process.py (issue 23): the key's sources live with the key's format.

def load_signing_key(path: str | None, environ: Mapping[str, str] = os.environ) -> tuple[bytes, str] | None:
    """(key, source) from a key file or ``$SAUCER_SITL_SIGNING_KEY`` (one line: 64 hex digits or a
    passphrase, :func:`parse_key`), None when neither is given. Raises SigningKeyError saying
    what to fix; never puts the key in a message."""
    env = environ.get(KEY_ENV)
    if path is not None and env is not None:
        raise SigningKeyError(f"both --signing-key-file and ${KEY_ENV} are set: use one of them")
    if env is not None:
        return parse_key(env, f"${KEY_ENV}"), f"${KEY_ENV}"
    if path is None:
        return None
    return read_key_file(path, "--signing-key-file"), f"file {path}"


def read_key_file(path: str, option: str) -> bytes:
    """The 32-byte key in the file ``path`` given as ``option`` (the formats of
    :func:`parse_key`); warns when others may read it. Raises SigningKeyError saying what
    to fix; never puts the key in a message."""
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode):
            raise SigningKeyError(f"signing key file {path} is not a regular file")
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        if looks_like_key(path):   # the key itself given as the path: do not echo it
            raise SigningKeyError(f"{option} takes the path of a file holding the key, not the key "
                                  "(never put the key on the command line)") from None
        raise SigningKeyError(f"signing key file {path}: {exc.strerror}; give a readable file holding "
                              "64 hex digits or a passphrase") from None
    except UnicodeDecodeError:
        raise SigningKeyError(f"signing key file {path} is not UTF-8 text: write the key as 64 hex "
                              "digits or a passphrase") from None
    key = parse_key(text, f"signing key file {path}")
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        print(f"warning: signing key file {path} is readable by others (chmod 600 it)", file=sys.stderr)
    return key


def read_key_fd(fd: int) -> bytes:
    """The HIL link's key from an inherited pipe (the launcher's hand-off: the key is on no
    command line, in no environment and in no file); reads to end of file and closes ``fd``."""
    chunks = []
    try:
        while chunk := os.read(fd, 4096):
            chunks.append(chunk)
    except OSError as exc:
        raise SigningKeyError(f"--hil-key-fd {fd}: {exc.strerror} (a pipe the launcher passes)") from None
    finally:
        try:
            os.close(fd)
        except OSError:
            pass
    try:
        return parse_key(b"".join(chunks).decode("ascii"), f"--hil-key-fd {fd}")
    except UnicodeDecodeError:
        raise SigningKeyError(f"--hil-key-fd {fd} did not carry a key in hex") from None


__all__ += ["load_signing_key", "read_key_file", "read_key_fd"]
