"""The byte-stream receive path (:mod:`sitl.link.stream`): known answers, then the fuzz acceptance
of issue 12 on real traffic.

The traffic is recorded from the two cores flying each other in memory in real-time mode
(HIL_STATE, HIL_ACTUATOR_CONTROLS and the TIMESYNC requests and answers, exactly the bytes
the cores produce), re-packed by pymavlink as signed MAVLink 2 (with :mod:`sitl.link.signing`'s
key set-up) and as MAVLink 1. The fuzz oracle is the construction: each stream is built from
known frames and known mutations, so the frames that must come out, the bytes that must be
garbage and the number of start bytes that must be judged as drops are known before the
parser runs. A mutated frame is expected back only if a reference check written here (whole
frame, header rules, the dialect's CRC_EXTRA) still finds it valid (a flip inside a
signature block: the parser does not check signatures).
"""

from __future__ import annotations

import dataclasses
import random

import numpy as np
import pytest
from conftest import took
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v10 import common as m1
from pymavlink.dialects.v20 import common as m2

from autopilot.controller import ControllerParams
from autopilot.core import AutopilotCore
from sitl import scenario
from sitl.flight import in_process
from sitl.link import hil
from sitl.link.signing import Signing
from sitl.link.stream import COUNTERS, FRAME_MAX, StreamParser
from sitl.simulator import SimulatorCore

STARTS = (m2.PROTOCOL_MARKER_V1, m2.PROTOCOL_MARKER_V2)
DROPS = ("bad_crc", "bad_length", "unknown_msgid", "truncated")
KEY = bytes(range(32))


# ---------------------------------------------------------------- real traffic

def record_flight(seconds: float) -> tuple[list[bytes], list[bytes]]:
    """(frames to the autopilot, frames to the simulator) of a real-time flight of the two cores
    in memory, in the order each side sends them: states and TIMESYNC answers one way, controls
    and TIMESYNC requests the other."""
    sc = dataclasses.replace(scenario.load(), duration_s=seconds)
    sim = SimulatorCore(sc, lockstep=False)
    ap = AutopilotCore(ControllerParams(), sc, lockstep=False)
    to_ap, to_sim = [], []
    for k in range(sc.steps):
        now_s = k * sc.period_us * 1e-6
        state = sim.state_frame()
        to_ap.append(state)
        reply = ap.receive(state, now_s)
        for d in ap.datagrams_to_send() + ([reply] if reply is not None else []):
            to_sim.append(d)
            sim.receive(d, k * sc.period_us * 1000)
            for answer in sim.datagrams_to_send():
                to_ap.append(answer)
                ap.receive(answer, now_s)
        sim.advance_holding()
    return to_ap, to_sim


def repack(frames: list[bytes], signed: bool = False, v1: bool = False) -> list[bytes]:
    """The same messages (same seq, sysid, compid) packed by pymavlink, signed or as MAVLink 1."""
    rx, tx = m2.MAVLink(None), m2.MAVLink(None)
    if signed:
        Signing(KEY).setup_encoder(tx, 0)
        tx.signing.timestamp = 500_000_000_000
    out = []
    for f in frames:
        (msg,) = rx.parse_buffer(f)
        tx.seq, tx.srcSystem, tx.srcComponent = msg.get_seq(), msg.get_srcSystem(), msg.get_srcComponent()
        out.append(bytes(msg.pack(tx, force_mavlink1=v1)))
    return out


@pytest.fixture(scope="module")
def traffic():
    to_ap, to_sim = record_flight(3.0)
    assert {f[7] for f in to_ap} == {hil.HIL_STATE.msgid, hil.TIMESYNC.msgid}
    assert {f[7] for f in to_sim} == {hil.HIL_ACTUATOR_CONTROLS.msgid, hil.TIMESYNC.msgid}
    plain = to_ap + to_sim
    assert repack(plain[:50]) == plain[:50]           # pymavlink packs what the cores send
    signed, v1 = repack(plain, signed=True), repack(plain, v1=True)
    assert all(f[2] & m2.MAVLINK_IFLAG_SIGNED and len(f) == len(g) + 13 for f, g in zip(signed, plain, strict=True))
    parser = m1.MAVLink(None)
    assert [m.get_msgId() for f in v1[:50] for m in parser.parse_buffer(f)] == [f[7] for f in plain[:50]]
    return {"to_ap": to_ap, "to_sim": to_sim, "plain": plain, "signed": signed, "v1": v1}


