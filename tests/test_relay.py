"""The fault-injecting relay: its seeded decisions (sans-IO, literal times), the UDP shell,
the in-memory link flight, and a real-time flight through it that stays bounded under loss."""

from __future__ import annotations

import dataclasses
import math
import socket
import threading
import time

import numpy as np
import pytest

from autopilot import signals as sig
from autopilot.controller import ControllerParams
from sitl import scenario
from sitl.flight import faults, in_process, launcher, memory_link, tracking
from sitl.flight.link_model import DIRECTIONS, DOWN, UP, LinkFaults, RelayCore
from sitl.flight.relay import Relay, parse_hostport
from telemetry import rundir


def _binomial_ok(k: int, n: int, p: float, sigmas: float = 5.0) -> bool:
    return abs(k - n * p) <= sigmas * math.sqrt(n * p * (1 - p)) + 1


@pytest.mark.parametrize("bad", [dict(drop=-0.1), dict(drop=1.5), dict(duplicate=math.nan),
                                 dict(delay_s=-1e-3), dict(jitter_s=math.inf), dict(reorder_s=11.0)])
def test_link_faults_are_validated(bad):
    with pytest.raises(ValueError):
        LinkFaults(**bad)


def test_parse_hostport():
    assert parse_hostport("127.0.0.1:14560") == ("127.0.0.1", 14560)
    assert parse_hostport("udpin:0.0.0.0:5") == ("0.0.0.0", 5)
    for bad in ("127.0.0.1", "h:x", ":1", "h:70000"):
        with pytest.raises(ValueError):
            parse_hostport(bad)


def test_clean_link_releases_at_once_and_counts():
    core = RelayCore(LinkFaults(), seed=0)
    assert all(core.plan(UP, t) == [t] for t in np.arange(0.0, 1.0, 1e-3))
    assert core.counts[UP] == {"received": 1000, "forwarded": 1000}
    assert core.counts[DOWN] == {}


def test_drop_delay_jitter_duplicate_reorder_by_the_seed():
    f = LinkFaults(drop=0.2, delay_s=0.005, jitter_s=0.002, duplicate=0.1, duplicate_gap_s=0.0005,
                   reorder=0.05, reorder_s=0.003)
    a, b = RelayCore(f, seed=7), RelayCore(f, seed=7)
    n = 20_000
    plans = [a.plan(UP, k * 1e-3) for k in range(n)]
    assert plans == [b.plan(UP, k * 1e-3) for k in range(n)]             # reproducible
    assert plans != [RelayCore(f, seed=8).plan(UP, k * 1e-3) for k in range(n)]
    c = a.counts[UP]
    assert c["received"] == n
    assert _binomial_ok(c["dropped"], n, 0.2)
    kept = n - c["dropped"]
    assert _binomial_ok(c["duplicated"], kept, 0.1) and _binomial_ok(c["reordered"], kept, 0.05)
    assert c["forwarded"] == kept + c["duplicated"]
    assert sum(len(p) for p in plans) == c["forwarded"] and sum(not p for p in plans) == c["dropped"]
    for k, p in enumerate(plans):
        if not p:
            continue
        added = p[0] - k * 1e-3
        assert 0.005 <= added < 0.005 + 0.002 + 0.003 + 1e-12             # delay + jitter (+ held back)
        if len(p) == 2:
            assert p[1] - p[0] == pytest.approx(0.0005, abs=1e-12)
    # a reordered datagram leaves after some that arrived later
    first = [p[0] for p in plans if p]
    assert any(first[i] > first[i + 1] for i in range(len(first) - 1))


def test_directions_draw_from_independent_streams():
    f = LinkFaults(drop=0.3)
    quiet = RelayCore(f, seed=1)
    busy = RelayCore(f, seed=1)
    up_quiet = [bool(quiet.plan(UP, k)) for k in range(2000)]
    up_busy = []
    for k in range(2000):                            # the other direction's traffic interleaved
        busy.plan(DOWN, k)
        up_busy.append(bool(busy.plan(UP, k)))
    assert up_quiet == up_busy


