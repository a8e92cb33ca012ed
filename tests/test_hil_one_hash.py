"""Signing that costs one hash a frame (issue 20 item 2): a signed core's compiled encoders
frame with IFLAG_SIGNED and a zeroed signature block the guard fills, its compiled decoders
skip the block the guard checked; nothing is re-framed on the hot path.

Known answers from pymavlink's own signing (MAVLink.signing: key, link id, timestamp), an
independent implementation of the spec.
"""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from autopilot.controller import ControllerParams
from autopilot.core import AutopilotCore
from sitl import scenario
from sitl.link import hil, hil_link, signing
from sitl.link.hil_link import HilLinkGuard, LinkDrop
from sitl.link.signing import Signing
from sitl.simulator import SimulatorCore

KEY = hashlib.sha256(b"one-hash-test").digest()
OFFSET = 1_750_000_000.0 - 100.0        # Unix time = shell time + OFFSET
SIM, AP = ("127.0.0.1", 40001), ("127.0.0.1", 40002)


def _guards():
    """(simulator's guard, autopilot's guard), both handing signed frames to signed cores."""
    return (HilLinkGuard(AP, Signing(KEY, unix_offset_s=OFFSET), hil.SIM_COMPID, signed_core=True),
            HilLinkGuard(SIM, Signing(KEY, unix_offset_s=OFFSET), hil.AUTOPILOT_COMPID, signed_core=True))


def _pymavlink_signed(frame: bytes, link_id: int, timestamp: int) -> bytes:
    """The message of ``frame`` (framed signed, its block not yet filled) packed again by
    pymavlink, signed with KEY as ``link_id`` at ``timestamp``, with the frame's sequence
    number and ids."""
    msg = mav.MAVLink(None).parse_char(hil.without_signature(frame))
    assert msg is not None
    enc = mav.MAVLink(None, srcSystem=frame[5], srcComponent=frame[6])
    enc.signing.secret_key, enc.signing.link_id, enc.signing.sign_outgoing = KEY, link_id, True
    enc.signing.timestamp = timestamp
    enc.seq = frame[4]
    return bytes(msg.pack(enc))


def _signed_frames(sc) -> list[bytes]:
    """What signed cores frame on the hot path: HIL_STATE at step 0 (Python API) and after a
    step (the compiled step kernel), the reply, and sensors mode's HIL_GPS and HIL_SENSOR."""
    sim, ap = SimulatorCore(sc, signed=True), AutopilotCore(ControllerParams(), sc, signed=True)
    s0 = sim.state_frame()
    reply = ap.receive(s0, 100.0)
    g_sim, g_ap = _guards()
    assert took_reply(sim, g_sim.accept(g_ap.seal(reply, 100.0), AP, 100.0))
    s1 = sim.state_frame()
    sensors = SimulatorCore(sc, protocol=hil.Protocol.SENSORS, signed=True).frames()
    return [s0, reply, s1, *sensors]


def took_reply(sim: SimulatorCore, data: bytes | None) -> bool:
    k = sim.k
    sim.receive(data, 100.0)
    return sim.k == k + 1


def test_the_guard_fills_what_signed_cores_frame_into_pymavlinks_own_signed_frames():
    sc = dataclasses.replace(scenario.load(), duration_s=0.01)
    frames = _signed_frames(sc)
    assert {hil.decode(f, signed=True).msgid for f in frames} == {
        hil.HIL_STATE.msgid, hil.HIL_ACTUATOR_CONTROLS.msgid, hil.HIL_SENSOR.msgid, hil.HIL_GPS.msgid}
    for i, f in enumerate(frames):
        assert f[2] == hil.IFLAG_SIGNED and f[-13:] == bytes(13)       # the flag, and room for the block
        g = HilLinkGuard(None, Signing(KEY, unix_offset_s=OFFSET), link_id=5 + i)
        now = 100.0 + i
        sealed = g.seal(f, now)
        assert sealed == _pymavlink_signed(f, 5 + i, g.signing.clock(now)), hil.decode(f, signed=True).msgid
        assert sealed[:-13] == f[:-13]                                 # nothing re-framed
        assert hil.without_signature(sealed) == hil.without_signature(f)   # the unsigned frame it carries


