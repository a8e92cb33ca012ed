"""sitl.link.hil, sensor-level HIL (issue 13) and the one SI -> wire conversion: HIL_SENSOR /
HIL_GPS frames byte-identical to pymavlink, their units, checks and signing; HIL_STATE's
rounding against a reference. (The HIL_STATE / HIL_ACTUATOR_CONTROLS codec: test_hil_codec.py.)"""

from __future__ import annotations

import math
from decimal import ROUND_HALF_UP, Decimal

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as m
from test_hil_codec import I16, I32, _f32, _mav, _random_state_fields

from sitl.link import hil
from sitl.link.hil import (
    Drop,
    encode_hil_state,
)

# ------------------------------------------------------------------ HIL_SENSOR / HIL_GPS (issue 13)

def _round_away(v: float, lo: float, hi: float) -> int:
    """The wire's integer rounding, written again here as the independent reference."""
    if math.isnan(v):
        return 0
    if math.isinf(v):
        return int(hi if v > 0 else lo)
    r = math.floor(v + 0.5) if v >= 0 else -math.floor(-v + 0.5)
    return int(min(max(r, lo), hi))


def _sensor_wire(v: np.ndarray) -> list:
    """pymavlink's HIL_SENSOR arguments (after time_usec) for the decoded vector ``v``."""
    return ([float(x) for x in v[:9]] + [float(v[hil.IMU_P_ABS_PA]) / 100.0, float(v[hil.IMU_P_DIFF_PA]) / 100.0,
                                        float(v[hil.IMU_ALT_M]), float(v[hil.IMU_TEMP_DEGC]),
                                        int(v[hil.IMU_FIELDS])])


def _gps_wire(v: np.ndarray) -> list:
    """pymavlink's HIL_GPS arguments (after time_usec, before id and yaw), declaration order."""
    vn = _round_away(v[hil.GPS_VN] * 100.0, -I16, I16)    # cm/s; vel and cog are those of the
    ve = _round_away(v[hil.GPS_VE] * 100.0, -I16, I16)    # rounded components
    cog = _round_away(math.degrees(math.atan2(ve, vn)) % 360.0 * 100.0, 0, 36000) % 36000
    return [_round_away(v[hil.GPS_FIX], 0, 255),
            _round_away(v[hil.GPS_LAT_DEG] * 1e7, -I32, I32), _round_away(v[hil.GPS_LON_DEG] * 1e7, -I32, I32),
            _round_away(v[hil.GPS_ALT_M] * 1000.0, -I32, I32),
            _round_away(v[hil.GPS_EPH_M] * 100.0, 0, 65535), _round_away(v[hil.GPS_EPV_M] * 100.0, 0, 65535),
            _round_away(math.hypot(vn, ve), 0, 65535), vn, ve,
            _round_away(v[hil.GPS_VD] * 100.0, -I16, I16), cog, _round_away(v[hil.GPS_SATS], 0, 255)]


def _sensor_cases(n: int = 400):
    """Random decoded HIL_SENSOR vectors (values of many magnitudes), with k = i % 17 trailing
    wire fields zero (id, fields_updated, temperature, ...: MAVLink 2 trims the zero tail)."""
    rng = np.random.default_rng(107)
    for i in range(n):
        v = np.empty(hil.N_IMU)
        v[:13] = rng.normal(0, 1, 13) * 10.0 ** rng.integers(-6, 6, 13)
        v[hil.IMU_FIELDS] = int(rng.integers(0, 2**32))
        sensor_id = int(rng.integers(0, 256))
        k = i % 17
        if k:
            sensor_id = 0
            v[hil.N_IMU - (k - 1):] = 0.0    # wire order = declaration order: the tail of v
        yield (int(rng.integers(0, 2**64 - 1, dtype=np.uint64)), v, sensor_id,
               int(rng.integers(0, 256)), int(rng.integers(1, 256)), int(rng.integers(0, 256)))


