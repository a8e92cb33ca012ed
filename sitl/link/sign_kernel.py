"""The MAVLink 2 signature inside the compiled kernels: SHA-256(key ‖ frame)[:6] (sans-IO).

:func:`seal_into` fills the 13-byte block of a frame the compiled encoders framed signed
(:func:`sitl.link.codec._finish_frame` leaves it zeroed) in the same compiled call that
framed it: link id, timestamp max(last + 1, clock) and the signature, the block
:meth:`sitl.link.signing.Signing.fill_signature` writes, byte for byte. The key and the
stamps are a core's ``SIG_WORDS`` int64 words (:func:`sig_words`), the last ones of the array
its step kernel already takes; a link id below 0 means no key: the block stays zeroed for
the link guard to fill in Python.

SHA-256 here is the x86 SHA extensions' (``llvm.x86.sha256rnds2``/``msg1``/``msg2``, Intel's
instruction sequence) where the CPU has them (``HAS_SHA_NI``, from LLVM's host features;
numba's cache keys kernels on the CPU's features, so a cache is never loaded on a CPU it does
not fit), else FIPS 180-4's loop compiled plainly. Both equal hashlib's
(tests/test_sign_kernel.py).

:func:`verify_frame` is :meth:`sitl.link.signing.Signing.check` for the one stream a guard
attached to its core follows (:meth:`sitl.link.hil_link.HilLinkGuard.attach_core`), in one
compiled call; any other stream, or a first frame, the guard checks in Python.

Why (issue 20, signed within 1.1x of unsigned): in memory, the two cores through two guards
(docs/performance.md § HIL link signing), signing added 12.4 us a step with the hashes called
from Python and 4.6 us with them here; a signature of a 2-block frame costs 0.24 us
(SHA-NI; 0.97 us the plain loop), the compiled check through its entry point 0.73 us against
2.6 us for Signing.check. The hash works in scratch words after the key (SCRATCH_WORDS, in a
core's signing words, which the guard's check shares) and allocates nothing: about 1 us a
lockstep step shorter in flight (0.6-1.2 us, six flights toggling it every 500 steps).
"""

from __future__ import annotations

import llvmlite.binding as _llvm
import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from sitl.link.framing import FRAME_MAX, SIGNATURE_LEN

# FIPS 180-4 4.2.2 and 5.3.3
K = [0x428a2f98, 0x71374491, 0xb5c0fbcf, 0xe9b5dba5, 0x3956c25b, 0x59f111f1, 0x923f82a4, 0xab1c5ed5,
     0xd807aa98, 0x12835b01, 0x243185be, 0x550c7dc3, 0x72be5d74, 0x80deb1fe, 0x9bdc06a7, 0xc19bf174,
     0xe49b69c1, 0xefbe4786, 0x0fc19dc6, 0x240ca1cc, 0x2de92c6f, 0x4a7484aa, 0x5cb0a9dc, 0x76f988da,
     0x983e5152, 0xa831c66d, 0xb00327c8, 0xbf597fc7, 0xc6e00bf3, 0xd5a79147, 0x06ca6351, 0x14292967,
     0x27b70a85, 0x2e1b2138, 0x4d2c6dfc, 0x53380d13, 0x650a7354, 0x766a0abb, 0x81c2c92e, 0x92722c85,
     0xa2bfe8a1, 0xa81a664b, 0xc24b8b70, 0xc76c51a3, 0xd192e819, 0xd6990624, 0xf40e3585, 0x106aa070,
     0x19a4c116, 0x1e376c08, 0x2748774c, 0x34b0bcb5, 0x391c0cb3, 0x4ed8aa4a, 0x5b9cca4f, 0x682e6ff3,
     0x748f82ee, 0x78a5636f, 0x84c87814, 0x8cc70208, 0x90befffa, 0xa4506ceb, 0xbef9a3f7, 0xc67178f2]
K_ARR = np.array(K, np.uint32)
H0 = np.array([0x6a09e667, 0xbb67ae85, 0x3c6ef372, 0xa54ff53a, 0x510e527f, 0x9b05688c, 0x1f83d9ab, 0x5be0cd19],
              np.uint32)
try:
    HAS_SHA_NI = bool(_llvm.get_host_cpu_features().get("sha", False))
except RuntimeError:        # LLVM cannot list this host's features: the plain loop
    HAS_SHA_NI = False

