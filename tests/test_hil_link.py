"""sitl.link.hil_link: one peer per flight and MAVLink 2 signing of the HIL link (sans-IO, literal times).

Known answers come from pymavlink's own signing code (an independent implementation): it
verifies what the guard signs, and the guard verifies what it signs.
"""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np
from conftest import took
from pymavlink.dialects.v20 import common as mav

from autopilot.controller import ControllerParams
from autopilot.core import AutopilotCore
from sitl import scenario
from sitl.link import hil, sign_kernel
from sitl.link.hil_link import HilLinkGuard, LinkDrop
from sitl.link.signing import Signing
from sitl.simulator import SimulatorCore

KEY = hashlib.sha256(b"hil-link-test").digest()
OTHER = hashlib.sha256(b"someone-else").digest()
OFFSET = 1_750_000_000.0 - 100.0        # Unix time = shell time + OFFSET
SIM, AP, SPOOF = ("127.0.0.1", 40001), ("127.0.0.1", 40002), ("127.0.0.1", 40999)


def guard(key: bytes | None = KEY, peer=None, link_id: int = 0) -> HilLinkGuard:
    return HilLinkGuard(peer, Signing(key, unix_offset_s=OFFSET) if key else None, link_id)


def a_state() -> bytes:
    sc = dataclasses.replace(scenario.load(), duration_s=0.01)
    return SimulatorCore(sc).state_frame()


def test_signed_frames_are_what_pymavlink_signs_and_verifies():
    frame = a_state()
    sealed = guard(link_id=7).seal(frame, 100.0)
    assert len(sealed) == len(frame) + 13 and sealed[2] & 1
    parser = mav.MAVLink(None)
    parser.signing.secret_key = KEY
    parser.signing.timestamp = 0
    msg = parser.parse_char(sealed)
    assert msg is not None and msg.get_type() == "HIL_STATE" and msg.get_signed()   # signature checked
    assert parser.signing.goodsig_count == 1 and msg.time_usec == 0
    # and the other way: what pymavlink signs, the guard takes, as the unsigned frame it carried
    enc = mav.MAVLink(None, srcSystem=hil.SIM_SYSID, srcComponent=hil.SIM_COMPID)
    enc.signing.secret_key, enc.signing.link_id, enc.signing.sign_outgoing = KEY, 3, True
    enc.signing.timestamp = int((100.0 + OFFSET - 1_420_070_400) * 100_000)
    fields = hil.decode(frame).fields
    signed = bytes(mav.MAVLink_hil_state_message(*fields).pack(enc))
    assert guard().accept(signed, SIM, 100.0) == frame
    assert hil.without_signature(sealed) == frame


def test_forged_unsigned_replayed_and_stale_frames_are_refused_and_counted():
    sender, g = guard(), guard()
    frame = a_state()
    first = sender.seal(frame, 100.0)
    assert g.accept(first, SIM, 100.0) == frame
    assert g.accept(first, SIM, 100.001) is None and g.last_drop is LinkDrop.REPLAYED   # the same again
    assert g.accept(frame, SIM, 100.002) is None and g.last_drop is LinkDrop.UNSIGNED
    forged = guard(OTHER).seal(frame, 100.003)
    assert g.accept(forged, SIM, 100.003) is None and g.last_drop is LinkDrop.BAD_SIGNATURE
    altered = bytearray(sender.seal(frame, 100.004))
    altered[20] ^= 1
    assert g.accept(bytes(altered), SIM, 100.004) is None and g.last_drop is LinkDrop.BAD_SIGNATURE
    old = guard(link_id=9).seal(frame, 100.0 - 120.0)   # a new stream two minutes behind our clock
    assert g.accept(old, SIM, 100.005) is None and g.last_drop is LinkDrop.STALE_SIGNATURE
    assert g.accept(sender.seal(frame, 100.006), SIM, 100.006) == frame   # a re-send is signed anew
    assert g.counts() == {"replayed": 1, "unsigned": 1, "bad_signature": 2, "stale_signature": 1}


