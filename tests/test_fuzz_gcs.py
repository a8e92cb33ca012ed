"""Hostile input on the ground-station link: every datagram is dropped or refused, counted
under the right kind, and changes nothing else — in memory against the GroundStation core,
and over real UDP against the running autopilot's GCS socket during a lockstep flight whose
result must equal a clean run.

Each hostile datagram is built *as* one kind (the oracle is the construction, not the
parser), with the counters it must move: random bytes, short ones, truncated frames, bytes
after a frame, bad CRCs, unknown message ids, valid frames claiming the autopilot's own ids
or addressed to another system, and valid-looking requests that must be refused — PARAM_SET
with NaN/±inf, out-of-range values, unknown names or types; altitude targets (COMMAND_LONG,
COMMAND_INT, SET_POSITION_TARGET_GLOBAL_INT, guided MISSION_ITEM_INT) NaN, ±inf, huge or
below the floor; SET_MESSAGE_INTERVAL with NaN/±inf/absurd intervals or ids; unsupported
commands, a controller change or a disarm in flight; MAVLink 1 frames of those (understood,
and counted as MAVLink 1); and floods of heartbeats, parameter reads and whole-list
requests (answered at most every PARAM_LIST_MIN_S, so no reply flood). The frames that
are dropped carry requests that *would* change the flight if they got through (an in-range
gain, a 400 m target), so a leak shows as a different flight.

Hypothesis chooses the kinds, the fields and the special values; a numpy Generator seeded
by hypothesis fills the bulk bytes and each drawn template is sent in several variants
(the structure of tests/test_fuzz_hil.py, whose docstring says why).

The simulator opens no socket besides its HIL link (tests/test_fuzz_hil.py floods that one).
"""

from __future__ import annotations

import dataclasses
import json
import math
import socket
import struct
import subprocess
import threading
import time
from collections import Counter

import numpy as np
import pytest
from conftest import cli
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mav
from test_fuzz_hil import _follow, _udp_sockets

from autopilot import ground_station as gs
from autopilot.controller import ControllerParams
from autopilot.core import AutopilotCore
from autopilot.gcs_filter import GcsDrop, classify
from sitl import scenario
from sitl.flight import in_process, launcher
from sitl.link import hil
from sitl.simulator import SimulatorCore
from telemetry import metrics as tm
from telemetry import rundir
from telemetry.tlog import DROP_BUDGET, records

RX, REJ, TGT, CMD = "rx_messages", "param_rejected", "target_rejected", "command_refused"
#: kind -> the counters one datagram of it moves (each by one). ``drop:*``, rx_*, not_for_us
#: are the link's; the others the station's.
EXPECT: dict[str, tuple[str, ...]] = {
    "short": ("drop:too_short",), "junk": ("drop:not_mavlink",), "truncated": ("drop:bad_length",),
    "trailing": ("drop:bad_length",), "bad_crc": ("drop:bad_crc",), "unknown_msgid": ("drop:unknown_msgid",),
    "own_source": ("drop:wrong_source",), "not_for_us": (RX, "not_for_us"),
    "mavlink1": ("rx_mavlink1", RX, REJ), "param_nan": (RX, REJ), "param_range": (RX, REJ),
    "param_unknown": (RX, REJ), "param_type": (RX, REJ), "alt_bad": (RX, TGT, CMD), "target_bad": (RX, TGT),
    "frame_nan": (RX, CMD), "interval_bad": (RX, CMD), "cmd_refused": (RX, CMD), "mode_change": (RX, CMD, REJ),
    "flood": (RX,), "list_flood": (RX,),
}
KINDS = tuple(EXPECT)
LINK_KEYS = {"rx_messages", "rx_mavlink1", "not_for_us"}
GCS_ID, OWN = (255, 190), (hil.AUTOPILOT_SYSID, hil.AUTOPILOT_COMPID)
ROWS = ControllerParams().parameter_table()
NAMES = [r[0] for r in ROWS]
HANDLED = {mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, mav.MAV_CMD_GET_HOME_POSITION,
           mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAV_CMD_GET_MESSAGE_INTERVAL, mav.MAV_CMD_DO_CHANGE_ALTITUDE,
           mav.MAV_CMD_DO_REPOSITION, mav.MAV_CMD_DO_SET_MODE, mav.MAV_CMD_COMPONENT_ARM_DISARM,
           mav.MAV_CMD_PREFLIGHT_STORAGE, mav.MAV_CMD_MISSION_START, mav.MAV_CMD_DO_SET_MISSION_CURRENT}