def test_one_hash_a_frame_each_way_and_no_re_framing(monkeypatch):
    sc = dataclasses.replace(scenario.load(), duration_s=0.01)
    state = SimulatorCore(sc, signed=True).state_frame()
    calls = []
    real = signing._frame_sha256
    monkeypatch.setattr(signing, "_frame_sha256", lambda data: calls.append(len(data)) or real(data))

    def no_reframing(_frame):
        raise AssertionError("re-framed")

    monkeypatch.setattr(hil_link.hil, "with_signed_flag", no_reframing)
    monkeypatch.setattr(hil_link.hil, "without_signature", no_reframing)
    g_sim, g_ap = _guards()
    sealed = g_sim.seal(state, 100.0)
    assert len(calls) == 1 and calls[0] == 32 + len(state) - 6          # key ‖ frame up to the timestamp
    assert g_ap.accept(sealed, SIM, 100.0) is sealed and len(calls) == 2   # the datagram itself, to the core
    ap = AutopilotCore(ControllerParams(), sc, signed=True)
    assert ap.receive(sealed, 100.0) and not ap.rejected and len(calls) == 2


def test_a_tampered_frame_is_refused_and_counted_before_the_core():
    sc = dataclasses.replace(scenario.load(), duration_s=0.01)
    state = SimulatorCore(sc, signed=True).state_frame()
    g_sim, g_ap = _guards()
    ap = AutopilotCore(ControllerParams(), sc, signed=True)
    for at in (12, len(state) - 13, len(state) - 8, len(state) - 1):   # payload, link id, timestamp, signature
        bad = bytearray(g_sim.seal(state, 100.0))
        bad[at] ^= 0x40
        assert g_ap.accept(bytes(bad), SIM, 100.0) is None and g_ap.last_drop is LinkDrop.BAD_SIGNATURE
    good = g_sim.seal(state, 100.0)
    assert ap.receive(g_ap.accept(good, SIM, 100.0), 100.0)
    assert g_ap.accept(good, SIM, 100.0) is None and g_ap.last_drop is LinkDrop.REPLAYED   # the same again
    assert g_ap.counts() == {"bad_signature": 4, "replayed": 1} and not ap.rejected
    # an unsigned core never takes a signed frame nobody checked
    plain = AutopilotCore(ControllerParams(), sc)
    assert plain.receive(good, 100.0) is None and plain.last_drop is hil.Drop.SIGNED


@pytest.mark.parametrize("protocol", [hil.Protocol.STATE, hil.Protocol.SENSORS])
def test_a_lockstep_flight_of_signed_cores_equals_an_unsigned_one_bit_for_bit(protocol):
    sc = dataclasses.replace(scenario.load(), duration_s=0.5)

    def fly(signed: bool):
        sim = SimulatorCore(sc, protocol=protocol, signed=signed)
        ap = AutopilotCore(ControllerParams(), sc, protocol=protocol, signed=signed)
        g_sim, g_ap = _guards() if signed else (HilLinkGuard(AP), HilLinkGuard(SIM))
        now, out = 100.0, sim.frames()
        while not sim.done:
            now += 1e-4
            for f in out:
                reply = ap.receive(g_ap.accept(g_sim.seal(f, now), SIM, now), now)
                if reply:
                    sim.receive(g_sim.accept(g_ap.seal(reply, now), AP, now), now)
            out = sim.datagrams_to_send()
            assert out or sim.done
        assert not (sim.rejected or ap.rejected or g_sim.counts() or g_ap.counts())
        return sim.flown(), ap.history()

    (sim0, ap0), (sim1, ap1) = fly(False), fly(True)
    assert np.array_equal(sim0, sim1) and np.array_equal(ap0, ap1)
