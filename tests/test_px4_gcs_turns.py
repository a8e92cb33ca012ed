"""The PX4 ground station's turns on the lockstep clock (sitl/px4/gcs_turns.py), sans-IO: what a
turn reads is a prefix of PX4's stream fixed by PX4's stamps, not by when datagrams came."""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mav

from sitl.px4 import gcs
from sitl.px4.gcs_turns import LAG_S, PING_MSG_ID, TURN_S, GcsTurns

PX4 = mav.MAVLink(None, srcSystem=2, srcComponent=1)
OTHER = mav.MAVLink(None, srcSystem=9, srcComponent=1)

FLAGS = (mav.ESTIMATOR_ATTITUDE | mav.ESTIMATOR_VELOCITY_VERT | mav.ESTIMATOR_POS_HORIZ_ABS
         | mav.ESTIMATOR_POS_VERT_ABS)


def _hb(base=0, custom=0, link=PX4):
    return mav.MAVLink_heartbeat_message(1, 12, base, custom, 3, 3).pack(link)


def _att(t_ms):
    return mav.MAVLink_attitude_message(t_ms, 0, 0.06, 0, 0, 0, 0).pack(PX4)


def _est(t_s, flags=FLAGS):
    return mav.MAVLink_estimator_status_message(int(t_s * 1e6), flags, 0, 0, 0, 0, 0, 0, 0, 0).pack(PX4)


def _gpos(t_ms):
    return mav.MAVLink_global_position_int_message(t_ms, 473977420, 85455940, 350000, 0, 2189, 0, 0, 0).pack(PX4)


def _decode(frames):
    p = mav.MAVLink(None)
    return [p.decode(bytearray(f)) for f in frames]


def _turns():
    return GcsTurns(gcs.GroundStation(((0.0, 450.0),), 0.0, target_system=2))


def test_no_turn_before_px4_stamps_anything_and_missed_turns_are_not_made_up():
    t = _turns()
    t.datagram(_hb())
    assert not t.turn_due(0.5)                  # only a HEARTBEAT: nothing stamped yet
    assert t.next_turn_s == 0.6
    t.datagram(_est(0.55))
    assert not t.turn_due(0.59)
    assert t.turn_due(0.93) and t.next_turn_s == 0.9   # the grid point the clock passed last
    assert not t.informed()                    # the stream is at 0.55, the turn reads to 0.8
    t.datagram(_est(0.85))
    assert t.informed()
    t.turn()
    assert t.next_turn_s == 0.9 + TURN_S


def test_a_turn_reads_exactly_the_stream_up_to_turn_minus_lag():
    t = _turns()
    for frame in (_hb(), _est(1.0, 0), _att(1250), _att(1300)):
        t.datagram(frame)
    assert t.turn_due(1.5)
    assert t.next_turn_s == 1.5 and not t.informed()   # stream only to 1.3 < 1.5 - LAG_S
    t.datagram(_hb())                          # unstamped: takes 1.3, does not inform
    assert not t.informed()
    t.datagram(_att(1450))                     # 1.45 > 1.4: everything up to 1.4 has come
    assert t.informed()
    out = _decode(t.turn())
    # the ground station saw the heartbeat and the messages stamped <= 1.4, not the one at 1.45
    assert t.gs.px4_time_s == 1.3 and t.gs.phase == "wait_aligned"
    assert [m.get_type() for m in out][-1] == "COMMAND_LONG"          # the barrier ping, last
    assert out[-1].command == mav.MAV_CMD_GET_MESSAGE_INTERVAL and out[-1].param1 == PING_MSG_ID
    assert {"HEARTBEAT", "MANUAL_CONTROL"} <= {m.get_type() for m in out}
    assert t.awaiting_ping
    t.datagram(mav.MAVLink_message_interval_message(PING_MSG_ID, 1_000_000).pack(PX4))
    assert not t.awaiting_ping                 # PX4's receiver has taken all of it


def test_the_same_stream_cut_differently_into_datagrams_gives_the_same_answers():
    stream = [_hb(), _est(1.0, 0), _att(1100), _est(1.2), _gpos(1250), _att(1300), _hb(), _att(1420),
              _gpos(1480), _att(1560), _att(1650)]

    def run(chunks):
        t = _turns()
        answers, i = [], 0
        for now in (1.5, 1.6, 1.7):
            while i < len(chunks) and not (t.turn_due(now) and t.informed()):
                t.datagram(chunks[i])
                i += 1
            if t.turn_due(now):
                answers.append([m.get_type() for m in _decode(t.turn())])
        return answers, [e["event"] for e in t.gs.events]

    one = run(stream)
    joined = run([b"".join(stream[:5]), b"".join(stream[5:9]), *stream[9:]])
    assert one == joined and one[1][-2:] == ["position_valid", "sent"] and any("COMMAND_LONG" in a for a in one[0])


def test_real_time_hands_everything_over_at_once_without_ping():
    t = GcsTurns(gcs.GroundStation(((0.0, 450.0),), 0.0, target_system=2), lockstep=False)
    t.datagram(_hb())
    t.datagram(_att(1000))
    assert not t.turn_due(5.0)
    out = _decode(t.turn())
    assert "COMMAND_LONG" not in [m.get_type() for m in out] and not t.awaiting_ping
    assert {"HEARTBEAT", "MANUAL_CONTROL"} <= {m.get_type() for m in out}


def test_foreign_systems_and_junk_are_counted_not_taken():
    t = _turns()
    t.datagram(_hb(link=OTHER))
    t.datagram(b"\x00\x01garbage")
    t.datagram(_att(950))
    assert t.foreign == 1 and t.bad_bytes > 0
    assert t.turn_due(1.0) and t.informed() and not t.gs.events   # nothing of PX4's yet but ATTITUDE
    assert LAG_S == 0.1 and TURN_S == 0.1