def _gps_cases(n: int = 400):
    """Random decoded HIL_GPS vectors, with the wire's tail (yaw, id, satellites, fix_type,
    cog, ...) zero in k = i % 9 trailing slots, and out-of-range values that clamp."""
    rng = np.random.default_rng(113)
    for i in range(n):
        v = np.array([rng.uniform(-90, 90), rng.uniform(-180, 180), rng.uniform(-500, 2e4),
                      rng.normal(0, 40), rng.normal(0, 40), rng.normal(0, 10), rng.uniform(0, 800),
                      rng.uniform(0, 800), rng.integers(0, 9), rng.integers(0, 40)])
        gps_id, yaw = int(rng.integers(0, 256)), int(rng.integers(0, 36000))
        k = i % 9
        if k >= 1:
            yaw = 0
        if k >= 2:
            gps_id = 0
        if k >= 3:
            v[hil.GPS_SATS] = 0
        if k >= 4:
            v[hil.GPS_FIX] = 0
        if k >= 5:                          # cog = 0: due north (or at rest)
            v[hil.GPS_VE] = 0.0
            v[hil.GPS_VN] = abs(v[hil.GPS_VN]) if k < 8 else 0.0
        if k >= 6:
            v[hil.GPS_VD] = 0.0
        if i % 23 == 0:                     # clamped: too fast, eph unknown-large
            v[hil.GPS_VN], v[hil.GPS_EPH_M] = 400.0, 1e4
        yield (int(rng.integers(0, 2**64 - 1, dtype=np.uint64)), v, gps_id, yaw,
               int(rng.integers(0, 256)), int(rng.integers(1, 256)), int(rng.integers(0, 256)))


def test_hil_sensor_byte_identical_to_pymavlink():
    lengths = set()
    for t, v, sid, seq, sysid, compid in _sensor_cases():
        ours = hil.encode_hil_sensor(t, v, seq, sysid, compid, sid)
        mav = _mav(sysid, compid, seq)
        assert ours == m.MAVLink_hil_sensor_message(t, *_sensor_wire(v), sid).pack(mav)
        lengths.add(ours[1])
    assert max(lengths) == hil.HIL_SENSOR.length and min(lengths) < 60   # the tail trimmed


def test_hil_gps_byte_identical_to_pymavlink():
    lengths = set()
    for t, v, gid, yaw, seq, sysid, compid in _gps_cases():
        ours = hil.encode_hil_gps(t, v, seq, sysid, compid, gid, yaw)
        mav = _mav(sysid, compid, seq)
        assert ours == m.MAVLink_hil_gps_message(t, *_gps_wire(v), gid, yaw).pack(mav)
        lengths.add(ours[1])
    assert max(lengths) == hil.HIL_GPS.length and min(lengths) <= 32