def test_one_peer_bound_by_the_launcher_or_the_first_handshake():
    frame = a_state()
    g = guard(None, peer=SIM)
    assert g.accept(frame, SIM, 0.0) == frame
    assert g.accept(frame, SPOOF, 0.0) is None and g.last_drop is LinkDrop.WRONG_PEER
    assert g.accept(frame, (SIM[0], SIM[1] + 1), 0.0) is None     # same host, other port
    assert g.handshake(SPOOF) is False and g.peer == SIM
    # a correctly signed frame from another address is refused too (the address first)
    signed = guard(peer=SIM)
    assert signed.accept(guard().seal(frame, 100.0), SPOOF, 100.0) is None
    assert signed.counts() == {"wrong_peer": 1}
    # standalone: unbound until the first handshake, then only that peer
    s = guard(None)
    assert s.accept(frame, SPOOF, 0.0) == frame and s.accept(frame, SIM, 0.0) == frame
    assert s.handshake(SIM) is True and s.bound_by == "handshake"
    assert s.accept(frame, SPOOF, 0.0) is None and s.report()["first_wrong_peer"] == "127.0.0.1:40999"


def fly_through_guards(sc, key: bytes | None, spoof: bool) -> tuple[np.ndarray, np.ndarray, dict, dict]:
    """Lockstep in memory: simulator → its guard's seal → autopilot guard → core → seal → ...;
    ``spoof``: before every state a stranger's well-formed frames (right ids) reach both guards."""
    sim, ap = SimulatorCore(sc), AutopilotCore(ControllerParams(), sc)
    g_sim, g_ap = guard(key, peer=AP, link_id=200), guard(key, peer=SIM, link_id=1)
    fake_state = SimulatorCore(sc).state_frame()
    fake_controls = hil.encode_hil_actuator_controls(0, [0.5] * 16, hil.MODE_ARMED_HIL, hil.FLAG_LOCKSTEP, 0,
                                                     hil.AUTOPILOT_SYSID, hil.AUTOPILOT_COMPID)
    now = 100.0
    while not sim.done:
        now += 1e-4
        if spoof:
            assert g_ap.accept(fake_state, SPOOF, now) is None
            assert g_sim.accept(fake_controls, SPOOF, now) is None
        state = g_ap.accept(g_sim.seal(sim.state_frame(), now), SIM, now)
        reply = ap.receive(state, now)
        assert took(sim, g_sim.accept(g_ap.seal(reply, now), AP, now))
    return sim.flown(), ap.history(), g_sim.counts(), g_ap.counts()


def test_a_signed_lockstep_flight_equals_an_unsigned_one_bit_for_bit_spoofed_or_not():
    sc = dataclasses.replace(scenario.load(), duration_s=1.0)
    sim0, ap0, _, _ = fly_through_guards(sc, None, spoof=False)
    sim1, ap1, c_sim, c_ap = fly_through_guards(sc, KEY, spoof=True)
    assert np.array_equal(sim0, sim1) and np.array_equal(ap0, ap1)
    assert c_sim == c_ap == {"wrong_peer": sc.steps}       # every spoofed frame, and nothing else


def test_the_launchers_key_pipe_carries_the_key_and_is_closed_after_reading():
    import os

    import pytest

    from sitl.flight.launcher import _key_pipe, exit_reason
    from sitl.link.signing import SigningKeyError, read_key_fd

    fd = _key_pipe(KEY.hex().encode())
    assert read_key_fd(fd) == KEY
    with pytest.raises(OSError):
        os.fstat(fd)                       # closed: nothing later in the process can read it
    with pytest.raises(SigningKeyError, match="--hil-key-fd"):
        read_key_fd(_key_pipe(b""))
    assert exit_reason(-9) == "killed by SIGKILL" and exit_reason(1) == "exit status 1"