# ---------------------------------------------------------------- reference check

_TABLE = {i: (c.crc_extra, c.unpacker.size) for i, c in m2.mavlink_map.items()}


def valid(f: bytes) -> bool:
    """``f`` is exactly one complete, CRC-valid MAVLink 1 or 2 frame of the dialect."""
    if len(f) < 8 or f[0] not in STARTS:
        return False
    if f[0] == m2.PROTOCOL_MARKER_V2:
        if len(f) < 12 or f[2] & ~m2.MAVLINK_IFLAG_SIGNED or f[1] == 0:
            return False
        head, msgid = 10, f[7] | f[8] << 8 | f[9] << 16
        total = 12 + f[1] + (13 if f[2] & m2.MAVLINK_IFLAG_SIGNED else 0)
    else:
        head, msgid, total = 6, f[5], 8 + f[1]
    if msgid not in _TABLE or len(f) != total or f[1] > _TABLE[msgid][1]:
        return False
    c = head + f[1]
    return hil.x25_crc(f[1:c] + bytes((_TABLE[msgid][0],))) == f[c] | f[c + 1] << 8


def starts(b: bytes) -> int:
    return b.count(STARTS[0]) + b.count(STARTS[1])


def feed_all(p: StreamParser, chunks) -> list[bytes]:
    return [f for c in chunks for f in p.feed(c)]


# ---------------------------------------------------------------- known answers

def test_one_frame_and_every_split(traffic):
    for f in (traffic["to_ap"][0], traffic["to_sim"][0], traffic["signed"][1], traffic["v1"][2]):
        p = StreamParser()
        assert p.feed(f) == [f] and p.buffered == 0
        assert p.counters()["frames"] == 1 and p.counters()["garbage_bytes"] == 0
        for k in range(1, len(f)):                        # split at every byte
            p = StreamParser()
            assert p.feed(f[:k]) == [] and p.buffered == k
            assert p.feed(f[k:]) == [f] and p.buffered == 0
        p = StreamParser()
        assert feed_all(p, [f[i:i + 1] for i in range(len(f))]) == [f]   # a byte per read
        assert p.counters() == {**dict.fromkeys(COUNTERS, 0), "frames": 1, "mavlink1": int(f[0] == 0xFE),
                                "signed": int(f[0] == 0xFD and f[2] & 1)}


def test_glued_frames_all_returned_in_order(traffic):
    fs = traffic["to_ap"][:5] + traffic["to_sim"][:5] + traffic["signed"][:3] + traffic["v1"][:3]
    p = StreamParser()
    assert p.feed(b"".join(fs)) == fs
    c = p.counters()
    assert (c["frames"], c["signed"], c["mavlink1"], c["garbage_bytes"]) == (16, 3, 3, 0)


def test_signed_frame_waits_for_its_signature_block(traffic):
    f = traffic["signed"][0]
    p = StreamParser()
    assert p.feed(f[:-13]) == []                          # header, payload and CRC, no signature yet
    assert p.feed(f[-13:-1]) == [] and p.feed(f[-1:]) == [f]


def test_v1_frames_pass_and_are_counted(traffic):
    fs = traffic["v1"][:4]
    p = StreamParser()
    assert p.feed(b"".join(fs)) == fs and p.counters()["mavlink1"] == 4


def test_noise_with_start_bytes_is_skipped(traffic):
    f = traffic["to_ap"][0]
    noise = bytes((0x00, 0xFD, 0x13, 0xFE, 0xFE, 0x55, 0xFD, 0x01, 0x02))
    p = StreamParser()
    assert p.feed(noise + f + noise[:3]) == [f]
    c = p.counters()
    # the noise before the frame is garbage, each of its start bytes judged once; of the tail,
    # 0x00 is garbage and 0xFD 0x13 (a header not complete yet) is held
    assert p.buffered == 2 and c["garbage_bytes"] == len(noise) + 1
    assert sum(c[k] for k in DROPS) == starts(noise)