def test_udp_shell_forwards_both_ways_with_the_core_decisions():
    """Real sockets on loopback: a target that echoes; what arrives is what the core decided."""
    target = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    target.bind(("127.0.0.1", 0))
    target.settimeout(0.2)
    echoed = []

    def echo():
        while True:
            try:
                data, addr = target.recvfrom(2048)
            except TimeoutError:
                if stop.is_set():
                    return
                continue
            echoed.append(data)
            target.sendto(data, addr)
    stop = threading.Event()
    th = threading.Thread(target=echo, daemon=True)
    th.start()
    relay = Relay(RelayCore(LinkFaults(drop=0.25, delay_s=0.004), LinkFaults(), seed=3), ("127.0.0.1", 0),
                  target.getsockname())
    relay.start()
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)   # read only after sending all
    client.bind(("127.0.0.1", 0))
    client.settimeout(0.5)
    n = 400
    for i in range(n):
        client.sendto(i.to_bytes(4, "little"), ("127.0.0.1", relay.port))
        time.sleep(0.0005)
    back = []
    try:
        while True:
            back.append(int.from_bytes(client.recv(16), "little"))
    except TimeoutError:
        pass
    stop.set()
    relay.close()
    th.join(2)
    rep = relay.report()
    c = rep["counts"]
    assert c[UP]["received"] == n and c[UP]["forwarded"] == n - c[UP]["dropped"] == len(echoed)
    assert _binomial_ok(c[UP]["dropped"], n, 0.25)
    assert c[DOWN]["received"] == len(echoed) and sorted(back) == sorted(int.from_bytes(d, "little") for d in echoed)
    meas = rep["measured_delay_ms"]
    assert 4.0 <= meas[UP]["mean"] < 8.0 and meas[DOWN]["mean"] < 2.0    # the delay it added, measured


# ---------------------------------------------------------------- flights through the link

def test_in_memory_link_without_faults_is_the_lockstep_flight():
    sc = dataclasses.replace(scenario.load(), duration_s=3.0)
    clean = in_process.fly(sc)
    got = memory_link.fly_link(sc, ControllerParams(), LinkFaults(), engage_hold_s=0.0, engage_fade_s=0.0)
    assert got["max_abs_error_m"] == clean.metrics["max_abs_error_m"]
    assert got["rms_error_m"] == clean.metrics["rms_error_m"]
    assert got["sim_report"]["held_periods"] == 0 and not got["diverged"]


def test_in_memory_link_loss_and_delay_are_what_the_sim_sees():
    sc = dataclasses.replace(scenario.load(), duration_s=3.0)
    lossy = memory_link.fly_link(sc, ControllerParams(), LinkFaults(drop=0.1), seed=5, timesync_rate_hz=0)
    r = lossy["sim_report"]
    counts = lossy["relay_report"]["counts"]
    # without delay a period is held exactly when its state or its reply was lost
    assert r["held_periods"] == counts[UP]["dropped"] + counts[DOWN]["dropped"] > 0
    assert not lossy["diverged"] and lossy["max_abs_error_m"] < 0.05
    late = memory_link.fly_link(sc, ControllerParams(), LinkFaults(delay_s=0.002))
    # 2 ms each way at 1 kHz: every reply arrives a round trip of 4 periods after its state,
    # one per period: all late, held only while the first one is under way
    rtt = 4
    assert late["sim_report"]["late_replies"] == sc.steps - rtt
    assert late["sim_report"]["held_periods"] == rtt - 1
    again = memory_link.fly_link(sc, ControllerParams(), LinkFaults(drop=0.1), seed=5, timesync_rate_hz=0)
    assert again == lossy  # seeded