def test_the_signed_flag_moves_the_crc_as_a_full_recompute_for_every_length():
    # with_signed_flag / without_signature correct the CRC by the flag's delta instead of a
    # CRC pass: the delta must equal a recompute for every payload length (CRC_EXTRA and
    # content do not matter: the CRC is linear), and a frame's wrong CRC must stay wrong
    rng = np.random.default_rng(11)
    for n in range(1, 256):
        head = bytes([0xFD, n, 0, 0, 7, 1, 200, 0x5A, 0, 0]) + rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        extra = int(rng.integers(0, 256))
        crc = hil.x25_crc(head[1:] + bytes([extra]))
        frame = head + crc.to_bytes(2, "little")
        flagged = head[:2] + b"\x01" + head[3:]
        want = flagged + hil.x25_crc(flagged[1:] + bytes([extra])).to_bytes(2, "little")
        assert hil.with_signed_flag(frame) == want, n
        assert hil.without_signature(want + bytes(13)) == frame, n
    bad = bytearray(a_state())
    bad[-1] ^= 0x40
    core = AutopilotCore(ControllerParams(), dataclasses.replace(scenario.load(), duration_s=0.01))
    assert core.receive(hil.without_signature(hil.with_signed_flag(bytes(bad)) + bytes(13))) is None
    assert core.last_drop is hil.Drop.BAD_CRC
    # not an unsigned (resp. signed) MAVLink 2 frame: unchanged
    assert hil.with_signed_flag(b"\xfe\x01") == b"\xfe\x01"
    assert hil.without_signature(a_state()) == a_state()


def test_sealed_actuator_frames_are_what_pymavlink_verifies():
    reply = hil.encode_hil_actuator_controls(12_000, [0.25, -0.5] + [0.0] * 14, hil.MODE_ARMED_HIL,
                                             hil.FLAG_LOCKSTEP, 9, hil.AUTOPILOT_SYSID, hil.AUTOPILOT_COMPID)
    g = guard(link_id=1)
    parser = mav.MAVLink(None)
    parser.signing.secret_key = KEY
    parser.signing.timestamp = 0
    for i in range(3):                       # a new timestamp each, every one good
        msg = parser.parse_char(g.seal(reply, 100.0 + i * 1e-3))
        assert msg is not None and msg.get_type() == "HIL_ACTUATOR_CONTROLS" and msg.get_signed()
        assert list(msg.controls[:2]) == [0.25, -0.5]
    assert parser.signing.goodsig_count == 3 and parser.signing.badsig_count == 0


def _signed_cores_attached(fresh: bool):
    """The processes' wiring in memory: a 0.5 s scenario, the unsigned flight's histories, two
    signed cores attached to their guards (``fresh``: with their kernel-frame slots, as the
    shells attach them)."""
    sc = dataclasses.replace(scenario.load(), duration_s=0.5)
    sim0, ap0, _, _ = fly_through_guards(sc, None, spoof=False)
    sim = SimulatorCore(sc, signed=True)
    ap = AutopilotCore(ControllerParams(), sc, signed=True)
    g_sim = HilLinkGuard(AP, Signing(KEY, unix_offset_s=OFFSET), 200, signed_core=True)
    g_ap = HilLinkGuard(SIM, Signing(KEY, unix_offset_s=OFFSET), 1, signed_core=True)
    g_sim.attach_core(sim.signing_words(), sim.kernel_frame if fresh else None)
    g_ap.attach_core(ap.signing_words(), ap.kernel_frame if fresh else None)
    return sc, sim0, ap0, sim, ap, g_sim, g_ap