STREAMS = sorted(gs.STREAM_DEFAULT_HZ)
ALT_FRAMES = (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_INT,
              mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
SPECIAL = (math.nan, math.inf, -math.inf)
F32_MAX = 3.4028234663852886e38
ALT_MAX = 5000.0                     # the autopilot's default --gcs-alt-max (floor 0)

spec = st.tuples(st.sampled_from(KINDS), st.integers(0, 2**32 - 1), st.integers(0, 1023),
                 st.floats(allow_nan=True, allow_infinity=True, width=32))


def _f32(v: float) -> float:
    return struct.unpack("<f", struct.pack("<f", v))[0]


def _big(x: float, floor: float) -> float:
    """A finite float32 magnitude ≥ ``floor`` + 1 derived from ``x``."""
    m = abs(x) if math.isfinite(x) else F32_MAX
    return min(floor + 1.0 + m, F32_MAX)


class Hostile:
    """Builds ground-station datagrams of a known kind."""

    def __init__(self) -> None:
        self.gcs = mav.MAVLink(None, srcSystem=GCS_ID[0], srcComponent=GCS_ID[1])
        self.own = mav.MAVLink(None, srcSystem=OWN[0], srcComponent=OWN[1])
        self.v1 = mav.MAVLink(None, srcSystem=GCS_ID[0], srcComponent=GCS_ID[1])
        self.v1.WIRE_PROTOCOL_VERSION = "1.0"

    def pack(self, msg, rng, packer=None) -> bytes:
        packer = packer or self.gcs
        packer.seq = int(rng.integers(0, 256))
        return bytes(msg.pack(packer))

    # -- messages that would change the flight if they got through ------------------------
    @staticmethod
    def dangerous(rng):
        if rng.integers(0, 2):
            name = NAMES[1 + int(rng.integers(0, 5))]          # BS_K1..BS_LAMBDA1, default ± 10 %
            i = NAMES.index(name)
            return mav.MAVLink_param_set_message(1, 1, name.encode(), ROWS[i][1] * float(rng.uniform(0.9, 1.1)),
                                                 gs.REAL32)
        return mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_DO_CHANGE_ALTITUDE, 0,
                                                float(rng.uniform(300.0, 450.0)), 0, 0, 0, 0, 0, 0)

    # -- messages that must be refused ---------------------------------------------------
    def param_refused(self, kind: str, rng, i: int, x: float):
        k = int(rng.integers(0, len(NAMES)))
        name, lo, hi = NAMES[k], ROWS[k][2], ROWS[k][3]
        if kind == "param_nan":
            return mav.MAVLink_param_set_message(1, 1, name.encode(), SPECIAL[i % 3] if math.isfinite(x) else x,
                                                 gs.REAL32)
        if kind == "param_range":
            v = _big(x, hi) if i & 1 else -_big(x, max(-lo, 0.0))
            return mav.MAVLink_param_set_message(1, 1, name.encode(), v, gs.REAL32)
        if kind == "param_unknown":
            junk = "".join(chr(65 + int(c)) for c in rng.integers(0, 26, 1 + i % 16))
            if junk in NAMES:
                junk += "_X"
            return mav.MAVLink_param_set_message(0, 0, junk.encode(), float(rng.normal()), gs.REAL32)
        ptype = 1 + int(rng.integers(0, 10))
        if ptype == gs.REAL32:
            ptype = 10
        return mav.MAVLink_param_set_message(1, 1, name.encode(), ROWS[k][1], ptype)

    def alt_bad(self, rng, i: int, x: float):
        w = i % 3
        if w == 0:
            alt = x if not math.isfinite(x) else SPECIAL[i % 3]
        elif w == 1:
            alt = -_big(x, 0.0)
        else:
            alt = _big(x, ALT_MAX)
        frame = ALT_FRAMES[int(rng.integers(0, 4))]
        if i & 4 or not math.isfinite(alt):   # COMMAND_INT: a non-finite z = no altitude part
            return mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_DO_CHANGE_ALTITUDE, 0, alt, frame, 0, 0, 0, 0, 0)
        return mav.MAVLink_command_int_message(1, 1, frame, mav.MAV_CMD_DO_REPOSITION, 0, 0, -1, 0, 0, 0,
                                               0, 0, alt)          # NaN here would mean "no altitude part"

    def target_bad(self, rng, i: int, x: float):
        alt = (x if not math.isfinite(x) else SPECIAL[i % 3]) if i % 3 == 0 else \
            (-_big(x, 0.0) if i % 3 == 1 else _big(x, ALT_MAX))
        frame = ALT_FRAMES[2 + int(rng.integers(0, 2))]
        if i & 8:
            return mav.MAVLink_set_position_target_global_int_message(0, 1, 1, frame, 0, 0, 0, alt,
                                                                     0, 0, 0, 0, 0, 0, 0, 0)
        return mav.MAVLink_mission_item_int_message(1, 1, 0, frame, mav.MAV_CMD_NAV_WAYPOINT, 2, 1, 0, 0, 0, 0,
                                                    0, 0, alt)

    def command_refused(self, kind: str, rng, i: int, x: float):
        def cl(cmd, *p):
            p = list(p) + [0.0] * (7 - len(p))
            return mav.MAVLink_command_long_message(1, 1, cmd, 0, *p)
        special = x if not math.isfinite(x) else SPECIAL[i % 3]
        if kind == "frame_nan":
            return cl(mav.MAV_CMD_DO_CHANGE_ALTITUDE, 300.0, special if i & 1 else _big(x, 2**31))
        if kind == "interval_bad":
            w = i % 4
            if w == 0:
                return cl(mav.MAV_CMD_SET_MESSAGE_INTERVAL, STREAMS[i % len(STREAMS)], special)
            if w == 1:
                return cl(mav.MAV_CMD_SET_MESSAGE_INTERVAL, STREAMS[i % len(STREAMS)], _big(x, 3e9))
            if w == 2:
                return cl(mav.MAV_CMD_SET_MESSAGE_INTERVAL, special, 1000.0)
            return cl(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 12_000 + i, 1000.0)    # no such stream
        if kind == "mode_change":
            return cl(mav.MAV_CMD_DO_SET_MODE, 1, 1 + (i & 1))               # ACFB or PID, in flight
        w = i % 6
        if w == 0:
            return cl(mav.MAV_CMD_MISSION_START, 0, 0)                        # no mission
        if w == 1:
            return cl(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)                    # disarm in flight
        if w == 2:
            return cl(mav.MAV_CMD_REQUEST_MESSAGE, 12_000 + i)                # nothing to send
        if w == 3:
            return cl(mav.MAV_CMD_PREFLIGHT_STORAGE, 3 + i % 90)              # no such action
        if w == 4:
            return cl(mav.MAV_CMD_DO_SET_MISSION_CURRENT, i)                  # no mission
        cmd = int(rng.integers(0, 65536))
        while cmd in HANDLED:
            cmd += 1
        return cl(cmd, float(rng.normal()), special)

    # -- one datagram ----------------------------------------------------------------------
    def build(self, kind: str, rng: np.random.Generator, i: int, x: float) -> bytes:
        if kind == "short":
            return rng.bytes(i % 8)
        if kind == "junk":
            b = bytearray(rng.bytes(8 + i % 293))
            if b[0] in (0xFD, 0xFE):
                b[0] = 0x55 ^ (i & 1)
            return bytes(b)
        if kind == "truncated":
            f = self.pack(self.dangerous(rng), rng)
            return f[: 8 + i % (len(f) - 8)]
        if kind == "trailing":
            tail = bytearray(rng.bytes(1 + i % 40))
            if tail[0] in (0xFD, 0xFE):
                tail[0] = 0
            return self.pack(self.dangerous(rng), rng) + bytes(tail)
        if kind == "bad_crc":
            f = bytearray(self.pack(self.dangerous(rng), rng))
            f[10 + i % (len(f) - 10)] ^= 1 << int(rng.integers(0, 8))
            return bytes(f)
        if kind == "unknown_msgid":
            msgid = int(rng.integers(1, 2**24))
            while msgid in mav.mavlink_map:
                msgid += 1
            fake = hil.MessageLayout(msgid, int(rng.integers(0, 256)), None, (), 0)
            return hil.frame(fake, rng.bytes(1 + i % 255), int(rng.integers(0, 256)), *GCS_ID)
        if kind == "own_source":
            return self.pack(self.dangerous(rng), rng, self.own)
        if kind == "not_for_us":
            m = self.dangerous(rng)
            m.target_system = 2 + int(rng.integers(0, 254))
            return self.pack(m, rng)
        if kind == "mavlink1":
            k = ("param_nan", "param_range", "param_unknown", "param_type")[i % 4]
            self.v1.seq = int(rng.integers(0, 256))
            return bytes(self.param_refused(k, rng, i, x).pack(self.v1, force_mavlink1=True))
        if kind.startswith("param_"):
            return self.pack(self.param_refused(kind, rng, i, x), rng)
        if kind == "alt_bad":
            return self.pack(self.alt_bad(rng, i, x), rng)
        if kind == "target_bad":
            return self.pack(self.target_bad(rng, i, x), rng)
        if kind in ("frame_nan", "interval_bad", "cmd_refused", "mode_change"):
            return self.pack(self.command_refused(kind, rng, i, x), rng)
        if kind == "flood":
            if i & 1:
                return self.pack(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID,
                                                               0, 0, 0, 3), rng)
            return self.pack(mav.MAVLink_param_request_read_message(1, 1, b"", i % len(NAMES)), rng)
        if kind == "list_flood":    # one datagram asking for len(NAMES) answers
            return self.pack(mav.MAVLink_param_request_list_message(1, 1), rng)
        raise AssertionError(kind)