def test_incomplete_noise_header_never_holds_a_complete_frame(traffic):
    """Liveness: a noise 0xFD whose header claims a long payload of a real message (here 255
    bytes of ENCAPSULATED_DATA, #131) would hold the frame behind it until 280 bytes came; in
    lockstep the sender waits for the answer to that frame: a deadlock. It comes out at once."""
    f = traffic["to_ap"][0]
    fake = bytes((0xFD, 255, 0, 0, 7, 1, 1, 131, 0, 0)) + b"\x11" * 20
    p = StreamParser()
    assert p.feed(fake) == []                             # might be a frame: kept
    assert p.feed(f) == [f] and p.buffered == 0
    c = p.counters()
    assert c["truncated"] == 1 and c["garbage_bytes"] == len(fake)
    # split: still out the moment its last byte arrives
    p = StreamParser()
    assert feed_all(p, [fake + f[:30], f[30:-1]]) == [] and p.feed(f[-1:]) == [f]


def test_truncated_frame_followed_by_a_clean_one(traffic):
    ctrl = next(f for f in traffic["signed"] if len(f) == 106)
    ts = next(f for f in traffic["to_sim"] if f[7] == hil.TIMESYNC.msgid)
    p = StreamParser()                                    # cut short, the next frame within its extent
    assert p.feed(ctrl[:10] + ts) == [ts]
    assert p.counters()["truncated"] == 1 and p.counters()["garbage_bytes"] == 10
    state = traffic["to_ap"][0]                           # the extent is filled by the next frame: bad CRC
    cut = next(f for f in traffic["to_sim"] if f[7] == hil.HIL_ACTUATOR_CONTROLS.msgid)[:40]   # of 93
    p = StreamParser()
    assert p.feed(cut + state) == [state]
    c = p.counters()
    assert c["bad_crc"] >= 1 and sum(c[k] for k in DROPS) == starts(cut)


def test_signed_frame_cut_inside_its_signature_block(traffic):
    """The CRC does not cover the signature: a signed frame cut in its block is found out when
    the frame after it is complete in the buffer; otherwise the next frame's first bytes make
    its signature (the signing check refuses it) and that next frame is lost: the documented
    limit of the format (waiting would deadlock lockstep on every tenth genuine frame)."""
    f, g = traffic["signed"][0], traffic["signed"][1]
    cut = f[:-5]
    p = StreamParser()
    assert p.feed(cut + g) == [g] and p.counters()["truncated"] == 1
    p = StreamParser()
    out = feed_all(p, [cut + g[:5], g[5:]])
    assert out == [cut + g[:5]] and out[0] != f and p.counters()["frames"] == 1
    assert Signing(KEY).check(out[0], 0.0).value == "bad_signature"


def test_unknown_msgid_is_skipped_and_counted(traffic):
    f = traffic["to_ap"][0]
    assert 0x123456 not in m2.mavlink_map and 3 not in m2.mavlink_map
    v2 = hil.frame(hil.MessageLayout(0x123456, 77, None, (), 0), b"\x01\x02\x03", 0, 1, 1)
    v1 = bytes((0xFE, 2, 0, 1, 1, 3, 9, 9)) + b"\x00\x00"
    p = StreamParser()
    assert p.feed(v2 + v1 + f) == [f]
    c = p.counters()
    assert c["unknown_msgid"] == 2 and c["garbage_bytes"] == len(v2) + len(v1)


def test_bad_crc_and_bad_length(traffic):
    f = bytearray(traffic["to_ap"][0])
    f[20] ^= 0x10
    g = traffic["to_ap"][1]
    long_hb = bytes((0xFD, 10, 0, 0, 0, 1, 1, 0, 0, 0)) + bytes(12)   # HEARTBEAT has 9 bytes
    bad_flags = bytes((0xFD, 5, 0x80, 0, 0, 1, 1, 0, 0, 0))
    p = StreamParser()
    assert p.feed(bytes(f) + long_hb + bad_flags + g) == [g]
    c = p.counters()
    assert c["bad_crc"] >= 1 and c["bad_length"] >= 2
    assert sum(c[k] for k in DROPS) == starts(bytes(f) + long_hb + bad_flags)


def test_buffer_is_bounded_on_noise():
    rnd = random.Random(3)
    p = StreamParser()
    for _ in range(2000):
        p.feed(rnd.randbytes(rnd.randrange(1, 64)))
        assert p.buffered < FRAME_MAX


