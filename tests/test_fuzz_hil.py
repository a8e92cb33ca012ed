"""Hostile input on the HIL link: every datagram is refused, counted under the right kind,
and changes nothing else — in memory against both cores, and over real UDP against both
running processes during a lockstep flight whose result must equal a clean run.

Each hostile datagram is built *as* one kind (the oracle is the construction, not the
decoder): random bytes, truncated frames, bad CRCs, signed frames, MAVLink 1 frames,
unknown message ids, the other direction's message, valid frames from the wrong system or
component, NaN/inf or physically impossible values, replayed/out-of-order time_usec.
Hypothesis chooses the kinds, the fields they corrupt and the special values (NaN, ±inf,
huge, boundary); a numpy Generator seeded by hypothesis fills the bulk bytes cheaply, and
each drawn template is sent in several variants (hypothesis costs ~75 µs a draw; the
over-UDP test needs 200,000 datagrams while a flight is still in the air).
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
from conftest import cli, took
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v10 import common as m1

from autopilot.controller import ControllerParams
from autopilot.core import AutopilotCore
from sitl import scenario
from sitl.flight import in_process, launcher
from sitl.link import hil
from sitl.link.hil import Drop
from sitl.link.ratelimit import BurstLog
from sitl.simulator import SimulatorCore
from telemetry import metrics as tm
from telemetry import rundir
from telemetry.tlog import DROP_BUDGET, records

AP, SIM = "autopilot", "sim"
EXPECT = {
    "short": Drop.TOO_SHORT, "junk": Drop.NOT_MAVLINK2, "mavlink1": Drop.NOT_MAVLINK2,
    "truncated": Drop.BAD_LENGTH, "bad_crc": Drop.BAD_CRC, "signed": Drop.SIGNED,
    "unknown_msgid": Drop.UNKNOWN_MSG, "wrong_direction": Drop.UNKNOWN_MSG,
    "wrong_source": Drop.WRONG_SOURCE, "not_finite": Drop.NOT_FINITE,
    "out_of_range": Drop.OUT_OF_RANGE, "stale_time": Drop.STALE_TIME,
}
KINDS = tuple(EXPECT)
#: AP-bound frames carry time_usec below this (the fuzz starts once the flight passed 10 s,
#: so they are all in the autopilot's past); sim-bound ones are never a multiple of 1 ms.
AP_STALE_BEFORE_US = 9_000_000
SPECIAL = (math.nan, math.inf, -math.inf)
F32_MAX = 3.4028234663852886e38

spec = st.tuples(st.sampled_from(KINDS), st.integers(0, 2**32 - 1), st.integers(0, 1023),
                 st.floats(allow_nan=True, allow_infinity=True, width=32))


def _f32(v: float) -> float:
    return struct.unpack("<f", struct.pack("<f", v))[0]


class Hostile:
    """Builds datagrams of a known refusal kind for one receiver (the autopilot or the sim)."""

    def __init__(self, target: str) -> None:
        self.target = target
        if target == AP:   # the autopilot takes HIL_STATE from the simulator
            self.layout, self.other = hil.HIL_STATE, hil.HIL_ACTUATOR_CONTROLS
            self.src = (hil.SIM_SYSID, hil.SIM_COMPID)
        else:
            self.layout, self.other = hil.HIL_ACTUATOR_CONTROLS, hil.HIL_STATE
            self.src = (hil.AUTOPILOT_SYSID, hil.AUTOPILOT_COMPID)

    # -- valid content ---------------------------------------------------------------------
    def _time(self, rng) -> int:
        if self.target == AP:
            return int(rng.integers(0, AP_STALE_BEFORE_US))
        return int(rng.integers(0, 2**40)) * 1000 + int(rng.integers(1, 1000))

    @staticmethod
    def _state_fields(rng, t: int) -> list:
        f = [t]
        f += [float(v) for v in rng.uniform(-3.1, 3.1, 3)] + [float(v) for v in rng.uniform(-19.9, 19.9, 3)]
        f += [int(rng.integers(-900_000_000, 900_000_001)), int(rng.integers(-1_800_000_000, 1_800_000_001)),
              int(rng.integers(-1_000_000_000, 1_000_000_001))]
        f += [int(v) for v in rng.integers(-17_000, 17_001, 6)]
        return f

    @staticmethod
    def _controls(rng) -> list:
        return [float(v) for v in rng.uniform(-1.0, 1.0, 16)]

    def _own(self, rng, t: int, src=None, state=None, controls=None) -> bytes:
        sysid, compid = src or self.src
        seq = int(rng.integers(0, 256))
        if self.layout is hil.HIL_STATE:
            return hil.encode_hil_state(tuple(state or self._state_fields(rng, t)), seq, sysid, compid)
        return hil.encode_hil_actuator_controls(t, controls or self._controls(rng), int(rng.integers(0, 256)),
                                                int(rng.integers(0, 2**63)), seq, sysid, compid)

    def _valid_any(self, rng) -> bytes:
        return self._own(rng, self._time(rng))

    # -- one datagram ----------------------------------------------------------------------
    def build(self, kind: str, rng: np.random.Generator, i: int, x: float) -> bytes:
        if kind == "short":
            return rng.bytes(i % 12)
        if kind == "junk":
            b = bytearray(rng.bytes(12 + i % 270))
            if b[0] == 0xFD:
                b[0] = 0xFE ^ (i & 1)
            return bytes(b)
        if kind == "mavlink1":   # a well-formed MAVLink 1 HIL_STATE (magic 0xFE)
            payload = hil.HIL_STATE_PACK.pack(*self._state_fields(rng, self._time(rng)))
            head = bytes((0xFE, len(payload), i & 0xFF, self.src[0], self.src[1], hil.HIL_STATE.msgid))
            crc = hil.x25_crc(head[1:] + payload + bytes((hil.HIL_STATE.crc_extra,)))
            return head + payload + crc.to_bytes(2, "little")
        if kind == "truncated":
            f = self._valid_any(rng)
            return f[: 12 + i % (len(f) - 12)]
        if kind == "bad_crc":
            f = bytearray(self._valid_any(rng))
            pos = 10 + i % (len(f) - 10)
            f[pos] ^= 1 << int(rng.integers(0, 8))
            return bytes(f)
        if kind == "signed":
            f = bytearray(self._valid_any(rng))
            n = f[1]
            f[2] = 0x01
            crc = hil.x25_crc(bytes(f[1:10 + n]) + bytes((self.layout.crc_extra,)))
            return bytes(f[:10 + n]) + crc.to_bytes(2, "little") + rng.bytes(13)
        if kind == "unknown_msgid":
            msgid = int(rng.integers(1, 2**24))
            while msgid in (hil.MSG_HEARTBEAT.id, hil.HIL_STATE.msgid, hil.HIL_ACTUATOR_CONTROLS.msgid):
                msgid += 1
            fake = hil.MessageLayout(msgid, int(rng.integers(0, 256)), None, (), 0)
            return hil.frame(fake, rng.bytes(1 + i % 255), int(rng.integers(0, 256)), *self.src)
        if kind == "wrong_direction":
            t = self._time(rng)
            if self.other is hil.HIL_STATE:
                return hil.encode_hil_state(tuple(self._state_fields(rng, t)), 0, *self.src)
            return hil.encode_hil_actuator_controls(t, self._controls(rng), 0, 0, 0, *self.src)
        if kind == "wrong_source":
            sysid, compid = self.src
            if i & 1:
                sysid = (sysid + 1 + int(rng.integers(0, 255))) % 256
            else:
                compid = (compid + 1 + int(rng.integers(0, 255))) % 256
            return self._own(rng, self._time(rng), src=(sysid, compid))
        if kind == "not_finite":
            bad = x if not math.isfinite(x) else SPECIAL[i % 3]
            t = self._time(rng)
            if self.layout is hil.HIL_STATE:
                f = self._state_fields(rng, t)
                f[1 + i % 6] = bad
                return self._own(rng, t, state=f)
            c = self._controls(rng)
            c[i % 16] = bad
            return self._own(rng, t, controls=c)
        if kind == "out_of_range":
            mag = abs(x) if math.isfinite(x) else F32_MAX
            sign = -1 if i & 64 else 1
            t = self._time(rng)
            if self.layout is hil.HIL_ACTUATOR_CONTROLS:
                c = self._controls(rng)
                c[i % 16] = sign * min(max(mag, 1.001), F32_MAX)
                return self._own(rng, t, controls=c)
            f = self._state_fields(rng, t)
            which = i % 9
            if which < 3:      # attitude beyond π
                f[1 + which] = sign * min(max(mag, 3.2), F32_MAX)
            elif which < 6:    # body rate beyond 20 rad/s
                f[1 + which] = sign * min(max(mag, 20.5), F32_MAX)
            elif which == 6:   # latitude, longitude or altitude beyond their bounds
                j = int(rng.integers(0, 3))
                lo = (hil.LAT_MAX_DEGE7, hil.LON_MAX_DEGE7, hil.ALT_MAX_MM)[j] + 1
                f[7 + j] = sign * int(rng.integers(lo, 2**31))
            elif which == 7:   # speed beyond 300 m/s
                f[10:13] = [0, 0, 0]
                f[10 + int(rng.integers(0, 3))] = sign * int(rng.integers(hil.SPEED_MAX_CM_S + 1, 32768))
            else:              # specific force beyond 30 g
                f[13:16] = [0, 0, 0]
                f[13 + int(rng.integers(0, 3))] = sign * int(rng.integers(hil.ACC_MAX_MG + 1, 32768))
            return self._own(rng, t, state=f)
        if kind == "stale_time":
            return self._valid_any(rng)
        raise AssertionError(kind)


HOSTILE = {AP: Hostile(AP), SIM: Hostile(SIM)}


# ---------------------------------------------------------------- the builders themselves

def test_hostile_builders_make_what_they_claim():
    """Independent check of the oracle on a few: pymavlink reads our MAVLink 1 frames, the
    valid-looking ones decode, the broken ones do not."""
    parser = m1.MAVLink(None)
    rng = np.random.default_rng(0)
    for target in (AP, SIM):
        h = HOSTILE[target]
        for seed in range(20):
            v1 = h.build("mavlink1", rng, seed, 0.0)
            msgs = parser.parse_buffer(v1)
            assert msgs and msgs[0].get_type() == "HIL_STATE"
            for kind in ("wrong_source", "not_finite", "out_of_range", "stale_time", "wrong_direction"):
                f = hil.decode(h.build(kind, rng, int(rng.integers(0, 1024)), float(rng.normal())))
                assert isinstance(f, hil.Frame), kind
            assert hil.decode(h.build("truncated", rng, seed, 0.0)) is Drop.BAD_LENGTH


# ---------------------------------------------------------------- cores in memory

def _primed_cores():
    """A lockstep simulator at step 0 and an autopilot that has flown a state at t = 10 s."""
    sc = dataclasses.replace(scenario.load(), duration_s=20.0)
    sim = SimulatorCore(sc)
    ap = AutopilotCore(ControllerParams(), sc)
    f = hil.decode(sim.state_frame())
    fields = (10_000_000,) + f.fields[1:]
    assert ap.receive(hil.encode_hil_state(fields, 0, hil.SIM_SYSID, hil.SIM_COMPID), 0.0) is not None
    return sim, ap


_CORES = {}


@settings(max_examples=300, deadline=None, database=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(batch=st.lists(st.tuples(st.sampled_from((AP, SIM)), spec), min_size=1, max_size=60))
def test_cores_refuse_and_count_every_hostile_datagram(batch):
    if "pair" not in _CORES:
        _CORES["pair"] = _primed_cores()
    sim, ap = _CORES["pair"]
    before_sim = (sim.k, sim.replies, sim.u.copy(), Counter(sim.rejected))
    before_ap = (ap.last_time_usec, len(ap.rows), ap.s_est.copy(), ap.s_ctrl.copy(), Counter(ap.rejected),
                 ap.last_reply, ap.last_rx_s)
    expected = {AP: Counter(), SIM: Counter()}
    for target, (kind, seed, i, x) in batch:
        data = HOSTILE[target].build(kind, np.random.default_rng(seed), i, x)
        if target == AP:
            assert ap.receive(data, 1.0) is None
            assert ap.last_drop is EXPECT[kind], kind
        else:
            assert not took(sim, data)
            assert sim.last_drop is EXPECT[kind], kind
        expected[target][EXPECT[kind]] += 1
    assert sim.rejected - before_sim[3] == expected[SIM]
    assert Counter(ap.rejected) - before_ap[4] == expected[AP]
    # nothing else moved: no step, no actuator, no estimator or controller state, no timer re-arm
    assert (sim.k, sim.replies) == before_sim[:2] and np.array_equal(sim.u, before_sim[2])
    assert (ap.last_time_usec, len(ap.rows)) == before_ap[:2]
    assert np.array_equal(ap.s_est, before_ap[2]) and np.array_equal(ap.s_ctrl, before_ap[3])
    assert ap.last_reply == before_ap[5] and ap.last_rx_s == before_ap[6]


@settings(max_examples=300, deadline=None, database=None, derandomize=True)
@given(data=st.binary(max_size=300))
def test_cores_never_raise_on_arbitrary_bytes(data):
    if "raw" not in _CORES:
        _CORES["raw"] = _primed_cores()
    sim, ap = _CORES["raw"]
    assert ap.receive(data) is None          # random bytes are never a valid frame (CRC)
    assert not took(sim, data)


def test_state_bounds_are_inclusive_and_one_past_is_refused():
    ok = [0, 0.0, math.pi, -math.pi, 20.0, -20.0, 20.0, hil.LAT_MAX_DEGE7, -hil.LON_MAX_DEGE7, hil.ALT_MAX_MM,
          hil.SPEED_MAX_CM_S, 0, 0, 0, -hil.ACC_MAX_MG, 0]
    ok[2] = _f32(math.pi)   # float32 π rounds above π and is still a possible pitch
    assert hil.check_state(tuple(ok)) is None
    for idx, bad in ((2, 3.2), (4, 20.001), (7, hil.LAT_MAX_DEGE7 + 1), (8, hil.LON_MAX_DEGE7 + 1),
                     (9, -hil.ALT_MAX_MM - 1), (10, hil.SPEED_MAX_CM_S + 1), (15, hil.ACC_MAX_MG + 1)):
        f = list(ok)
        f[idx] = bad
        assert hil.check_state(tuple(f)) is Drop.OUT_OF_RANGE, idx
    f = list(ok)
    f[11] = 1                                                 # |v| just over 300 m/s
    assert hil.check_state(tuple(f)) is Drop.OUT_OF_RANGE
    for v in SPECIAL:
        f = list(ok)
        f[5] = v
        assert hil.check_state(tuple(f)) is Drop.NOT_FINITE
    c = [0, 0] + [1.0, -1.0] + [0.0] * 12 + [0]
    assert hil.check_controls(tuple(c)) is None
    c[5] = 1.01
    assert hil.check_controls(tuple(c)) is Drop.OUT_OF_RANGE
    c[5] = math.nan
    assert hil.check_controls(tuple(c)) is Drop.NOT_FINITE


def test_burst_log_prints_once_per_kind_per_interval_with_counts():
    b = BurstLog("sim", interval_s=1.0)
    assert "bad_crc" in b.note("bad_crc", 10.0)          # first of a burst: at once
    assert all(b.note("bad_crc", 10.0 + k * 1e-4) is None for k in range(1, 5000))
    assert "too_short" in b.note("too_short", 10.2)      # another kind has its own budget
    assert b.flush(10.9) == []                           # not due yet
    lines = b.flush(11.0)
    assert len(lines) == 1 and "4999 x" in lines[0] and "(total 5000)" in lines[0]
    assert b.flush(20.0) == []                           # nothing pending: silence
    line = b.note("bad_crc", 30.0)                       # a new burst after a quiet spell
    assert line is not None and "1 x" in line and "(total 5001)" in line
    b.note("bad_crc", 30.1)
    assert len(b.flush(30.2, force=True)) == 1           # shutdown: report what is pending


# ---------------------------------------------------------------- both processes over UDP

N_PER_PROCESS = 100_000
FLIGHT_S = 250.0
TEMPLATES = 8                    # hypothesis-drawn templates per process per example
VARIANTS = 25                    # datagrams per template (own random bulk, shifted field choice)
PER_EXAMPLE = TEMPLATES * VARIANTS
RX_QUEUE_LIMIT = 64 * 1024       # bytes waiting in a receiver's socket before the sender pauses


def _udp_sockets() -> dict[int, tuple[int, int]]:
    """{local port: (rx_queue bytes, drops)} of the IPv4 UDP sockets (/proc/net/udp)."""
    out = {}
    with open("/proc/net/udp") as f:
        next(f)
        for line in f:
            p = line.split()
            port = int(p[1].split(":")[1], 16)
            rx = int(p[4].split(":")[1], 16)
            out[port] = (rx, int(p[-1]))
    return out


def _follow(stream, lines: list, seen: threading.Event, pattern: str) -> threading.Thread:
    def run():
        for line in stream:
            lines.append(line)
            if pattern in line:
                seen.set()
    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


@pytest.mark.e2e
def test_hostile_flood_at_both_running_processes_changes_nothing(tmp_path, procs, env):
    # the paper scenario flown for FLIGHT_S in lockstep (longer than 100 s so that it is still
    # in the air when the flood ends, on a busy machine too)
    sc = dataclasses.replace(scenario.load(), duration_s=FLIGHT_S)
    params = ControllerParams()
    clean = in_process.fly_compiled(sc, params)               # = the in-process MAVLink loop, bit for bit
    port = launcher.free_udp_port()
    dur = ["--duration", repr(FLIGHT_S)]
    ap = subprocess.Popen(cli("autopilot", "--hil", f"udpin:127.0.0.1:{port}", "--out", str(tmp_path),
                              "--idle-exit", "120", *dur), stderr=subprocess.PIPE, text=True, env=env)
    procs.append(ap)
    sim = subprocess.Popen(cli("sim", "--hil", f"udpout:127.0.0.1:{port}", "--out", str(tmp_path),
                               "--timeout", "60", *dur), stderr=subprocess.PIPE, text=True, env=env)
    procs.append(sim)
    ap_lines, sim_lines = [], []
    _follow(ap.stderr, ap_lines, threading.Event(), "\0")
    flying = threading.Event()
    _follow(sim.stderr, sim_lines, flying, "sim t=   10.0")
    assert flying.wait(180), "".join(sim_lines[-20:])
    sim_port = int(next(ln for ln in sim_lines if " from 127.0.0.1:" in ln).split(" from 127.0.0.1:")[1].split()[0])
    ports = {AP: port, SIM: sim_port}

    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind(("127.0.0.1", 0))
    sent = {AP: Counter(), SIM: Counter()}
    total = {AP: 0, SIM: 0}
    t0 = time.monotonic()

    @settings(max_examples=N_PER_PROCESS // PER_EXAMPLE, deadline=None, database=None, derandomize=True,
              phases=[Phase.generate], suppress_health_check=list(HealthCheck))
    @given(batch=st.lists(spec, min_size=2 * TEMPLATES, max_size=2 * TEMPLATES))
    def flood(batch):
        for j, (kind, seed, i, x) in enumerate(batch):
            target = AP if j % 2 == 0 else SIM
            rng = np.random.default_rng(seed)
            addr = ("127.0.0.1", ports[target])
            build = HOSTILE[target].build
            for v in range(VARIANTS):
                tx.sendto(build(kind, rng, (i + 37 * v) % 1024, x), addr)
            sent[target][EXPECT[kind]] += VARIANTS
            total[target] += VARIANTS
        while True:                                       # pace: never overflow a receiver
            q = _udp_sockets()
            if all(q.get(p, (0, 0))[0] < RX_QUEUE_LIMIT for p in ports.values()):
                break
            time.sleep(0.001)
        assert ap.poll() is None and sim.poll() is None, \
            f"a process ended under the flood after {total} datagrams, {time.monotonic() - t0:.1f} s"

    flood()
    fuzz_s = time.monotonic() - t0
    assert total[AP] >= 100_000 and total[SIM] >= 100_000
    assert sim.poll() is None, f"the flight ended before the flood did ({fuzz_s:.1f} s)"
    time.sleep(0.5)
    # a socket whose process has finished meanwhile is gone from the table (a fast lockstep
    # flight may end in this pause); the counters below, equal to what was sent, cover it
    q = _udp_sockets()
    assert q.get(port, (0, 0))[1] == 0 and q.get(sim_port, (0, 0))[1] == 0, \
        f"kernel dropped datagrams: {q.get(port)}, {q.get(sim_port)}"

    assert sim.wait(timeout=300) == 0, "".join(sim_lines[-20:])     # no hang, no crash
    ap.terminate()
    assert ap.wait(timeout=30) == 0, "".join(ap_lines[-20:])
    sim_rep = json.loads((tmp_path / "sim_report.json").read_text())
    ap_rep = json.loads((tmp_path / "autopilot_report.json").read_text())
    assert ap_rep["errors"] == 0 and sim_rep["receive_errors"] == 0
    # counters match what was sent, kind by kind (answers to a lockstep re-send, if any, are
    # counted apart as duplicate replies)
    # the flood comes from a socket that is not the flight's peer (issue 11), so each process's
    # link guard refuses every datagram before its core sees it, all counted; what the cores
    # make of each hostile kind is fuzzed above (test_cores_refuse_and_count_every_hostile_datagram)
    flooder = f"127.0.0.1:{tx.getsockname()[1]}"
    assert sim_rep["rejected"] == {"wrong_peer": total[SIM]}
    assert ap_rep["rejected"] == {"wrong_peer": total[AP]}
    assert sim_rep["hil_link"]["first_wrong_peer"] == flooder == ap_rep["hil_link"]["first_wrong_peer"]
    # logged once per burst: a handful of lines per kind, not one per datagram
    drop_lines = [ln for ln in sim_lines if "dropped datagram" in ln]
    assert 0 < len(drop_lines) <= len(sim_rep["rejected"]) * (fuzz_s / 1.0 + 2)
    # hil.tlog: every state sent and reply taken, but only DROP_BUDGET of the 100,000 refused
    tl, recs = sim_rep["tlog"], records(tmp_path / "hil.tlog")
    assert tl["dropped_logged"] == DROP_BUDGET and tl["dropped_unlogged"] == total[SIM] - DROP_BUDGET
    states = sim_rep["replies"] + sim_rep["resends"]       # the first, one per reply but the last, re-sends
    assert len(recs) == tl["frames"] == states + sim_rep["replies"] + sim_rep["duplicate_replies"] + DROP_BUDGET
    # the flight flown meanwhile is the clean flight, bit for bit
    _, simh = rundir.read_sim(tmp_path)
    _, aph, _ = rundir.read_autopilot(tmp_path)
    assert np.array_equal(simh, clean.sim) and np.array_equal(aph, clean.ap)
    got = tm.compute(simh, aph, False, sc.duration_s, sc.disturbances.pulse_start_s)
    assert got == clean.metrics