HOSTILE = Hostile()


def observed(report: dict, link: int = 0) -> Counter:
    """The counters of EXPECT from a GroundStation.report() (as in autopilot_report.json)."""
    ln = report["links"][link]
    c = Counter({k: v for k, v in ln.items() if k.startswith("drop:") or k in LINK_KEYS})
    c.update({k: report[k] for k in (REJ, TGT, CMD) if k in report})
    return +c


# ---------------------------------------------------------------- the builders themselves

def test_hostile_builders_make_what_they_claim():
    """Independent check of the oracle: pymavlink reads the valid ones (and sees the target
    and values they claim), the dropped ones classify as claimed."""
    parser = mav.MAVLink(None)
    rng = np.random.default_rng(0)
    drops = {k: v[0][5:] for k, v in EXPECT.items() if v[0].startswith("drop:")}
    for seed in range(40):
        for kind in KINDS:
            data = HOSTILE.build(kind, rng, seed * 7 + 3, float(rng.normal()) * 10 ** int(rng.integers(0, 30)))
            why, v1 = classify(data, OWN)
            if kind in drops:
                assert why is not None and why.value == drops[kind], (kind, why)
                continue
            assert why is None and v1 == (kind == "mavlink1"), kind
            msgs = parser.parse_buffer(data)
            assert msgs and len(msgs) == 1 and msgs[0].get_type() != "BAD_DATA", kind
    assert classify(HOSTILE.pack(Hostile.dangerous(rng), rng), OWN) == (None, 0)