def test_signed_cores_sign_in_their_kernels_and_fly_as_unsigned_ones_bit_for_bit():
    # the processes' wiring: signed cores attached to their guards; their step kernels sign what
    # they frame, the guards pass those on and fill anything else (a repeated reply, the first
    # state framed in Python) on the same stamp counter: every frame verifies and none is a replay
    sc, sim0, ap0, sim, ap, g_sim, g_ap = _signed_cores_attached(fresh=False)
    now, repeats = 100.0, 0
    while not sim.done:
        now += 1e-4
        state = g_ap.accept(g_sim.seal(sim.state_frame(), now), SIM, now)
        reply = ap.receive(state, now)
        if sim.k % 100 == 7:                 # a state re-sent: the same reply, sent again
            again = g_ap.accept(g_sim.seal(sim.state_frame(), now), SIM, now)
            assert ap.receive(again, now) == reply
            assert g_sim.accept(g_ap.seal(reply, now), AP, now) is not None
            repeats += 1
        assert took(sim, g_sim.accept(g_ap.seal(reply, now), AP, now))
    assert np.array_equal(sim.flown(), sim0) and np.array_equal(ap.history(), ap0)
    assert g_sim.counts() == g_ap.counts() == {}
    assert g_ap.kernel_sealed == sc.steps             # every reply but the repeats left as its kernel signed it
    assert g_sim.kernel_sealed >= sc.steps - repeats - 1
    # a frame the kernel signed verifies with pymavlink (an independent implementation)
    m = mav.MAVLink(None)
    m.signing.secret_key, m.signing.sign_outgoing = KEY, False
    m.signing.allow_unsigned_callback = None
    msg = m.parse_char(bytearray(g_ap.seal(ap.receive(g_ap.accept(g_sim.seal(sim.state_frame(), now), SIM, now),
                                                      now), now)))
    assert msg is not None and m.signing.goodsig_count == 1


def test_the_clock_an_attached_core_stamps_with_is_unix_time_once_the_shell_sets_it():
    # the shells set signing's Unix offset as the link opens, after the core was attached: the
    # clock word the core's kernel stamps with follows it (it had kept the offset of attach
    # time, 0: every kernel stamp was the last one + 1, a stream falling behind the clock)
    from sitl.link.endpoints import Endpoint, prepare_hil_guard
    from sitl.link.signing import EPOCH_2015_UNIX_S, TICKS_PER_S

    sender, g = guard(link_id=0), HilLinkGuard(SIM, Signing(KEY), 1, signed_core=True)
    words = np.zeros(sign_kernel.SIG_WORDS, np.int64)
    g.attach_core(words)
    prepare_hil_guard(g, Endpoint("in", "127.0.0.1", 0))
    assert g.signing.unix_offset_s > 1.5e9           # set now: Unix time minus the monotonic clock
    sender.set_unix_offset(g.signing.unix_offset_s)   # the peer's shell does the same
    now = 100.0
    assert g.accept(sender.seal(a_state(), now), SIM, now) is not None
    unix = now + g.signing.unix_offset_s
    assert words[sign_kernel.SIG_CLOCK] == int((unix - EPOCH_2015_UNIX_S) * TICKS_PER_S)

def _as_shells_send(g: HilLinkGuard, frame: bytes, now: float) -> bytes:
    """What the shells put on the wire (sitl/process.py ``_send``, the autopilot's
    ``_send_hil``): the frame its kernel just signed as it is, booked after; else sealed."""
    if g.is_fresh(frame):
        g.sent_fresh()
        return frame
    return g.seal(frame, now)