@pytest.mark.e2e
def test_real_time_loop_stays_bounded_through_a_lossy_relay(tmp_path):
    sc = dataclasses.replace(scenario.load(), duration_s=8.0)
    speed = 2.0
    summary, out, status = launcher.fly_two_process(
        sc, ControllerParams(), None, str(tmp_path / "run"), realtime=True, speed=speed, timeout_s=20.0,
        relay={"drop": 0.2, "seed": 4})
    rep, relay = summary["sim_report"], summary["relay_report"]
    assert status == 0 and rep["steps"] == sc.steps and not summary["diverged"]
    # the clock never waited for the link: wall time is simulated time / speed plus the
    # counted slips of a busy machine, and the lateness of the ticks stays small
    assert rep["wall_seconds"] == pytest.approx(sc.duration_s / speed + rep["slipped_ms"] * 1e-3, abs=0.05)
    assert rep["lateness_ms"]["p50"] < 0.5
    c = relay["counts"]
    assert _binomial_ok(c[UP]["dropped"], c[UP]["received"], 0.2)
    assert _binomial_ok(c[DOWN]["dropped"], c[DOWN]["received"], 0.2)
    # at least every period whose state or reply was lost flew a held actuator
    assert rep["held_periods"] >= c[UP]["dropped"] + c[DOWN]["dropped"] - rep["late_replies"]
    m = tracking.tracking(sc, ControllerParams(), rundir.read_sim(out)[1])
    assert m["max_abs_error_m"] < 0.5
    # the autopilot answered only the states that got through; its rows pair with the
    # simulator's on time, so each row's altitude estimate sits on the true altitude of its
    # step (index pairing would be off by the states lost before it: metres by the end)
    from telemetry import history as hc

    run = rundir.read(out)
    t_us = rundir.read_ap_time(out)
    assert len(t_us) == len(run["ap"]) < len(run["sim"])
    i_sim, i_ap = hc.pair_rows(len(run["sim"]), len(run["ap"]), t_us, sc.period_us)
    # states that got through were answered, or skipped for a newer one of the same wake-up
    assert len(i_ap) + summary["autopilot_superseded"] > 0.7 * sc.steps
    est = run["ap"][i_ap, sig.H_EST] - run["sim"][i_sim, hc.C_H]
    assert np.max(np.abs(est[i_sim > 2000])) < 0.05
    n = min(len(run["sim"]), len(run["ap"]))
    by_index = run["ap"][:n, sig.H_EST] - run["sim"][:n, hc.C_H]
    assert np.max(np.abs(by_index)) > 0.5          # the oracle tells the two pairings apart
    assert summary["max_abs_error_m"] < 0.5


# ---------------------------------------------------------------- jitter and the serial line

FRAME_AC, FRAME_ST = 93, 68          # HIL_ACTUATOR_CONTROLS and HIL_STATE frames as flown [bytes]
LINE_AC = FRAME_AC * 10 / 921600     # 1.009 ms on a 921600 baud line (8N1) [s]


@pytest.mark.parametrize("bad", [dict(baud=-1.0), dict(baud=math.nan), dict(usb_frame_s=2.0),
                                 dict(tx_buffer_bytes=100), dict(tx_buffer_bytes=4096.5),
                                 dict(jitter_dist="gauss"), dict(baud=921600, reorder=0.1),
                                 dict(usb_frame_s=1e-3, duplicate=0.1), dict(in_order=True, reorder=0.1)])
def test_link_model_is_validated(bad):
    with pytest.raises(ValueError):
        LinkFaults(**bad)


def test_a_frame_occupies_the_line_for_bytes_times_10_over_baud():
    assert LINE_AC == pytest.approx(1.009115e-3, rel=1e-6)
    core = RelayCore(LinkFaults(baud=921600, delay_s=0.002), seed=0)
    assert core.plan(UP, 1.0, FRAME_AC) == [pytest.approx(1.0 + LINE_AC + 0.002, abs=1e-12)]
    assert core.plan(DOWN, 1.0, FRAME_ST) == [pytest.approx(1.0 + FRAME_ST * 10 / 921600 + 0.002, abs=1e-12)]
    assert core.report()["line"][UP]["busy_s"] == pytest.approx(LINE_AC, abs=1e-15)


