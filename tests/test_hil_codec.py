"""sitl.link.hil: frames byte-identical to pymavlink, robust decode, channel map and wire units
(HIL_SENSOR / HIL_GPS and the one SI -> wire conversion: test_hil_codec_sensors.py)."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from pymavlink.dialects.v10 import common as m1
from pymavlink.dialects.v20 import common as m
from pymavlink.generator.mavcrc import x25crc_slow

from sitl import geodesy
from sitl.aircraft import MU, N_STATE, THETA, Q
from sitl.geodesy import Geodesy
from sitl.link import hil
from sitl.link.hil import (
    HIL_ACTUATOR_CONTROLS,
    HIL_STATE,
    ChannelMap,
    Drop,
    Frame,
    actuators_to_controls,
    controls_to_actuators,
    decode,
    encode_hil_actuator_controls,
    encode_hil_state,
    wire_to_measurement,
    x25_crc,
)
from sitl.parameters import ParameterError
from sitl.sensors import state_to_wire

I32 = 2**31 - 1
I16 = 2**15 - 1


def _f32(v: float) -> float:
    return struct.unpack("<f", struct.pack("<f", v))[0]


def _random_state_fields(rng: np.random.Generator, zero_tail: int = 0) -> tuple:
    fields = [int(rng.integers(0, 2**64 - 1, dtype=np.uint64))]
    fields += [float(v) for v in rng.normal(0, 10, size=6)]
    fields += [int(v) for v in rng.integers(-I32, I32, size=3)]
    fields += [int(v) for v in rng.integers(-I16, I16, size=6)]
    for i in range(zero_tail):  # trailing zeros are stripped from MAVLink 2 payloads
        fields[-1 - i] = 0.0 if isinstance(fields[-1 - i], float) else 0
    return tuple(fields)


def _mav(sysid: int, compid: int, seq: int) -> m.MAVLink:
    mav = m.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.seq = seq
    return mav


def _state_cases(n: int = 150):
    rng = np.random.default_rng(90)
    for i in range(n):
        zero_tail = [0, 0, 1, 3, 6, 9, 12, 15][i % 8]
        yield (_random_state_fields(rng, zero_tail), int(rng.integers(0, 256)),
               int(rng.integers(1, 256)), int(rng.integers(0, 256)))


def _controls_cases(n: int = 150):
    rng = np.random.default_rng(93)
    for i in range(n):
        controls = [float(v) for v in rng.uniform(-1, 1, size=16)]
        k = i % 17  # number of trailing zero controls
        for j in range(16 - k, 16):
            controls[j] = 0.0
        mode = int(rng.integers(0, 256)) if i % 3 else 0
        flags = int(rng.integers(0, 2**63)) if i % 5 else 0
        yield (int(rng.integers(0, 2**63)), controls, mode, flags, int(rng.integers(0, 256)),
               int(rng.integers(1, 256)), int(rng.integers(0, 256)))


def test_hil_state_byte_identical_to_pymavlink():
    for fields, seq, sysid, compid in _state_cases():
        ours = encode_hil_state(fields, seq, sysid, compid)
        theirs = _mav(sysid, compid, seq).hil_state_encode(*fields).pack(_mav(sysid, compid, seq))
        assert ours == theirs


def test_all_zero_payload_keeps_one_byte():
    fields = (0,) + (0.0,) * 6 + (0,) * 9
    ours = encode_hil_state(fields, 0, 1, 1)
    assert ours[1] == 1 and len(ours) == 10 + 1 + 2
    mav = _mav(1, 1, 0)
    assert ours == mav.hil_state_encode(*fields).pack(mav)
    got = decode(ours)
    assert isinstance(got, Frame) and got.fields == fields


def test_hil_actuator_controls_byte_identical_to_pymavlink():
    for t, controls, mode, flags, seq, sysid, compid in _controls_cases():
        ours = encode_hil_actuator_controls(t, controls, mode, flags, seq, sysid, compid)
        mav = _mav(sysid, compid, seq)
        theirs = mav.hil_actuator_controls_encode(t, controls, mode, flags).pack(mav)
        assert ours == theirs


def test_decode_round_trip_and_pymavlink_parses_our_frames():
    parser = m.MAVLink(None)
    for fields, seq, sysid, compid in _state_cases(60):
        frame = encode_hil_state(fields, seq, sysid, compid)
        got = decode(frame)
        assert isinstance(got, Frame)
        assert (got.msgid, got.seq, got.sysid, got.compid) == (HIL_STATE.msgid, seq, sysid, compid)
        expect = tuple(_f32(v) if isinstance(v, float) else v for v in fields)
        assert got.fields == expect
        msgs = parser.parse_buffer(frame)
        assert msgs is not None and len(msgs) == 1
        msg = msgs[0]
        assert msg.get_type() == "HIL_STATE" and msg.get_srcSystem() == sysid
        assert msg.get_seq() == seq and msg.alt == fields[9] and msg.zacc == fields[15]
        assert msg.pitch == pytest.approx(expect[2], rel=0, abs=0)
    for t, controls, mode, flags, seq, sysid, compid in _controls_cases(60):
        frame = encode_hil_actuator_controls(t, controls, mode, flags, seq, sysid, compid)
        got = decode(frame)
        assert isinstance(got, Frame) and got.msgid == HIL_ACTUATOR_CONTROLS.msgid
        assert got.fields[0] == t and got.fields[1] == flags and got.fields[-1] == mode
        assert list(got.fields[2:18]) == [_f32(c) for c in controls]
        msgs = parser.parse_buffer(frame)
        assert msgs is not None and len(msgs) == 1
        msg = msgs[0]
        assert msg.get_type() == "HIL_ACTUATOR_CONTROLS"
        assert msg.time_usec == t and msg.flags == flags and msg.mode == mode
        assert list(msg.controls) == [_f32(c) for c in controls]


def test_compiled_receive_path_agrees_with_decode_and_the_checks():
    # the cores' one-call decoders (framing, message, source, content) against pymavlink's
    # frames and the Python API built on the same codec
    for fields, seq, sysid, compid in _state_cases(60):
        mav = _mav(sysid, compid, seq)
        frame = mav.hil_state_encode(*fields).pack(mav)
        code, t, v = hil.decode_state(frame, sysid, compid)
        f = decode(frame)
        assert t == f.fields[0] and tuple(v[1:]) == f.fields[1:]
        assert hil.DROP_OF_CODE[code] is hil.check_state(f.fields)
        assert hil.DROP_OF_CODE[hil.decode_state(frame, sysid ^ 1, compid)[0]] is Drop.WRONG_SOURCE
        assert hil.DROP_OF_CODE[hil.decode_controls(frame, sysid, compid)[0]] is Drop.UNKNOWN_MSG
    for t, controls, mode, flags, seq, sysid, compid in _controls_cases(60):
        mav = _mav(sysid, compid, seq)
        frame = mav.hil_actuator_controls_encode(t, controls, mode, flags).pack(mav)
        code, t_got, c = hil.decode_controls(frame, sysid, compid)
        assert code == 0 and t_got == t and list(c) == [_f32(x) for x in controls]
    mav = _mav(1, 1, 0)
    hb = mav.heartbeat_encode(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(mav)
    assert hil.decode_state(hb, 1, 1)[0] == hil.decode_controls(hb, 1, 1)[0] == hil.HEARTBEAT_CODE
    assert hil.DROP_OF_CODE[hil.decode_state(hb[:-1] + bytes((hb[-1] ^ 1,)), 1, 1)[0]] is Drop.BAD_CRC


def test_decode_heartbeat_from_pymavlink():
    mav = _mav(255, 190, 7)
    frame = mav.heartbeat_encode(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(mav)
    got = decode(frame)
    assert isinstance(got, Frame) and got.msgid == m.MAVLINK_MSG_ID_HEARTBEAT
    assert (got.seq, got.sysid, got.compid) == (7, 255, 190)


def _sample_frame() -> bytes:
    rng = np.random.default_rng(1)
    return encode_hil_state(_random_state_fields(rng), 3, 1, 200)


def test_decode_drops_truncated():
    frame = _sample_frame()
    assert decode(b"") is Drop.TOO_SHORT
    assert decode(frame[:11]) is Drop.TOO_SHORT
    for n in range(12, len(frame)):
        assert decode(frame[:n]) is Drop.BAD_LENGTH
    assert decode(frame + b"\x00") is Drop.BAD_LENGTH


def test_decode_drops_bad_crc():
    frame = bytearray(_sample_frame())
    for i in (1 + 2, 4, 5, 6, 10, 20, len(frame) - 3, len(frame) - 2, len(frame) - 1):
        bad = bytearray(frame)
        bad[i] ^= 0x40
        assert isinstance(decode(bytes(bad)), Drop), i
    bad = bytearray(frame)
    bad[12] ^= 0x01  # payload bit
    assert decode(bytes(bad)) is Drop.BAD_CRC


def test_decode_drops_mavlink1():
    mav = m1.MAVLink(None, srcSystem=1, srcComponent=200)
    frame = mav.hil_state_encode(*_random_state_fields(np.random.default_rng(3))).pack(mav)
    assert frame[0] == 0xFE
    assert decode(frame) is Drop.NOT_MAVLINK2


def test_decode_drops_unknown_msgid():
    mav = _mav(1, 1, 0)
    frame = mav.attitude_encode(1, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0).pack(mav)
    assert decode(frame) is Drop.UNKNOWN_MSG
    layout = HIL_STATE._replace(msgid=0xABCDE)
    assert decode(hil.frame(layout, b"\x01" * 10, 0, 1, 1)) is Drop.UNKNOWN_MSG


def test_decode_drops_signed_and_oversized():
    frame = bytearray(_sample_frame())
    frame[2] = 0x01  # incompat: signed, but no signature appended
    assert decode(bytes(frame)) is Drop.BAD_LENGTH
    signed = bytes(frame) + bytes(13)
    crc = x25_crc(signed[1:10 + signed[1]] + bytes((HIL_STATE.crc_extra,)))
    signed = signed[:10 + signed[1]] + crc.to_bytes(2, "little") + bytes(13)
    assert decode(signed) is Drop.SIGNED
    frame[2] = 0x02  # unknown incompat flag
    assert isinstance(decode(bytes(frame)), Drop)
    big = hil.frame(HIL_STATE, b"\x01" * (HIL_STATE.length + 4), 0, 1, 1)
    assert decode(big) is Drop.BAD_LENGTH


def test_decode_never_raises_on_random_bytes():
    rng = np.random.default_rng(12345)
    for i in range(3000):
        n = int(rng.integers(0, 80))
        data = bytearray(rng.integers(0, 256, size=n, dtype=np.uint8).tobytes())
        if n and i % 2:
            data[0] = 0xFD  # get past the magic check
            if n > 2 and i % 4 == 1:
                data[1] = max(0, n - 12)  # and the length check
                data[2] = 0
        assert isinstance(decode(bytes(data)), Drop)


def test_x25_crc_equals_pymavlink():
    rng = np.random.default_rng(25)
    assert x25_crc(b"") == x25crc_slow(b"").crc == 0xFFFF
    assert x25_crc(b"123456789") == 0x6F91  # CRC-16/MCRF4XX check value
    for n in list(range(1, 40)) + [255, 280]:
        data = rng.integers(0, 256, size=n, dtype=np.uint8).tobytes()
        assert x25_crc(data) == x25crc_slow(data).crc


# ------------------------------------------------------------------ channel map

def test_actuators_to_controls_normalisation():
    cm = ChannelMap()
    cmap = cm.to_array()
    u = np.array([0.5 * cm.elevator_limit_rad, -0.25 * cm.taileron_limit_rad,
                  0.1 * cm.rudder_limit_rad, 0.7])
    c = actuators_to_controls(u, cmap)
    assert c.shape == (16,)
    np.testing.assert_allclose(c[:4], [0.5, -0.25, 0.1, 0.7], rtol=1e-7)
    assert all(c[i] == _f32(c[i]) for i in range(4))  # already float32 values
    np.testing.assert_array_equal(c[4:], 0.0)
    # clamping: elevator/taileron/rudder to [-1, 1], throttle to [0, 1]
    c = actuators_to_controls(np.array([10.0, -10.0, 10.0, -0.5]), cmap)
    np.testing.assert_array_equal(c[:4], [1.0, -1.0, 1.0, 0.0])
    c = actuators_to_controls(np.array([-10.0, 10.0, -10.0, 3.0]), cmap)
    np.testing.assert_array_equal(c[:4], [-1.0, 1.0, -1.0, 1.0])
    c = actuators_to_controls(np.array([math.nan, math.nan, math.nan, math.nan]), cmap)
    np.testing.assert_array_equal(c, 0.0)


def test_controls_to_actuators_inverse_and_clamping():
    cm = ChannelMap()
    cmap = cm.to_array()
    lims = np.array([cm.elevator_limit_rad, cm.taileron_limit_rad, cm.rudder_limit_rad, 1.0])
    rng = np.random.default_rng(4)
    for _ in range(50):
        u = rng.uniform([-1, -1, -1, 0], [1, 1, 1, 1]) * lims
        back = controls_to_actuators(actuators_to_controls(u, cmap), cmap)
        np.testing.assert_allclose(back, u, rtol=1e-6, atol=1e-7)
    c = np.zeros(16)
    c[:4] = [2.0, -2.0, 5.0, -1.0]
    np.testing.assert_allclose(controls_to_actuators(c, cmap), [lims[0], -lims[1], lims[2], 0.0])
    c[:4] = [math.nan, math.nan, math.nan, math.nan]
    np.testing.assert_array_equal(controls_to_actuators(c, cmap), 0.0)


def test_custom_channel_map():
    cm = ChannelMap(ch_elevator=5, ch_taileron=0, ch_rudder=15, ch_throttle=7)
    cmap = cm.to_array()
    u = np.array([0.2, 0.1, -0.3, 0.4])
    c = actuators_to_controls(u, cmap)
    assert c[5] == pytest.approx(0.2 / cm.elevator_limit_rad, rel=1e-6)
    assert c[0] == pytest.approx(0.1 / cm.taileron_limit_rad, rel=1e-6)
    assert c[15] == pytest.approx(-0.3 / cm.rudder_limit_rad, rel=1e-6)
    assert c[7] == pytest.approx(0.4, rel=1e-6)
    assert np.count_nonzero(c) == 4
    np.testing.assert_allclose(controls_to_actuators(c, cmap), u, rtol=1e-6)
    with pytest.raises(ParameterError):
        ChannelMap(ch_elevator=1, ch_taileron=1)
    with pytest.raises(ParameterError):
        ChannelMap(ch_elevator=0.5)


# ------------------------------------------------------------------ wire units

def _state(h=350.0, mu=0.0, theta=0.05, q=0.0):
    x = np.zeros(N_STATE)
    x[0], x[MU], x[THETA], x[Q] = h, mu, theta, q
    return x


def test_state_to_wire_units():
    geo = Geodesy().to_array()
    v = 20.0
    mu = 0.1
    fx, fz = 1.2, -9.7
    f = state_to_wire(123456, _state(h=350.1234, mu=mu, theta=0.15, q=-0.02), 0.0, v, fx, fz, geo)
    assert len(f) == 16
    assert f[0] == 123456
    assert (f[1], f[4], f[6]) == (0.0, 0.0, 0.0)  # wings level
    assert f[2] == _f32(0.15) and f[3] == _f32(0.0) and f[5] == _f32(-0.02)
    assert f[7] == round(47.397742e7) and f[8] == round(8.545594e7)
    assert f[9] == 350123  # mm
    assert f[10] == round(v * math.cos(mu) * 100)  # north, cm/s
    assert f[11] == 0
    assert f[12] == round(-v * math.sin(mu) * 100)  # down: climbing is negative
    assert f[12] < 0
    assert f[13] == round(fx * 1000 / 9.80665)  # mG
    assert f[14] == 0
    assert f[15] == round(fz * 1000 / 9.80665)
    assert f[15] < 0
    frame = encode_hil_state(f, 0, 1, 200)  # the tuple is a valid HIL_STATE payload
    assert isinstance(decode(frame), Frame)


def test_state_to_wire_track_and_heading():
    r = geodesy.EARTH_RADIUS_M
    g = Geodesy(lat0_deg=10.0, lon0_deg=20.0, heading_rad=0.0)
    f = state_to_wire(0, _state(), 1000.0, 20.0, 0.0, -9.8, g.to_array())
    assert f[7] == round((10.0 + 1000.0 / r * 180 / math.pi) * 1e7) and f[8] == 200000000
    g = Geodesy(lat0_deg=10.0, lon0_deg=20.0, heading_rad=math.pi / 2)
    f = state_to_wire(0, _state(), 1000.0, 20.0, 0.0, -9.8, g.to_array())
    assert f[7] == 100000000
    assert f[8] == round((20.0 + 1000.0 / (r * math.cos(math.radians(10))) * 180 / math.pi) * 1e7)
    assert abs(f[10]) <= 1 and f[11] == 2000  # flying east


def test_state_to_wire_rounding_and_clamping():
    geo = Geodesy().to_array()
    f = state_to_wire(0, _state(h=0.0025), 0.0, 20.0, 0.0, -9.8, geo)
    assert f[9] == 3  # 2.5 mm rounds half away from zero
    f = state_to_wire(0, _state(h=-0.0025), 0.0, 20.0, 0.0, -9.8, geo)
    assert f[9] == -3
    f = state_to_wire(0, _state(h=1e7), 0.0, 1e4, 1e6, -1e6, geo)
    assert f[9] == I32 and f[10] == I16 and f[13] == I16 and f[15] == -I16
    f = state_to_wire(0, _state(h=math.nan), 0.0, 20.0, math.nan, -9.8, geo)
    assert f[9] == 0 and f[13] == 0


def test_wire_to_measurement_units():
    m_ = wire_to_measurement(0.05, -0.01, 350123, 2190, -5, -110, 100, -1000)
    np.testing.assert_allclose(m_, [350.123, 21.9, -0.05, -1.1, 0.05, -0.01,
                                    0.1 * 9.80665, -9.80665], rtol=1e-12)
    # round trip through the wire is within half a quantum
    geo = Geodesy().to_array()
    x = _state(h=412.3456, mu=0.0345, theta=0.09, q=0.011)
    f = state_to_wire(0, x, 0.0, 21.9, 0.83, -9.61, geo)
    back = wire_to_measurement(f[2], f[5], f[9], f[10], f[11], f[12], f[13], f[15])
    assert abs(back[0] - x[0]) <= 0.5e-3
    assert abs(back[1] - 21.9 * math.cos(0.0345)) <= 0.5e-2
    assert abs(back[3] + 21.9 * math.sin(0.0345)) <= 0.5e-2
    assert abs(back[6] - 0.83) <= 0.5e-3 * 9.80665 and abs(back[7] + 9.61) <= 0.5e-3 * 9.80665


def test_timesync_frames_are_pymavlinks_and_decode_on_both_links():
    """TIMESYNC (#111) is the link-measurement message of both HIL ends (issue 10, item 3)."""
    for tc1, ts1, seq in [(0, 123_456_789, 0), (10**12, -5, 255), (0, 2**62, 17)]:
        mav = _mav(1, 200, seq)
        ours = hil.encode_timesync(tc1, ts1, seq, 1, 200)
        assert ours == mav.timesync_encode(tc1, ts1).pack(mav)
        assert decode(ours).fields[:2] == (tc1, ts1)
        for fn in (hil.decode_state, hil.decode_controls):
            code, _, v = fn(ours, 1, 200)
            assert code == hil.TIMESYNC_CODE and (v[0], v[1]) == (float(tc1), float(ts1))
            assert hil.DROP_OF_CODE[fn(ours, 2, 200)[0]] is Drop.WRONG_SOURCE
        broken = ours[:-1] + bytes((ours[-1] ^ 1,))
        assert hil.DROP_OF_CODE[hil.decode_state(broken, 1, 200)[0]] is Drop.BAD_CRC


def test_actuator_output_status_is_pymavlinks_and_reaches_only_the_autopilots_decoders():
    """ACTUATOR_OUTPUT_STATUS (#375): the effectors a simulator holds while its autopilot is
    silent (issue 24), SI in actuator[0:4]; the autopilot's decoders return it, the
    simulator's (HIL_ACTUATOR_CONTROLS) count it unknown as before."""
    u = np.array([-0.0123, 0.002, -0.001, 0.6])
    for t, seq in [(6_000_000, 7), (2**40, 255)]:
        mav = _mav(1, 200, seq)
        ours = hil.encode_actuator_output_status(t, u, seq, 1, 200)
        want = np.zeros(32, np.float32)
        want[:4] = u
        assert ours == mav.actuator_output_status_encode(t, hil.AO_ACTIVE, want.tolist()).pack(mav)
        assert decode(ours).fields[:2] == (t, hil.AO_ACTIVE)
        for code, v in (hil.decode_state(ours, 1, 200)[::2], hil.decode_sensor_frame(ours, 1, 200)[::3]):
            assert code == hil.ACTUATORS_CODE and v[4] == t
            assert np.array_equal(v[:4], u.astype(np.float32).astype(np.float64))
        assert hil.DROP_OF_CODE[hil.decode_state(ours, 2, 200)[0]] is Drop.WRONG_SOURCE
        assert hil.DROP_OF_CODE[hil.decode_controls(ours, 1, 200)[0]] is Drop.UNKNOWN_MSG
    bad = hil.encode_actuator_output_status(1, np.array([math.nan, 0.0, 0.0, 0.5]), 0, 1, 200)
    assert hil.DROP_OF_CODE[hil.decode_state(bad, 1, 200)[0]] is Drop.NOT_FINITE