@settings(max_examples=300, deadline=None, database=None, derandomize=True)
@given(data=st.binary(max_size=600), cuts=st.lists(st.integers(0, 600), max_size=8))
def test_arbitrary_bytes_never_raise_and_every_byte_is_accounted(data, cuts):
    p = StreamParser()
    bounds = [0, *sorted(c for c in cuts if c <= len(data)), len(data)]
    out = feed_all(p, [data[a:b] for a, b in zip(bounds, bounds[1:], strict=False)])
    c = p.counters()
    assert all(valid(f) for f in out) and c["frames"] == len(out)
    assert sum(map(len, out)) + c["garbage_bytes"] + p.buffered == len(data)
    assert p.buffered < FRAME_MAX


# ---------------------------------------------------------------- fuzz acceptance (issue 12)

N_STREAMS = 100_000


def _mutate(rnd: random.Random, f: bytes) -> tuple[bytes, str]:
    r = rnd.random()
    if r < 0.5:
        return f, "clean"
    if r < 0.75:                                          # 1-3 bit flips anywhere
        b = bytearray(f)
        for _ in range(rnd.randint(1, 3)):
            b[rnd.randrange(len(b))] ^= 1 << rnd.randrange(8)
        return bytes(b), "flipped"
    # cut anywhere but inside a signature block (the format's one ambiguity: a test of its own)
    signed = f[0] == m2.PROTOCOL_MARKER_V2 and f[2] & m2.MAVLINK_IFLAG_SIGNED
    return f[:rnd.randrange(1, len(f) - 13 if signed else len(f))], "truncated"


def _noise(rnd: random.Random) -> bytes:
    b = bytearray(rnd.randbytes(rnd.randint(1, 40)))
    for _ in range(rnd.randint(0, 3)):                    # start bytes inside noise
        b[rnd.randrange(len(b))] = rnd.choice(STARTS)
    if rnd.random() < 0.3:                                # a header that asks for more than comes
        msgid = rnd.choice((hil.HIL_STATE.msgid, hil.HIL_ACTUATOR_CONTROLS.msgid, 131))
        b[rnd.randrange(len(b)):] = bytes((0xFD, rnd.randint(1, 56), 0, 0, 0, 1, 1, msgid, 0, 0))
    return bytes(b)


def _accidental_frame(stream: bytes, kept: list[tuple[int, int]]) -> bool:
    """A start byte outside the ``kept`` spans begins a valid frame (reference check): the damage
    made a frame, e.g. a cut frame whose missing tail the next bytes happen to supply."""
    q, k = 0, 0
    while True:
        q = min((i for i in (stream.find(b"\xfd", q), stream.find(b"\xfe", q)) if i >= 0), default=-1)
        if q < 0:
            return False
        while k < len(kept) and kept[k][1] <= q:
            k += 1
        if k < len(kept) and kept[k][0] <= q:
            q = kept[k][1]
            continue
        if stream[q] == m2.PROTOCOL_MARKER_V2 and q + 3 <= len(stream):
            total = 12 + stream[q + 1] + (13 if stream[q + 2] & m2.MAVLINK_IFLAG_SIGNED else 0)
        else:
            total = 8 + stream[q + 1] if q + 1 < len(stream) else 0
        if total and valid(stream[q:q + total]):
            return True
        q += 1


def _stream(rnd: random.Random, frames: list[bytes], injected: dict):
    """(stream, frames expected out) of ``frames`` with mutations and noise bursts."""
    parts, expect, kept, pos = [], [], [], 0
    for f in frames:
        if rnd.random() < 0.3:
            parts.append(_noise(rnd))
            pos += len(parts[-1])
            injected["noise"] += 1
        g, how = _mutate(rnd, f)
        injected[how] += 1
        if how == "clean" or (how == "flipped" and valid(g)):
            expect.append(g)
            kept.append((pos, pos + len(g)))
            injected["still_valid"] += how == "flipped"
        parts.append(g)
        pos += len(g)
    if rnd.random() < 0.3:
        parts.append(_noise(rnd))
    return b"".join(parts), expect, kept