# ---------------------------------------------------------------- the core in memory

def _flying_station():
    """A GroundStation that has seen a flying autopilot (t = 10 s), with one udpin client."""
    sc = dataclasses.replace(scenario.load(), duration_s=20.0)
    params = ControllerParams()
    sim, ap = SimulatorCore(sc), AutopilotCore(params, sc)
    state = sim.state_frame()
    assert ap.receive(state, 0.0) is not None
    station = gs.GroundStation(params, gs.GcsConfig(storage=True))
    station.add_link("fuzz", None)
    snap = ap.snapshot(0.0)
    station.handle_timer(100.0, snap)
    assert station.flying
    return station, snap


_CORE = {}


@settings(max_examples=300, deadline=None, database=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(batch=st.lists(spec, min_size=1, max_size=60))
def test_core_refuses_and_counts_every_hostile_datagram(batch):
    if "station" not in _CORE:
        _CORE["station"] = _flying_station()
    station, snap = _CORE["station"]
    before = observed(station.report())
    intervals = dict(station.links[0].interval_s)
    expected = Counter()
    for kind, seed, i, x in batch:
        data = HOSTILE.build(kind, np.random.default_rng(seed), i, x)
        station.receive_datagram(0, data, ("127.0.0.1", 40000), 101.0, snap)
        expected.update(EXPECT[kind])
    assert observed(station.report()) - before == expected
    # nothing else moved: no request for the autopilot, same parameters, streams and target
    assert station.next_event() is None
    assert station.params == ControllerParams() and station.target_alt_m is None
    assert station.links[0].interval_s == intervals and not station.mission_active
    assert station.links[0].stats["handler_errors"] == 0
    station.datagrams_to_send()
    station.pop_log()


@settings(max_examples=300, deadline=None, database=None, derandomize=True)
@given(data=st.binary(max_size=300))
def test_core_never_raises_on_arbitrary_bytes(data):
    if "raw" not in _CORE:
        _CORE["raw"] = _flying_station()
    station, snap = _CORE["raw"]
    station.receive_datagram(0, data, ("127.0.0.1", 40000), 101.0, snap)
    assert station.next_event() is None
    station.datagrams_to_send()


def test_drops_are_told_once_per_burst_and_refusal_texts_are_rate_limited():
    station, snap = _flying_station()
    station.datagrams_to_send()
    rng = np.random.default_rng(1)
    t = 101.0
    for k in range(5000):                      # 5000 bad CRCs and 5000 refused PARAM_SETs in 1 s
        station.receive_datagram(0, HOSTILE.build("bad_crc", rng, k, 0.0), ("127.0.0.1", 40000), t + k * 2e-4, snap)
        station.receive_datagram(0, HOSTILE.build("param_range", rng, k, 1.0), ("127.0.0.1", 40000),
                                 t + k * 2e-4, snap)
    assert station.pop_log() == [
        "autopilot: GCS link: dropped datagram (bad_crc); further ones are summarised at most every 1 s"]
    texts = [m for _, b, _ in station.datagrams_to_send() for m in mav.MAVLink(None).parse_buffer(b) or []
             if m.get_type() == "STATUSTEXT"]
    assert 0 < len(texts) <= gs.TEXT_BURST + 2 * gs.TEXT_RATE_HZ + 2     # chunks of a long text count twice
    assert station.report()[REJ] == 5000 and station.dropped == {"bad_crc": 5000}
    station.handle_timer(t + 3.0, snap)
    (line,) = station.pop_log()
    assert "4999 x dropped datagram (bad_crc)" in line and "(total 5000)" in line
    sent = [m.text for _, b, _ in station.datagrams_to_send() for m in mav.MAVLink(None).parse_buffer(b) or []
            if m.get_type() == "STATUSTEXT"]
    assert any("suppressed" in s for s in sent)                  # what was held back is announced
    assert station.report()["statustext_suppressed"] > 4900


# ---------------------------------------------------------------- the running autopilot

N_DATAGRAMS = 100_000
FLIGHT_S = 150.0
TEMPLATES = 8                    # hypothesis-drawn templates per example
VARIANTS = 25                    # datagrams per template
PER_EXAMPLE = TEMPLATES * VARIANTS
RX_QUEUE_LIMIT = 64 * 1024       # bytes waiting in the autopilot's GCS socket before the sender pauses
HIL_JUNK = 10                    # short datagrams at the HIL socket before the flood


class Drain(threading.Thread):
    """Reads (and counts) what the autopilot sends back to the fuzzing socket."""

    def __init__(self, sock: socket.socket) -> None:
        super().__init__(daemon=True)
        self.sock, self.stop = sock, threading.Event()
        self.count, self.texts, self.bytes = Counter(), [], 0
        sock.settimeout(0.2)

    def run(self) -> None:
        buf = bytearray(2048)
        while not self.stop.is_set():
            try:
                n = self.sock.recv_into(buf)
            except OSError:          # the timeout, or an ICMP error
                continue
            self.bytes += n
            if n >= 12 and buf[0] == 0xFD:
                msgid = buf[7] | buf[8] << 8 | buf[9] << 16
                self.count[msgid] += 1
                if msgid == mav.MAVLINK_MSG_ID_STATUSTEXT:
                    self.texts.append(bytes(buf[10:10 + buf[1]]))


@pytest.mark.e2e
def test_hostile_flood_at_the_running_autopilot_gcs_socket_changes_nothing(tmp_path, procs, env):
    sc = dataclasses.replace(scenario.load(), duration_s=FLIGHT_S)
    params = ControllerParams()
    clean = in_process.fly_compiled(sc, params)               # = the in-process MAVLink loop, bit for bit
    port, gport = launcher.free_udp_port(), launcher.free_udp_port()
    dur = ["--duration", repr(FLIGHT_S)]
    ap = subprocess.Popen(cli("autopilot", "--hil", f"udpin:127.0.0.1:{port}", "--out", str(tmp_path),
                              "--gcs", f"udpin:127.0.0.1:{gport}", "--idle-exit", "120", *dur),
                          stderr=subprocess.PIPE, text=True, env=env)
    procs.append(ap)
    sim = subprocess.Popen(cli("sim", "--hil", f"udpout:127.0.0.1:{port}", "--out", str(tmp_path),
                               "--timeout", "60", *dur), stderr=subprocess.PIPE, text=True, env=env)
    procs.append(sim)
    ap_lines, sim_lines = [], []
    _follow(ap.stderr, ap_lines, threading.Event(), "\0")
    flying = threading.Event()
    _follow(sim.stderr, sim_lines, flying, "sim t=   10.0")
    assert flying.wait(180), "".join(sim_lines[-20:])
    assert any(f"udpin:127.0.0.1:{gport} on 127.0.0.1:{gport} (loopback)" in ln for ln in ap_lines), ap_lines

    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    tx.bind(("127.0.0.1", 0))
    drain = Drain(tx)
    drain.start()
    addr = ("127.0.0.1", gport)
    sent, total = Counter(), Counter()
    t0 = time.monotonic()

    @settings(max_examples=N_DATAGRAMS // PER_EXAMPLE, deadline=None, database=None, derandomize=True,
              phases=[Phase.generate], suppress_health_check=list(HealthCheck))
    @given(batch=st.lists(spec, min_size=TEMPLATES, max_size=TEMPLATES))
    def flood(batch):
        for kind, seed, i, x in batch:
            rng = np.random.default_rng(seed)
            for v in range(VARIANTS):
                tx.sendto(HOSTILE.build(kind, rng, (i + 37 * v) % 1024, x), addr)
            for key in EXPECT[kind]:
                sent[key] += VARIANTS
            total[kind] += VARIANTS
        while _udp_sockets().get(gport, (0, 0))[0] >= RX_QUEUE_LIMIT:   # pace: never overflow it
            time.sleep(0.001)
        assert ap.poll() is None, f"the autopilot ended under the flood after {total}"

    hello = HOSTILE.build("flood", np.random.default_rng(0), 1, 0.0)     # a heartbeat: the link learns us
    assert classify(hello, OWN) == (None, 0) and hello[7] == mav.MAVLINK_MSG_ID_HEARTBEAT
    tx.sendto(hello, addr)
    sent[RX] += 1
    time.sleep(0.2)
    for k in range(HIL_JUNK):            # a few on the HIL link: the ground station hears of them
        tx.sendto(bytes(k % 12), ("127.0.0.1", port))   # (before the flood spends the STATUSTEXT budget)
    time.sleep(0.2)
    flood()
    fuzz_s = time.monotonic() - t0
    n = sum(total.values())
    assert n >= N_DATAGRAMS
    assert sim.poll() is None, f"the flight ended before the flood did ({fuzz_s:.1f} s)"
    time.sleep(0.5)
    assert _udp_sockets()[gport][1] == 0, "kernel dropped datagrams at the autopilot's GCS socket"

    assert sim.wait(timeout=300) == 0, "".join(sim_lines[-20:])     # no hang, no crash
    ap.terminate()
    assert ap.wait(timeout=30) == 0, "".join(ap_lines[-20:])
    drain.stop.set()
    drain.join(timeout=5)
    rep = json.loads((tmp_path / "autopilot_report.json").read_text())
    g = rep["gcs"]
    assert rep["errors"] == 0 and g["errors"] == 0 and g["links"][0].get("handler_errors", 0) == 0
    assert rep["rejected"] == {"wrong_peer": HIL_JUNK}      # not the flight's simulator (issue 11)
    # counters match what was sent, kind by kind
    assert observed(g) == sent, (observed(g), sent)
    assert g["dropped"] == {k[5:]: v for k, v in sent.items() if k.startswith("drop:")}
    assert g["links"][0]["rx_errors"] == sum(g["dropped"].values())
    # logged once per burst: a handful of lines per kind, not one per datagram; the STATUSTEXTs
    # the ground station saw are rate-limited too, and the replies are no flood
    drop_lines = [ln for ln in ap_lines if "dropped datagram" in ln]
    assert 0 < len(drop_lines) <= len(GcsDrop) * (fuzz_s / gs.DROP_LOG_S + 2)
    assert 0 < len(drain.texts) <= 2 * (gs.TEXT_BURST + gs.TEXT_RATE_HZ * (fuzz_s + 5))
    told = b"".join(drain.texts)
    assert b"GCS link: dropped datagram (" in told and b"HIL link: dropped datagram (wrong_peer)" in told
    assert sum(drain.count.values()) < 2 * n
    lists = g["links"][0].get("param_list_throttled", 0)
    assert total["list_flood"] - (fuzz_s / gs.PARAM_LIST_MIN_S + 2) <= lists < total["list_flood"]
    # nothing applied, and gcs.tlog holds the accepted ones and at most DROP_BUDGET drops
    assert json.loads((tmp_path / "gcs_events.json").read_text()) == []
    tl = g["tlog"]
    drops = sum(g["dropped"].values())
    assert tl["dropped_logged"] == DROP_BUDGET and tl["dropped_unlogged"] == drops - DROP_BUDGET
    recs = records(tmp_path / "gcs.tlog")                 # every frame accepted and sent, DROP_BUDGET drops
    assert len(recs) == tl["frames"] == (1 + n - drops) + g["links"][0]["tx"] + DROP_BUDGET   # 1: hello
    # the flight flown meanwhile is the clean flight, bit for bit
    _, simh = rundir.read_sim(tmp_path)
    _, aph, _ = rundir.read_autopilot(tmp_path)
    assert np.array_equal(simh, clean.sim) and np.array_equal(aph, clean.ap)
    got = tm.compute(simh, aph, False, sc.duration_s, sc.disturbances.pulse_start_s)
    assert got == clean.metrics
    print(f"GCS fuzz: {n} datagrams in {fuzz_s:.1f} s, {dict(total)}; counters {dict(observed(g))}; "
          f"replies {sum(drain.count.values())}, STATUSTEXT {len(drain.texts)}, log lines {len(drop_lines)}; "
          f"gcs.tlog {(tmp_path / 'gcs.tlog').stat().st_size} B {tl}")
