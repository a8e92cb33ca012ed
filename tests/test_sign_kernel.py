"""The compiled MAVLink 2 signature (sitl/link/sign_kernel.py) equals hashlib's and Signing's."""
import hashlib
import os

import numpy as np
import pytest

from sitl.link import sign_kernel
from sitl.link.framing import FRAME_MAX
from sitl.link.sign_kernel import SIG_KEY, SIG_SCRATCH, SIG_WORDS, sig_words, signature_in


@pytest.mark.parametrize("n", list(range(0, 140)) + [FRAME_MAX - 7, FRAME_MAX - 6])
def test_the_compiled_signature_is_sha256s_in_its_scratch_words(n):
    # up to the longest frame's signed bytes, hashed in the words' scratch (nothing allocated)
    key = os.urandom(32)
    msg = os.urandom(n)
    m = np.frombuffer(msg, np.uint8) if n else np.zeros(0, np.uint8)
    want = hashlib.sha256(key + msg).digest()[:6]
    words = np.concatenate([np.full(3, 7), sig_words(key), np.full(2, 7)])   # the words beside stay as they are
    words[3 + SIG_SCRATCH:3 + SIG_WORDS] = -1      # what a longer frame's hash may have left there
    out = np.zeros(8, np.uint8)
    signature_in(words, 3 + SIG_KEY, 3 + SIG_SCRATCH, m, n, out, 2)
    assert out[2:].tobytes() == want
    assert (words[:3] == 7).all() and (words[3 + SIG_WORDS:] == 7).all()


@pytest.mark.parametrize("n", [0, 23, 24, 31, 32, 87, 88, 1000])
def test_the_plain_loop_of_cpus_without_sha_extensions_is_sha256(n):
    # run on every CPU (on one with SHA-NI the kernels use the extensions instead)
    key, msg = os.urandom(32), os.urandom(n)
    total = 32 + n
    blk = np.frombuffer(key + msg + b"\x80" + bytes((55 - total) % 64) + (total * 8).to_bytes(8, "big"), np.uint8)
    h = sign_kernel.H0.copy()
    for off in range(0, blk.size, 64):
        sign_kernel._compress_portable(h, blk, off)
    assert h.astype(">u4").tobytes() == hashlib.sha256(key + msg).digest()


def test_a_frame_sealed_in_a_kernel_is_the_frame_signing_fills_byte_for_byte():
    from sitl.link import hil
    from sitl.link.signing import Signing, Verdict

    key = os.urandom(32)
    room = hil.encode_hil_actuator_controls(123456, np.linspace(-1, 1, 16), 1, 1, 7, 1, 1)
    room = hil.with_signed_flag(room) + bytes(13)
    signing = Signing(key, unix_offset_s=1.7e9)
    now = 5.0
    want = signing.fill_signature(room, now, link_id=3)
    words = np.concatenate([np.arange(5), sign_kernel.sig_words(key, 3)])
    words[-sign_kernel.SIG_WORDS + 1] = signing.clock(now)       # SIG_CLOCK
    buf = np.frombuffer(room, np.uint8).copy()
    ts = sign_kernel.seal_into(buf, buf.size, words)
    assert buf.tobytes() == want
    assert ts == int.from_bytes(want[-12:-6], "little")
    assert Signing(key, unix_offset_s=1.7e9).check(want, now) is Verdict.OK
    # the next one is stamped later even when the clock has not moved (strictly increasing)
    assert sign_kernel.seal_into(buf, buf.size, words) == ts + 1
    # no key: the block stays zeroed, for the link guard
    plain = np.frombuffer(room, np.uint8).copy()
    assert sign_kernel.seal_into(plain, plain.size, sign_kernel.sig_words(None)) == -1
    assert plain.tobytes() == room
    # words too few to hold signing words (a caller's mistake): nothing signed, nothing written past them
    few = np.zeros(sign_kernel.SIG_WORDS - 1, np.int64)
    assert sign_kernel.seal_into(plain, plain.size, few) == -1
    assert plain.tobytes() == room and not few.any()


def test_the_compiled_check_gives_signings_verdicts_for_the_stream_it_follows():
    from sitl.link import hil
    from sitl.link.signing import Signing

    key = os.urandom(32)
    signing = Signing(key, unix_offset_s=1.7e9)
    room = hil.with_signed_flag(hil.encode_hil_actuator_controls(1, np.zeros(16), 1, 1, 7, 1, 1)) + bytes(13)
    a, b = signing.fill_signature(room, 5.0, link_id=3), signing.fill_signature(room, 5.0, link_id=3)
    rx = sign_kernel.sig_words(key, 5)      # a core's signing words, which the check shares
    v = sign_kernel.verify_frame
    assert v(rx, a, 12.9) == sign_kernel.V_OTHER_STREAM         # follows none yet
    assert rx[sign_kernel.SIG_CLOCK] == 12                      # the clock set, truncated, whatever the frame
    rx[sign_kernel.SIG_RX_STREAM] = 3 << 16 | a[5] << 8 | a[6]
    assert v(rx, a, 0.0) == sign_kernel.V_OK
    assert rx[sign_kernel.SIG_RX_LAST] == int.from_bytes(a[-12:-6], "little")
    assert v(rx, a, 0.0) == sign_kernel.V_REPLAYED              # not newer
    assert v(rx, b, 0.0) == sign_kernel.V_OK                    # newer
    assert v(rx, hil.encode_hil_actuator_controls(1, np.zeros(16), 1, 1, 7, 1, 1), 0.0) == sign_kernel.V_UNSIGNED
    assert v(rx, b[:20], 0.0) == sign_kernel.V_UNSIGNED          # too short for a block
    for i in range(len(b)):                 # any bit altered, the signature or what it covers
        bad = bytearray(b)
        bad[i] ^= 0x10
        assert v(rx, bytes(bad), 0.0) != sign_kernel.V_OK, i
    other = Signing(os.urandom(32), unix_offset_s=1.7e9).fill_signature(room, 9.0, link_id=3)
    assert v(rx, other, 0.0) == sign_kernel.V_BAD_SIGNATURE
    # the stamps the core's kernel signs with are the check's neighbours, never touched by it
    assert (rx[sign_kernel.SIG_LINK], rx[sign_kernel.SIG_LAST]) == (5, -1)
    before = rx.copy()                      # longer than any frame: Python's check decides, nothing written
    assert v(rx, b + bytes(FRAME_MAX), 0.0) == sign_kernel.V_OTHER_STREAM
    assert (rx == before).all()
    assert v(rx[:-1].copy(), b, 0.0) == sign_kernel.V_OTHER_STREAM   # too few words