#: Room for a hash with nothing allocated (:func:`signature_in`), at the end of a core's
#: signing words: the padded key ‖ frame, 5 blocks (the longest
#: MAVLink 2 frame signs 274 bytes: 32 + 274 + 9 < 320), then the state (8 uint32).
SCRATCH_BLOCKS = 5
SCRATCH_WORDS = SCRATCH_BLOCKS * 8 + 4
assert 32 + FRAME_MAX - 6 + 9 <= SCRATCH_BLOCKS * 64
#: The signing words at the end of a core's int64 array: link id (< 0: no key here), the
#: clock [10 µs ticks, which :func:`verify_frame` sets as each datagram is accepted], the last
#: timestamp stamped, the key as four little-endian words; then what the link guard's check
#: follows: the peer's stream, link id << 16 | system id << 8 | component id (-1: none yet),
#: and that stream's last timestamp; then the hash's scratch (shared: one call at a time).
SIG_LINK, SIG_CLOCK, SIG_LAST, SIG_KEY, SIG_RX_STREAM, SIG_RX_LAST, SIG_SCRATCH = 0, 1, 2, 3, 7, 8, 9
SIG_WORDS = SIG_SCRATCH + SCRATCH_WORDS


def sig_words(key: bytes | None, link_id: int = 0) -> np.ndarray:
    """The ``SIG_WORDS`` words for ``key`` (None: none, the guard fills the block), following
    no stream yet."""
    w = np.zeros(SIG_WORDS, np.int64)
    w[SIG_LINK], w[SIG_LAST] = (-1, -1) if key is None else (link_id & 0xFF, -1)
    w[SIG_RX_STREAM] = w[SIG_RX_LAST] = -1
    if key is not None:
        w[SIG_KEY:SIG_KEY + 4] = np.frombuffer(bytes(key), np.int64)
    return w


I32 = ir.IntType(32)
V4 = ir.VectorType(I32, 4)


def I32C(v):
    return ir.Constant(I32, v)

def _vec(vals):
    return ir.Constant(V4, [ir.Constant(I32, v) for v in vals])

def _shuf(builder, a, b, idx):
    return builder.shuffle_vector(a, b, ir.Constant(ir.VectorType(I32, 4), [ir.Constant(I32, i) for i in idx]))

def _shuffle_epi32(builder, x, imm):
    return _shuf(builder, x, x, [(imm >> (2 * i)) & 3 for i in range(4)])

def _alignr(builder, a, b, nbytes):      # _mm_alignr_epi8(a, b, n): (b ‖ a) >> n bytes
    s = nbytes // 4
    return _shuf(builder, b, a, [s + i for i in range(4)])

@intrinsic
def _compress_ni(typingctx, state, buf, off):
    """state (uint32[8], in place) ← one SHA-256 block compression of buf[off:off+64], with
    the SHA extensions (Intel's sequence: state as ABEF/CDGH, four rounds per group)."""
    sig = types.void(state, buf, off)

    def codegen(context, builder, signature, args):
        st_arr, bf_arr, offv = args
        st = cgutils.create_struct_proxy(signature.args[0])(context, builder, value=st_arr).data
        bf = cgutils.create_struct_proxy(signature.args[1])(context, builder, value=bf_arr).data
        mod = builder.module
        rnds2 = cgutils.get_or_insert_function(mod, ir.FunctionType(V4, [V4, V4, V4]), "llvm.x86.sha256rnds2")
        msg1 = cgutils.get_or_insert_function(mod, ir.FunctionType(V4, [V4, V4]), "llvm.x86.sha256msg1")
        msg2 = cgutils.get_or_insert_function(mod, ir.FunctionType(V4, [V4, V4]), "llvm.x86.sha256msg2")
        bswap = cgutils.get_or_insert_function(mod, ir.FunctionType(V4, [V4]), "llvm.bswap.v4i32")
        vp = V4.as_pointer()
        sp = builder.bitcast(st, vp)
        lo = builder.load(sp, align=4)
        hi = builder.load(builder.gep(sp, [I32C(1)]), align=4)
        tmp = _shuffle_epi32(builder, lo, 0xB1)            # CDAB
        hi = _shuffle_epi32(builder, hi, 0x1B)             # EFGH
        s0 = _alignr(builder, tmp, hi, 8)                  # ABEF
        s1 = _shuf(builder, hi, tmp, [0, 1, 6, 7])         # CDGH (blend 0xF0)
        abef, cdgh = s0, s1
        base = builder.gep(bf, [offv])
        w = []
        for g in range(16):
            if g < 4:
                p = builder.bitcast(builder.gep(base, [ir.Constant(ir.IntType(64), 16 * g)]), vp)
                wg = builder.call(bswap, [builder.load(p, align=1)])
            else:
                t = builder.call(msg1, [w[g - 4], w[g - 3]])
                t = builder.add(t, _alignr(builder, w[g - 1], w[g - 2], 4))
                wg = builder.call(msg2, [t, w[g - 1]])
            w.append(wg)
            m = builder.add(wg, _vec(K[4 * g:4 * g + 4]))
            s1 = builder.call(rnds2, [s1, s0, m])
            m = _shuffle_epi32(builder, m, 0x0E)
            s0 = builder.call(rnds2, [s0, s1, m])
        s0 = builder.add(s0, abef)
        s1 = builder.add(s1, cdgh)
        tmp = _shuffle_epi32(builder, s0, 0x1B)            # FEBA
        s1 = _shuffle_epi32(builder, s1, 0xB1)             # DCHG
        lo = _shuf(builder, tmp, s1, [0, 1, 6, 7])         # DCBA
        hi = _alignr(builder, s1, tmp, 8)                  # HGFE
        builder.store(lo, sp, align=4)
        builder.store(hi, builder.gep(sp, [I32C(1)]), align=4)
        return context.get_dummy_value()
    return sig, codegen