def test_back_to_back_frames_queue_fifo_and_a_slower_stream_does_not():
    burst = RelayCore(LinkFaults(baud=921600), seed=0)
    assert [burst.plan(UP, 0.0, FRAME_AC)[0] for _ in range(5)] == pytest.approx(
        [(i + 1) * LINE_AC for i in range(5)], abs=1e-12)
    # one frame a millisecond needs 1.009 ms of line each: the k-th waits k x 9.1 µs more
    fast = RelayCore(LinkFaults(baud=921600), seed=0)
    added = [fast.plan(UP, k * 1e-3, FRAME_AC)[0] - k * 1e-3 for k in range(200)]
    assert added == pytest.approx([LINE_AC + k * (LINE_AC - 1e-3) for k in range(200)], abs=1e-12)
    slow = RelayCore(LinkFaults(baud=921600), seed=0)           # one every 2 ms: never waits
    assert [slow.plan(UP, k * 2e-3, FRAME_AC)[0] - k * 2e-3 for k in range(50)] == pytest.approx([LINE_AC] * 50)
    assert slow.report()["line"][UP]["max_wait_ms"] == 0.0


def test_a_full_transmit_buffer_loses_the_frame():
    core = RelayCore(LinkFaults(baud=921600), seed=0)           # 4096 bytes: 44 frames of 93
    got = [core.plan(UP, 0.0, FRAME_AC) for _ in range(50)]
    assert sum(bool(p) for p in got) == 4096 // FRAME_AC == 44 and not any(got[44:])
    assert core.counts[UP]["overflowed"] == 6 and core.counts[UP]["forwarded"] == 44
    # once the line has sent one frame's worth, one more fits
    assert core.plan(UP, LINE_AC, FRAME_AC) == [pytest.approx(45 * LINE_AC, abs=1e-12)]


def test_usb_frames_deliver_on_the_next_boundary():
    usb = RelayCore(LinkFaults(usb_frame_s=1e-3), seed=0)      # USB alone: no line time
    assert usb.plan(UP, 0.0003, FRAME_AC) == [pytest.approx(0.001)]
    assert usb.plan(UP, 0.002, FRAME_AC) == [pytest.approx(0.002)]   # on a boundary: at once
    both = RelayCore(LinkFaults(baud=921600, usb_frame_s=1e-3, delay_s=0.0005), seed=0)
    assert both.plan(UP, 0.0, FRAME_AC) == [pytest.approx(0.0025)]   # 1.009 ms -> 2 ms, + 0.5 ms


@pytest.mark.parametrize("dist, mean_over_j, median_over_j", [
    ("uniform", 0.5, 0.5),
    # truncated exponential, scale J/4: mean 1/4 - e^-4/(1 - e^-4), median -ln(1 - (1 - e^-4)/2)/4
    ("exp", 0.25 - math.exp(-4) / (1 - math.exp(-4)), -math.log(1 - (1 - math.exp(-4)) / 2) / 4)])
def test_jitter_stays_in_its_bounds_with_the_documented_mean(dist, mean_over_j, median_over_j):
    j, n = 0.004, 40_000
    core = RelayCore(LinkFaults(delay_s=0.001, jitter_s=j, jitter_dist=dist), seed=11)
    extra = np.array([core.plan(UP, k * 1e-3)[0] - k * 1e-3 - 0.001 for k in range(n)])
    assert extra.min() >= -1e-15 and extra.max() < j
    assert abs(extra.mean() - mean_over_j * j) < 5 * extra.std() / math.sqrt(n)
    assert np.median(extra) == pytest.approx(median_over_j * j, rel=0.03)
    assert core.report()["added_delay_ms"][UP]["mean"] == pytest.approx((0.001 + extra.mean()) * 1e3)