def test_a_frame_its_kernel_just_signed_goes_as_it_is_and_anything_stamped_since_goes_through_seal():
    # the shells send the frame a core's kernel signed in its last call without the seal check
    # (the bookkeeping after the send): only while nothing was stamped since and it was not sent
    # yet. A TIMESYNC answer stamped between framing and sending, a re-sent state and a repeated
    # reply go through seal and are stamped anew: every frame verifies, none is a replay.
    sc, sim0, ap0, sim, ap, g_sim, g_ap = _signed_cores_attached(fresh=True)
    now, fresh, stamped_between, repeats = 100.0, 0, 0, 0
    while not sim.done:
        now += 1e-4
        frame = sim.state_frame()
        if sim.k % 50 == 3:                  # a TIMESYNC answer stamped first: the state is no longer the newest
            answer = g_sim.seal(hil.encode_timesync(1, 2, 0, hil.SIM_SYSID, hil.SIM_COMPID), now)
            assert g_ap.accept(answer, SIM, now) is not None
            assert not g_sim.is_fresh(frame)
            stamped_between += 1
        fresh += g_sim.is_fresh(frame)
        state = g_ap.accept(_as_shells_send(g_sim, frame, now), SIM, now)
        assert state is not None, g_ap.counts()
        reply = ap.receive(state, now)
        if sim.k % 100 == 7:                 # a state re-sent, its reply sent twice
            assert not g_sim.is_fresh(frame)
            again = g_ap.accept(_as_shells_send(g_sim, sim.state_frame(), now), SIM, now)
            assert ap.receive(again, now) == reply
            assert g_sim.accept(_as_shells_send(g_ap, reply, now), AP, now) is not None
            assert not g_ap.is_fresh(reply)
            repeats += 1
        assert took(sim, g_sim.accept(_as_shells_send(g_ap, reply, now), AP, now))
    assert np.array_equal(sim.flown(), sim0) and np.array_equal(ap.history(), ap0)
    assert g_sim.counts() == g_ap.counts() == {}
    assert g_ap.kernel_sealed == sc.steps and repeats and stamped_between
    # every state the kernel framed went as it is but the first (framed in Python) and those
    # a TIMESYNC answer was stamped before
    assert fresh == g_sim.kernel_sealed == sc.steps - 1 - stamped_between

def test_an_attached_guard_verifies_in_its_kernel_with_signings_verdicts_frame_for_frame():
    # one guard checks in Python (Signing.check), the other attached to a core: the stream it
    # follows checked in one compiled call, any other stream in Python, which it then follows.
    # The same frames in the same order get the same verdicts and counts, streams switching.
    rng = np.random.default_rng(7)
    frame = a_state()
    senders = [guard(link_id=0), guard(link_id=9), guard(OTHER, link_id=0)]   # the last: wrong key
    sent: list[bytes] = []
    python = HilLinkGuard(SIM, Signing(KEY, unix_offset_s=OFFSET), 1, signed_core=True)
    attached = HilLinkGuard(SIM, Signing(KEY, unix_offset_s=OFFSET), 1, signed_core=True)
    words = np.zeros(3 + sign_kernel.SIG_WORDS, np.int64)
    attached.attach_core(words[3:])
    now = 100.0
    for _ in range(600):
        now += 0.001
        pick = rng.integers(0, 10)
        if pick < 5 or not sent:
            data = senders[0].seal(frame, now)                  # the peer's stream, in order
        elif pick == 5:
            data = senders[1].seal(frame, now)                  # the peer on another link id
        elif pick == 6:
            data = senders[2].seal(frame, now)                  # forged
        elif pick == 7:
            data = sent[rng.integers(0, len(sent))]              # replayed
        elif pick == 8:
            altered = bytearray(senders[0].seal(frame, now))
            altered[rng.integers(0, len(altered))] ^= 1 << rng.integers(0, 8)
            data = bytes(altered)
        else:
            data = frame if rng.integers(0, 2) else guard(link_id=5).seal(frame, now - 120.0)   # unsigned, stale
        sent.append(data)
        want, got = python.accept(data, SIM, now), attached.accept(data, SIM, now)
        assert got == want and attached.last_drop is python.last_drop
        assert words[3 + sign_kernel.SIG_CLOCK] == python.signing.clock(now)     # for the kernel's stamps
    assert attached.counts() == python.counts()
    assert set(python.counts()) == {"replayed", "unsigned", "bad_signature", "stale_signature"}
    # the kernel's check and Python's agree on a bytearray too (no compiled entry for it)
    assert attached.accept(bytearray(senders[0].seal(frame, now + 1)), SIM, now + 1) is not None