@njit(inline="always")
def _rotr(x, n):
    return np.uint32(((x >> np.uint32(n)) | (x << np.uint32(32 - n))) & np.uint32(0xFFFFFFFF))

@njit(cache=True)
def _compress_portable(h, blk, off):
    """h (uint32[8], in place) ← one block compression of blk[off:off+64] (FIPS 180-4 6.2.2)."""
    w = np.empty(64, np.uint32)
    for t in range(16):
        j = off + 4 * t
        w[t] = ((np.uint32(blk[j]) << np.uint32(24)) | (np.uint32(blk[j + 1]) << np.uint32(16))
                | (np.uint32(blk[j + 2]) << np.uint32(8)) | np.uint32(blk[j + 3]))
    for t in range(16, 64):
        x = w[t - 15]
        y = w[t - 2]
        s0 = _rotr(x, 7) ^ _rotr(x, 18) ^ (x >> np.uint32(3))
        s1 = _rotr(y, 17) ^ _rotr(y, 19) ^ (y >> np.uint32(10))
        w[t] = np.uint32((w[t-16] + s0 + w[t-7] + s1) & 0xFFFFFFFF)
    a, b, c, d, e, f, g, hh = h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7]
    for t in range(64):
        S1 = _rotr(e, 6) ^ _rotr(e, 11) ^ _rotr(e, 25)
        ch = np.uint32((e & f) ^ (~e & g) & 0xFFFFFFFF)
        t1 = np.uint32((hh + S1 + ch + K_ARR[t] + w[t]) & 0xFFFFFFFF)
        S0 = _rotr(a, 2) ^ _rotr(a, 13) ^ _rotr(a, 22)
        mj = (a & b) ^ (a & c) ^ (b & c)
        t2 = np.uint32((S0 + mj) & 0xFFFFFFFF)
        hh, g, f, e = g, f, e, np.uint32((d + t1) & 0xFFFFFFFF)
        d, c, b, a = c, b, a, np.uint32((t1 + t2) & 0xFFFFFFFF)
    h[0] += a
    h[1] += b
    h[2] += c
    h[3] += d
    h[4] += e
    h[5] += f
    h[6] += g
    h[7] += hh



_compress_block = _compress_ni if HAS_SHA_NI else _compress_portable


@njit(inline="always")
def _hash_in(words, key_at, scratch_at, frame, n):
    """SHA-256(key ‖ frame[:n]), ``n`` ≤ FRAME_MAX - 6, with the key the four little-endian
    int64 words at ``words[key_at]`` and the SCRATCH_WORDS at ``words[scratch_at]`` for the
    padded message and the state, which it returns (uint32[8], a view): nothing allocated
    (FIPS 180-4 5.1.1; an allocation a hash cost 0.2-0.3 us a check, and about 1 us a
    lockstep step in flight, docs/performance.md)."""
    total = 32 + n
    nblk = (total + 9 + 63) // 64
    blk = words[scratch_at:scratch_at + SCRATCH_BLOCKS * 8].view(np.uint8)
    h = words[scratch_at + SCRATCH_BLOCKS * 8:scratch_at + SCRATCH_WORDS].view(np.uint32)
    key = words[key_at:key_at + 4].view(np.uint8)
    for i in range(32):
        blk[i] = key[i]
    for i in range(n):                 # (a loop: frame may be bytes, which numba cannot slice-assign)
        blk[32 + i] = frame[i]
    blk[total] = 0x80
    for i in range(total + 1, nblk * 64 - 8):
        blk[i] = 0
    bits = total * 8
    for i in range(8):
        blk[nblk * 64 - 1 - i] = (bits >> (8 * i)) & 0xFF
    for i in range(8):
        h[i] = H0[i]
    for b in range(nblk):
        _compress_block(h, blk, b * 64)
    return h