def test_jitter_reorders_a_udp_link_unless_in_order_and_never_a_serial_line():
    def releases(**kw):
        core = RelayCore(LinkFaults(jitter_s=0.003, **kw), seed=2)
        return np.array([core.plan(UP, k * 1e-3, FRAME_AC)[0] for k in range(5000)])

    assert np.any(np.diff(releases()) < 0)                    # 3 ms of jitter, 1 ms apart: overtakes
    for kw in (dict(in_order=True), dict(baud=921600 * 2), dict(usb_frame_s=1e-3)):
        r = releases(**kw)
        assert np.all(np.diff(r) >= 0), kw
    # in order, each leaves at its own time or right behind the one before it
    core = RelayCore(LinkFaults(jitter_s=0.003), seed=2)
    free = np.array([core.plan(UP, k * 1e-3)[0] for k in range(5000)])
    assert np.array_equal(releases(in_order=True), np.maximum.accumulate(free))


def test_jitter_and_line_are_reproducible_by_the_seed():
    f = LinkFaults(drop=0.1, jitter_s=0.002, jitter_dist="exp", baud=460800, usb_frame_s=1e-3)
    a, b = RelayCore(f, seed=3), RelayCore(f, seed=3)
    plan = [a.plan(UP, k * 1e-3, FRAME_ST) for k in range(3000)]
    assert plan == [b.plan(UP, k * 1e-3, FRAME_ST) for k in range(3000)]
    assert plan != [RelayCore(f, seed=4).plan(UP, k * 1e-3, FRAME_ST) for k in range(3000)]


def test_in_memory_serial_line_ages_the_control_as_the_line_says():
    """921600 baud each way at 1 kHz: a state (68 B) takes 0.738 ms up, its reply (93 B) 1.009 ms
    down, and the down line, needing 1.009 ms per 1 ms period, falls 9.1 µs further behind
    each period. The age of every period follows from that arithmetic alone."""
    sc = dataclasses.replace(scenario.load(), duration_s=1.0)
    line = LinkFaults(baud=921600)
    got = memory_link.fly_link(sc, ControllerParams(), line, line, timesync_rate_hz=0)   # only HIL frames
    up, down, T = FRAME_ST * 10 / 921600, FRAME_AC * 10 / 921600, sc.period_us * 1e-6
    rep = got["sim_report"]
    assert rep["startup_wait_seconds"] == pytest.approx(up + down, abs=1e-12)   # first round trip
    # the clock starts (t0) as step 0's reply arrives; state 0 is re-sent then, state k >= 1
    # leaves at t0 + kT, and the replies queue on the down line behind the duplicate answer
    # to the re-send: reply k ends at t0 + up + (k + 1) down. Period m flies the newest reply
    # in by its tick at t0 + (m + 1) T
    k = np.arange(sc.steps + 1)
    arrive = np.where(k == 0, 0.0, up + (k + 1) * down)
    ages = [m - (np.searchsorted(arrive, (m + 1) * T, side="right") - 1) for m in range(sc.steps)]
    want = np.bincount(np.minimum(ages, 8), minlength=9)
    assert list(rep["control_age_periods"].values()) == want.tolist()
    assert rep["control_age_ms"]["max"] == max(ages) * T * 1e3 > 2 * T * 1e3
    assert got["relay_report"]["line"][DOWN]["max_wait_ms"] > 5.0      # the queue grew
    assert got["relay_report"]["counts"][DOWN].get("overflowed", 0) == 0
    # at 500 Hz the same line has room: the round trip (1.75 ms) fits in a period, age 0 throughout
    slow = memory_link.fly_link(sc.with_rate(500.0), ControllerParams(), line, line)["sim_report"]
    assert slow["control_age_ms"]["max"] == 0.0 and slow["held_periods"] == 0