def test_sensor_frames_round_trip_and_pymavlink_parses_them():
    parser = m.MAVLink(None)
    for t, v, sid, seq, sysid, compid in _sensor_cases(120):
        frame = hil.encode_hil_sensor(t, v, seq, sysid, compid, sid)
        code, msgid, t_got, got = hil.decode_sensor_frame(frame, sysid, compid)
        assert msgid == hil.HIL_SENSOR.msgid and t_got == t
        expect = [_f32(x) for x in v[:13]]
        expect[hil.IMU_P_ABS_PA] = _f32(v[hil.IMU_P_ABS_PA] / 100.0) * 100.0
        expect[hil.IMU_P_DIFF_PA] = _f32(v[hil.IMU_P_DIFF_PA] / 100.0) * 100.0
        assert list(got[:13]) == expect and got[hil.IMU_FIELDS] == v[hil.IMU_FIELDS]
        assert hil.DROP_OF_CODE[code] is hil.check_sensor(got)
        assert hil.encode_hil_sensor(t, got, seq, sysid, compid, sid) == frame   # exact both ways
        msg = parser.parse_buffer(frame)[0]
        assert msg.get_type() == "HIL_SENSOR" and msg.time_usec == t and msg.id == sid
        assert msg.abs_pressure * 100.0 == got[hil.IMU_P_ABS_PA] and msg.fields_updated == v[hil.IMU_FIELDS]
        assert hil.decode(frame).fields == (t, *(_f32(x) for x in _sensor_wire(v)[:13]),
                                            int(v[hil.IMU_FIELDS]), sid)
    for t, v, gid, yaw, seq, sysid, compid in _gps_cases(120):
        frame = hil.encode_hil_gps(t, v, seq, sysid, compid, gid, yaw)
        code, msgid, t_got, got = hil.decode_sensor_frame(frame, sysid, compid)
        assert msgid == hil.HIL_GPS.msgid and t_got == t and got.shape == (hil.N_GPS,)
        w = _gps_wire(v)
        assert list(got) == [w[1] * 1e-7, w[2] * 1e-7, w[3] * 1e-3, w[7] * 1e-2, w[8] * 1e-2,
                             w[9] * 1e-2, w[4] * 1e-2, w[5] * 1e-2, w[0], w[11]]
        assert hil.decode_hil_gps(frame, sysid, compid)[2].tolist() == got.tolist()
        assert hil.encode_hil_gps(t, got, seq, sysid, compid, gid, yaw) == frame
        msg = parser.parse_buffer(frame)[0]
        assert msg.get_type() == "HIL_GPS" and (msg.lat, msg.vn, msg.cog, msg.yaw, msg.id) == (
            w[1], w[7], w[10], yaw, gid)


def test_sensor_units_known_answers():
    v = np.zeros(hil.N_IMU)
    v[hil.IMU_AZ], v[hil.IMU_GY], v[hil.IMU_MX] = -9.80665, 0.01, 0.21
    v[hil.IMU_P_ABS_PA], v[hil.IMU_P_DIFF_PA] = 101325.0, 293.8
    v[hil.IMU_ALT_M], v[hil.IMU_TEMP_DEGC] = 350.0, 12.5
    v[hil.IMU_FIELDS] = hil.UPDATED_ALL | hil.UPDATED_RESET
    msg = m.MAVLink(None).parse_buffer(hil.encode_hil_sensor(5, v, 0, 1, 200))[0]
    assert msg.zacc == _f32(-9.80665) and msg.ygyro == _f32(0.01) and msg.xmag == _f32(0.21)
    assert msg.abs_pressure == _f32(1013.25) and msg.diff_pressure == _f32(2.938)   # hPa
    assert msg.pressure_alt == 350.0 and msg.temperature == 12.5
    assert msg.fields_updated == 0x80001FFF
    # the named bits are MAVLink's
    assert hil.SensorUpdated.RESET == m.HIL_SENSOR_UPDATED_RESET == 1 << 31
    assert hil.UPDATED_BARO == (m.HIL_SENSOR_UPDATED_ABS_PRESSURE | m.HIL_SENSOR_UPDATED_PRESSURE_ALT
                                | m.HIL_SENSOR_UPDATED_TEMPERATURE)
    g = np.zeros(hil.N_GPS)
    g[hil.GPS_LAT_DEG], g[hil.GPS_LON_DEG], g[hil.GPS_ALT_M] = 47.397742, 8.545594, 488.0025
    g[hil.GPS_VN], g[hil.GPS_VE], g[hil.GPS_VD] = 0.0, -21.9, -0.005
    g[hil.GPS_EPH_M], g[hil.GPS_EPV_M], g[hil.GPS_FIX], g[hil.GPS_SATS] = 1.5, 2.5, hil.GPS_FIX_3D, 12
    msg = m.MAVLink(None).parse_buffer(hil.encode_hil_gps(5, g, 0, 1, 200))[0]
    assert (msg.lat, msg.lon, msg.alt) == (473977420, 85455940, 488003)   # half away from zero
    assert (msg.vn, msg.ve, msg.vd, msg.vel, msg.cog) == (0, -2190, -1, 2190, 27000)   # flying west
    assert (msg.eph, msg.epv, msg.fix_type, msg.satellites_visible, msg.yaw) == (150, 250, 3, 12, 0)
    g[hil.GPS_VN], g[hil.GPS_VE] = 327.67, -0.01    # cog 359.998° rounds to 0, not 36000
    assert m.MAVLink(None).parse_buffer(hil.encode_hil_gps(5, g, 0, 1, 200))[0].cog == 0