@njit(cache=True)
def signature_in(words, key_at, scratch_at, frame, n, out, at):
    """out[at:at+6] = SHA-256(key ‖ frame[:n])[:6], the MAVLink 2 signature (:func:`_hash_in`)."""
    h = _hash_in(words, key_at, scratch_at, frame, n)
    for i in range(6):
        out[at + i] = (h[i // 4] >> np.uint32(24 - 8 * (i % 4))) & np.uint32(0xFF)


@njit(cache=True)
def seal_into(buf, n, words):
    """Fill the zeroed signature block ending ``buf[:n]`` (a frame framed signed) with the key
    in the last SIG_WORDS of ``words``; returns the timestamp stamped, or -1 (no key: the
    block stays zeroed)."""
    if words.size < SIG_WORDS or n > FRAME_MAX:     # no signing words (or no frame): the guard's
        return -1
    sig = words[words.size - SIG_WORDS:]
    link = sig[SIG_LINK]
    if link < 0:
        return -1
    ts = max(sig[SIG_LAST] + 1, sig[SIG_CLOCK])
    sig[SIG_LAST] = ts
    at = n - SIGNATURE_LEN
    buf[at] = link
    for i in range(6):
        buf[at + 1 + i] = (ts >> (8 * i)) & 0xFF
    signature_in(sig, SIG_KEY, SIG_SCRATCH, buf, n - 6, buf, n - 6)
    return ts


#: :func:`verify_frame`'s codes; OTHER_STREAM: a stream it does not follow (the guard decides).
V_OK, V_UNSIGNED, V_BAD_SIGNATURE, V_OTHER_STREAM, V_REPLAYED = 0, 1, 2, 3, 4


@njit(cache=True)
def verify_frame(words, frame, clock):
    """Set the clock word to ``clock`` [ticks, truncated], then
    :meth:`sitl.link.signing.Signing.check` for the one stream the signing words ``words``
    follow, compiled: a frame (CRC checked) is V_UNSIGNED (no block), V_BAD_SIGNATURE,
    V_OTHER_STREAM, V_REPLAYED (its timestamp not newer than the stream's last) or V_OK (the
    stream's last timestamp advanced); a datagram longer than one frame is V_OTHER_STREAM, for
    Python's check. (The clock in the same call: a store from Python cost 0.5-0.8 us a step.)"""
    if words.size < SIG_WORDS:
        return V_OTHER_STREAM
    rx = words[words.size - SIG_WORDS:]
    rx[SIG_CLOCK] = np.int64(clock)
    n = len(frame)
    if n < 12 + 13 or frame[0] != 0xFD or (frame[2] & 1) == 0:
        return V_UNSIGNED
    if n > FRAME_MAX:
        return V_OTHER_STREAM
    h = _hash_in(rx, SIG_KEY, SIG_SCRATCH, frame, n - 6)
    for i in range(6):
        if ((h[i // 4] >> np.uint32(24 - 8 * (i % 4))) & np.uint32(0xFF)) != frame[n - 6 + i]:
            return V_BAD_SIGNATURE
    stream = (np.int64(frame[n - 13]) << 16) | (np.int64(frame[5]) << 8) | np.int64(frame[6])
    if stream != rx[SIG_RX_STREAM]:
        return V_OTHER_STREAM
    ts = np.int64(0)
    for i in range(6):
        ts |= np.int64(frame[n - 12 + i]) << (8 * i)
    if ts <= rx[SIG_RX_LAST]:
        return V_REPLAYED
    rx[SIG_RX_LAST] = ts
    return V_OK


__all__ = ["HAS_SHA_NI", "SIG_WORDS", "V_OK", "V_OTHER_STREAM", "seal_into",
           "sig_words", "signature_in", "verify_frame"]