def test_udp_shell_puts_each_datagram_on_the_line_by_its_size():
    """Five 1000-byte datagrams at once on a 1 Mbit/s line (an 8 KiB transmit buffer holds
    them): 10 ms each, queued (10 ... 50 ms); the relay can release them late, never early."""
    target = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    target.bind(("127.0.0.1", 0))
    target.settimeout(2.0)
    relay = Relay(RelayCore(LinkFaults(baud=1e6, tx_buffer_bytes=8192), LinkFaults(), seed=0), ("127.0.0.1", 0),
                  target.getsockname())
    relay.start()
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.bind(("127.0.0.1", 0))
    for i in range(5):
        client.sendto(bytes([i]) * 1000, ("127.0.0.1", relay.port))
    got = [target.recv(2048)[0] for _ in range(5)]
    relay.close()
    rep = relay.report()
    assert got == [0, 1, 2, 3, 4]                                   # FIFO
    assert rep["line"][UP]["busy_s"] == pytest.approx(0.05)
    planned, measured = rep["added_delay_ms"][UP], rep["measured_delay_ms"][UP]
    # read back to back the five wait 10 … 50 ms (mean 30); a relay descheduled between two
    # reads (a loaded machine) sees a shorter queue, never a longer one, and some queue is left
    assert planned["mean"] <= 30.0 + 1e-9 and 10.0 < planned["max"] <= 50.0 + 1e-9
    assert measured["mean"] >= planned["mean"] and measured["max"] >= planned["max"]


@pytest.mark.e2e
def test_real_time_table_passes_jitter_and_the_serial_line_to_the_relay(tmp_path):
    """The model reaches the relay process in wall time (whether this short flight survives
    the link is the control law's matter, issue 10 item 4, not asserted here)."""
    sc = dataclasses.replace(scenario.load(), duration_s=2.0)
    (row,) = faults.run_table(sc, ControllerParams(), [0.0], [0.5], 2.0, 1, str(tmp_path), 20.0, log=lambda _: None,
                              jitter_ms=[0.2], baud=[2e6], link={"jitter_dist": "exp", "usb_frame_s": 1e-3})
    import json

    rep = json.loads((tmp_path / "loss0_delay0.5ms_jitter0.2ms_baud2e+06" / "relay_report.json").read_text())
    # durations / speed, line rate x speed
    want = dict(delay_s=0.00025, jitter_s=0.0001, baud=4e6, usb_frame_s=0.0005, jitter_dist="exp", in_order=False)
    for d in DIRECTIONS:
        assert {k: rep["faults"][d][k] for k in want} == want
        assert rep["line"][d]["busy_s"] > 0 and rep["counts"][d]["forwarded"] > 0
    # at least the fixed delay and a line time each way, in simulated ms
    assert min(row["measured_delay_ms"].values()) >= 0.5 + 68 * 10 / 2e6 * 1e3 - 0.01
    assert row["control_age_p50_ms"] >= 1.0 and row["control_age_p99_ms"] >= row["control_age_p50_ms"]


# A signal landing at each point of the relay's stop loop, in turn: the handler run there by
# a profile hook (a signal's handler runs in the main thread, between two of its steps), the
# loop polling every millisecond. A handler that takes a lock the loop can hold deadlocks at
# one of them (threading.Event.set while its wait holds the lock: the relay hung on SIGTERM).
_SIGNAL_AT_EVERY_STEP = r"""
import signal, sys
from sitl.flight import relay as rl
from sitl.flight.link_model import DOWN, UP

class Quiet:
    def close(self):
        pass
    def report(self):
        return {"counts": {UP: {}, DOWN: {}}}

rl.STOP_POLL_S = 0.001
for k in range(1, 121):
    stop = rl._stop_on_signals()
    handler, events = signal.getsignal(signal.SIGTERM), [0]
    def at_kth(frame, event, arg, k=k):
        events[0] += 1
        if events[0] == k:
            handler(signal.SIGTERM, frame)
    sys.setprofile(at_kth)
    rl._serve(Quiet(), stop, 10.0, None)
    sys.setprofile(None)
    assert stop and events[0] >= k, (k, events[0])
print("stopped at every step")
"""


def test_the_relay_stops_on_a_signal_landing_anywhere_in_its_wait():
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-c", _SIGNAL_AT_EVERY_STEP], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0 and "stopped at every step" in r.stdout, r.stderr[-2000:]