def test_sensor_receive_path_refuses_in_order():
    v = np.zeros(hil.N_IMU)
    v[hil.IMU_AZ], v[hil.IMU_P_ABS_PA], v[hil.IMU_TEMP_DEGC] = -9.8, 97000.0, 15.0
    g = np.array([47.0, 8.0, 400.0, 20.0, 0.0, -1.0, 1.0, 1.5, 3.0, 10.0])
    sensor = hil.encode_hil_sensor(1000, v, 0, 1, 200)
    gps = hil.encode_hil_gps(1000, g, 0, 1, 200)
    assert hil.decode_hil_sensor(sensor, 1, 200)[0] == hil.decode_hil_gps(gps, 1, 200)[0] == hil.OK
    assert hil.DROP_OF_CODE[hil.decode_hil_sensor(gps, 1, 200)[0]] is Drop.UNKNOWN_MSG
    assert hil.DROP_OF_CODE[hil.decode_hil_gps(sensor, 1, 200)[0]] is Drop.UNKNOWN_MSG
    for fn in (hil.decode_state, hil.decode_controls):   # the HIL_STATE link knows neither
        assert hil.DROP_OF_CODE[fn(sensor, 1, 200)[0]] is Drop.UNKNOWN_MSG
        assert hil.DROP_OF_CODE[fn(gps, 1, 200)[0]] is Drop.UNKNOWN_MSG
    for frame in (sensor, gps):
        assert hil.DROP_OF_CODE[hil.decode_sensor_frame(frame, 2, 200)[0]] is Drop.WRONG_SOURCE
        assert hil.DROP_OF_CODE[hil.decode_sensor_frame(frame, 1, 201)[0]] is Drop.WRONG_SOURCE
        bad = frame[:-1] + bytes((frame[-1] ^ 1,))
        assert hil.DROP_OF_CODE[hil.decode_sensor_frame(bad, 1, 200)[0]] is Drop.BAD_CRC
        assert hil.DROP_OF_CODE[hil.decode_sensor_frame(frame[:-3], 1, 200)[0]] is Drop.BAD_LENGTH
    mav = _mav(1, 200, 0)
    hb = mav.heartbeat_encode(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(mav)
    assert hil.decode_sensor_frame(hb, 1, 200)[0] == hil.HEARTBEAT_CODE
    code, msgid, _, got = hil.decode_sensor_frame(hil.encode_timesync(0, 77, 0, 1, 200), 1, 200)
    assert code == hil.TIMESYNC_CODE and msgid == hil.MSG_TIMESYNC.id and got[1] == 77.0
    state = encode_hil_state(_random_state_fields(np.random.default_rng(5)), 0, 1, 200)
    assert hil.DROP_OF_CODE[hil.decode_sensor_frame(state, 1, 200)[0]] is Drop.UNKNOWN_MSG


def test_sensor_checker_refuses_non_finite_and_impossible_values():
    good = np.zeros(hil.N_IMU)
    good[hil.IMU_AZ], good[hil.IMU_P_ABS_PA], good[hil.IMU_TEMP_DEGC] = -9.8, 97000.0, 15.0
    assert hil.check_sensor(good) is None
    for i in range(hil.IMU_FIELDS):
        for bad in (math.nan, math.inf, -math.inf):
            v = good.copy()
            v[i] = bad
            frame = hil.encode_hil_sensor(1, v, 0, 1, 200)
            assert hil.DROP_OF_CODE[hil.decode_hil_sensor(frame, 1, 200)[0]] is Drop.NOT_FINITE, (i, bad)
    g = hil.G0_M_S2
    out = {hil.IMU_AX: 30.01 * g, hil.IMU_AY: -30.01 * g, hil.IMU_AZ: -30.01 * g, hil.IMU_GX: 20.01,
           hil.IMU_GY: -20.01, hil.IMU_GZ: 20.01, hil.IMU_MX: 16.1, hil.IMU_MY: -16.1, hil.IMU_MZ: 16.1,
           hil.IMU_P_ABS_PA: -1.0, hil.IMU_P_DIFF_PA: -2.01e5, hil.IMU_ALT_M: 1.01e6,
           hil.IMU_TEMP_DEGC: -100.5}
    for i, value in out.items():
        v = good.copy()
        v[i] = value
        frame = hil.encode_hil_sensor(1, v, 0, 1, 200)
        assert hil.DROP_OF_CODE[hil.decode_hil_sensor(frame, 1, 200)[0]] is Drop.OUT_OF_RANGE, i
        v[i] = value * 0.99 if i not in (hil.IMU_P_ABS_PA, hil.IMU_TEMP_DEGC) else -value * 0.99
        assert hil.check_sensor(v) is None, i     # just inside: accepted
    v = good.copy()
    v[hil.IMU_P_ABS_PA] = 2.01e5
    assert hil.check_sensor(v) is Drop.OUT_OF_RANGE


def test_gps_checker_refuses_impossible_fixes():
    good = np.array([47.0, 8.0, 400.0, 20.0, 0.0, -1.0, 1.0, 1.5, 3.0, 10.0])
    assert hil.check_gps(good) is None
    for i, value in [(hil.GPS_LAT_DEG, 90.001), (hil.GPS_LAT_DEG, -90.001), (hil.GPS_LON_DEG, 180.001),
                     (hil.GPS_ALT_M, -1.001e6), (hil.GPS_FIX, hil.GPS_FIX_MAX + 1)]:
        v = good.copy()
        v[i] = value
        frame = hil.encode_hil_gps(1, v, 0, 1, 200)
        assert hil.DROP_OF_CODE[hil.decode_hil_gps(frame, 1, 200)[0]] is Drop.OUT_OF_RANGE, i
    v = good.copy()
    v[hil.GPS_VN], v[hil.GPS_VE], v[hil.GPS_VD] = 250.0, 150.0, 100.0   # each fits int16, |v| = 308
    assert hil.DROP_OF_CODE[hil.decode_hil_gps(hil.encode_hil_gps(1, v, 0, 1, 200), 1, 200)[0]] is Drop.OUT_OF_RANGE
    v[hil.GPS_VD] = math.nan
    assert hil.check_gps(v) is Drop.NOT_FINITE
    with pytest.raises(ValueError):
        hil.encode_hil_gps(1, good[:9], 0, 1, 200)
    with pytest.raises(ValueError):
        hil.encode_hil_sensor(1, np.zeros(13), 0, 1, 200)


def test_signed_sensor_frames_are_what_pymavlink_signs():
    from sitl.link.hil_link import HilLinkGuard
    from sitl.link.signing import Signing

    key = bytes(range(32))
    offset = 1_750_000_000.0
    v = np.zeros(hil.N_IMU)
    v[hil.IMU_AZ], v[hil.IMU_P_ABS_PA], v[hil.IMU_FIELDS] = -9.8, 97000.0, hil.UPDATED_ALL
    g = np.array([47.0, 8.0, 400.0, 20.0, 0.0, -1.0, 1.0, 1.5, 3.0, 10.0])
    for frame, cls, fields in [
            (hil.encode_hil_sensor(42, v, 9, 1, 200), m.MAVLink_hil_sensor_message, (42, *_sensor_wire(v), 0)),
            (hil.encode_hil_gps(42, g, 9, 1, 200), m.MAVLink_hil_gps_message, (42, *_gps_wire(g), 0, 0))]:
        sealed = HilLinkGuard(None, Signing(key, unix_offset_s=offset), 4).seal(frame, 10.0)
        enc = _mav(1, 200, 9)
        enc.signing.secret_key, enc.signing.link_id, enc.signing.sign_outgoing = key, 4, True
        enc.signing.timestamp = int.from_bytes(sealed[-12:-6], "little")   # the guard's stamp
        assert sealed == bytes(cls(*fields).pack(enc))
        parser = m.MAVLink(None)
        parser.signing.secret_key, parser.signing.timestamp = key, 0
        msg = parser.parse_char(sealed)
        assert msg is not None and msg.get_signed() and parser.signing.goodsig_count == 1
        assert hil.without_signature(sealed) == frame


# ---------------------------------------------------------------- the one SI -> wire conversion

def _half_away(v: float, lo: int, hi: int) -> int:
    """Reference rounding of the wire's integers: exact half away from zero (Decimal), clamped;
    NaN -> 0, ±inf -> the range's end."""
    if math.isnan(v):
        return 0
    if math.isinf(v):
        return hi if v > 0 else lo
    return min(max(int(Decimal(v).to_integral_value(rounding=ROUND_HALF_UP)), lo), hi)


_ANY = st.floats(allow_nan=True, allow_infinity=True)
_ATTITUDE = st.floats(-4.0, 4.0)          # float32 fields: within the receive path's table


@settings(max_examples=400, deadline=None)
@given(st.integers(0, 2**53), st.lists(_ATTITUDE, min_size=6, max_size=6), st.lists(_ANY, min_size=9, max_size=9))
def test_state_fields_round_half_away_clamp_and_pack_as_pymavlink(t_us, att, si):
    """Both sides' SI -> wire conversion (the simulator's HIL_STATE, the autopilot's INS
    snapshot): integers exactly half away from zero and clamped, so pymavlink's struct packs
    every SI value, and the frame is byte-identical to pymavlink's of the reference fields."""
    f = hil.state_fields(t_us, *att, *si)
    lat, lon, alt, vn, ve, vd, fx, fy, fz = si
    mg = 1000.0 / hil.G0_M_S2
    ints = (_half_away(lat * 1e7, -I32, I32), _half_away(lon * 1e7, -I32, I32), _half_away(alt * 1000.0, -I32, I32),
            *(_half_away(v * 100.0, -I16, I16) for v in (vn, ve, vd)),
            *(_half_away(a * mg, -I16, I16) for a in (fx, fy, fz)))
    ref = (t_us, *(float(np.float32(a)) for a in att), *ints)
    assert f == ref
    assert encode_hil_state(f, 3, 1, 200) == _mav(1, 200, 3).hil_state_encode(*ref).pack(_mav(1, 200, 3))


def test_state_fields_rounding_at_the_half():
    one_below_half = math.nextafter(0.5, 0.0)     # floor(v + 0.5) would give 1 here
    assert hil.round_wire(one_below_half, -I16, I16) == 0
    assert [hil.round_wire(v, -I16, I16) for v in (0.5, 1.5, 2.5, -0.5, -1.5, -2.5)] == [1, 2, 3, -1, -2, -3]
    f = hil.state_fields(0, *([0.0] * 6), 1e-7 * 2.5, 0.0, 0.0025, 0.025, -0.025, 0.0, 0.0, 0.0, 0.0)
    assert f[hil.HS_LAT] == 3 and f[hil.HS_ALT] == 3 and f[hil.HS_VX] == 3 and f[hil.HS_VY] == -3