def test_fuzz_100k_mutated_streams_of_real_traffic(traffic):
    """100,000 streams of a handful of real frames (plain, signed, MAVLink 1), each frame kept,
    bit-flipped or truncated, noise bursts between them, the whole cut into random reads.
    Per stream: the frames out are exactly the unmutated ones and the mutated ones that are
    still valid, in order; every other byte is garbage or held; every start byte outside the
    frames out is judged once as a drop, or held. Nothing raises. A stream whose damage made
    a valid frame by chance (a cut frame completed by the next bytes into a CRC-valid one,
    about 1 in 2^16 candidates) is drawn again: no parser can tell it from a real frame."""
    rnd = random.Random(20240612)
    pools = (traffic["plain"], traffic["plain"], traffic["signed"], traffic["v1"])
    size = len(traffic["plain"])
    totals = dict.fromkeys(COUNTERS, 0)
    injected = {"clean": 0, "flipped": 0, "truncated": 0, "still_valid": 0, "noise": 0, "redrawn": 0}
    for _ in range(N_STREAMS):
        pool = rnd.choice(pools)
        at = rnd.randrange(size)
        frames = pool[at:at + rnd.randint(1, 6)]
        while True:
            before = dict(injected)
            stream, expect, kept = _stream(rnd, frames, injected)
            if not _accidental_frame(stream, kept):
                break
            injected.update(before, redrawn=before["redrawn"] + 1)
        cuts = sorted(rnd.randrange(len(stream) + 1) for _ in range(rnd.randint(0, 6)))
        p = StreamParser()
        out = feed_all(p, [stream[a:b] for a, b in zip([0, *cuts], [*cuts, len(stream)], strict=True)])
        assert out == expect, (stream.hex(), cuts)
        c = p.counters()
        held = stream[len(stream) - p.buffered:]
        assert c["frames"] == len(expect)
        assert c["garbage_bytes"] == len(stream) - sum(map(len, expect)) - p.buffered
        assert sum(c[k] for k in DROPS) == starts(stream) - sum(map(starts, expect)) - starts(held)
        assert c["signed"] == sum(1 for f in expect if f[0] == 0xFD and f[2] & 1)
        assert c["mavlink1"] == sum(1 for f in expect if f[0] == 0xFE)
        for k, v in c.items():
            totals[k] += v
    # the mix did what it claims: every kind of damage, signatures flipped and still valid
    assert injected["clean"] > 100_000 and injected["flipped"] > 50_000 and injected["truncated"] > 50_000
    assert injected["still_valid"] > 1000 and injected["noise"] > 50_000
    assert injected["redrawn"] < 20, injected
    # every drop kind seen (here: bad_crc 173517, bad_length 136812, unknown_msgid 59926,
    # truncated 390: a cut frame is mostly completed by the bytes after it, then fails its CRC)
    assert all(totals[k] > 100 for k in (*DROPS, "signed", "mavlink1")), totals
    assert totals["frames"] == injected["clean"] + injected["still_valid"]


def test_whole_flight_through_random_splits_equals_the_clean_one(traffic):
    """Each direction of the whole recorded flight, cut into random reads of 1..300 bytes."""
    rng = np.random.default_rng(12)
    for frames in (traffic["to_ap"], traffic["to_sim"], traffic["signed"]):
        stream = b"".join(frames)
        cuts = np.cumsum(rng.integers(1, 301, len(stream) // 50))
        cuts = [0, *cuts[cuts < len(stream)].tolist(), len(stream)]
        p = StreamParser()
        assert feed_all(p, [stream[a:b] for a, b in zip(cuts, cuts[1:], strict=False)]) == frames
        assert p.counters()["garbage_bytes"] == 0 and p.buffered == 0


def test_lockstep_loop_through_parsers_flies_the_clean_flight():
    """Both directions through a parser, every frame cut into random reads: the flight is the
    in-process MAVLink flight bit for bit."""
    sc = dataclasses.replace(scenario.load(), duration_s=2.0)
    clean = in_process.fly(sc)
    sim, ap = SimulatorCore(sc), AutopilotCore(ControllerParams(), sc)
    to_ap, to_sim = StreamParser(), StreamParser()
    rnd = random.Random(5)

    def reads(f: bytes):
        cut = sorted(rnd.randrange(len(f) + 1) for _ in range(rnd.randint(0, 3)))
        return [f[a:b] for a, b in zip([0, *cut], [*cut, len(f)], strict=True)]

    while not sim.done:
        replies = [r for piece in reads(sim.state_frame()) for g in to_ap.feed(piece)
                   if (r := ap.receive(g)) is not None]
        assert len(replies) == 1
        assert sum(took(sim, g) for piece in reads(replies[0]) for g in to_sim.feed(piece)) == 1
    assert np.array_equal(sim.flown(), clean.sim) and np.array_equal(ap.history(), clean.ap)
