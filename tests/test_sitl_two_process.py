"""Two-process SITL over real UDP: bit-identity with the in-process loop, failure handling,
real-time clock. These start real OS processes (marked e2e; they run in CI)."""

import dataclasses
import json
import os
import subprocess
import time

import numpy as np
import pytest
from conftest import cli

from autopilot.controller import ControllerParams
from sitl import scenario
from sitl.flight import in_process, launcher
from telemetry import rundir

pytestmark = pytest.mark.e2e


def short(duration_s: float = 5.0, rate_hz: float = 1000.0):
    return dataclasses.replace(scenario.load(), duration_s=duration_s).with_rate(rate_hz)


@pytest.mark.parametrize("rate_hz", [1000.0, 500.0])
def test_lockstep_udp_reproduces_in_process_bit_for_bit(tmp_path, rate_hz):
    sc = short(4.0, rate_hz)
    params = ControllerParams()
    ref = in_process.fly(sc, params)
    summary, out, status = launcher.fly_two_process(sc, params, None, str(tmp_path / "run"), timeout_s=20.0)
    assert status == 0
    run = rundir.read(out)
    assert run["sim"].shape == ref.sim.shape
    assert np.array_equal(run["sim"], ref.sim)   # every bit of every truth column
    assert np.array_equal(run["ap"], ref.ap)     # and of every autopilot output
    assert summary["max_abs_error_m"] == ref.metrics["max_abs_error_m"]
    assert rundir.read_ap_time(out).tolist() == [k * sc.period_us for k in range(sc.steps)]
    assert summary["sim_report"]["startup_wait_seconds"] >= 0.0      # not counted in the flight's wall time
    # the HIL link is logged as a tlog that pymavlink reads back: a state and a reply for
    # every step; the simulator may re-send
    # the first state while the autopilot starts, so count distinct times
    from pymavlink import mavutil

    times: dict = {"HIL_STATE": set(), "HIL_ACTUATOR_CONTROLS": set()}
    log = mavutil.mavlink_connection(str(out / "hil.tlog"))
    while (msg := log.recv_match()) is not None:
        times[msg.get_type()].add(msg.time_usec)
    period = sc.period_us
    assert times["HIL_STATE"] == {k * period for k in range(sc.steps)}
    assert times["HIL_ACTUATOR_CONTROLS"] == {k * period for k in range(sc.steps)}


def test_simulator_without_autopilot_says_it_waits_and_gives_up(tmp_path, procs, env):
    port = launcher.free_udp_port()
    t0 = time.monotonic()
    p = subprocess.Popen(cli("sim", "--hil", f"udpout:127.0.0.1:{port}", "--duration", "1",
                             "--timeout", "2", "--startup-timeout", "3"),
                         stderr=subprocess.PIPE, text=True, env=env)
    procs.append(p)
    _, err = p.communicate(timeout=120)
    elapsed = time.monotonic() - t0
    assert p.returncode == 1
    assert "waiting for HIL_ACTUATOR_CONTROLS time_usec=0" in err
    assert "gave up" in err and "time_usec=0" in err
    assert elapsed < 60


def test_killing_the_autopilot_mid_flight_stops_the_simulator_with_an_error(tmp_path, procs, env):
    port = launcher.free_udp_port()
    ap = subprocess.Popen(cli("autopilot", "--hil", f"udpin:127.0.0.1:{port}", "--duration", "60"),
                          stderr=subprocess.DEVNULL, env=env)
    procs.append(ap)
    sim = subprocess.Popen(cli("sim", "--hil", f"udpout:127.0.0.1:{port}", "--duration", "60",
                               "--timeout", "2", "--out", str(tmp_path)),
                           stderr=subprocess.PIPE, text=True, env=env)
    procs.append(sim)
    # wait until the flight is under way (progress lines every 10 s of simulated time)
    deadline = time.monotonic() + 120
    seen = ""
    while time.monotonic() < deadline:
        line = sim.stderr.readline()
        seen += line
        if "sim t=" in line:
            break
    assert "sim t=" in seen, seen
    ap.kill()
    t_kill = time.monotonic()
    _, err = sim.communicate(timeout=60)
    assert sim.returncode == 1
    assert time.monotonic() - t_kill < 2 + 10
    assert "gave up" in err and "HIL_ACTUATOR_CONTROLS" in err
    report = json.loads((tmp_path / "sim_report.json").read_text())
    assert 0 < report["steps"] < 60_000   # it stopped mid-flight, and kept what it had flown
    hist = rundir.read_sim(tmp_path)[1]
    assert len(hist) == report["steps"]


def test_real_time_mode_follows_the_wall_clock(tmp_path):
    sc = short(5.0)
    summary, out, status = launcher.fly_two_process(sc, ControllerParams(), None, str(tmp_path / "rt"),
                                                    realtime=True, speed=1.0, timeout_s=20.0)
    rep = summary["sim_report"]
    assert status == 0
    assert rep["mode"] == "realtime" and rep["steps"] == sc.steps
    # held to the wall clock: the drift at the end is the counted slips (stalls over
    # --max-catchup of a busy machine, each re-basing the clock by its length; none on an idle
    # one) plus how late the last tick ran when that was no slip (under --max-catchup, 20 ms: a
    # busy machine makes it several ms, so the drift alone is not bounded by the slips)
    last_ms = rep["lateness_ms"]["last"]
    unslipped_ms = last_ms if last_ms <= rep["max_catchup_s"] * 1e3 else 0.0
    assert last_ms >= 0.0, rep["lateness_ms"]
    assert rep["drift_ms"] == pytest.approx(rep["slipped_ms"] + unslipped_ms, abs=3), rep
    assert rep["slips"] <= 10 and rep["slipped_ms"] < 500
    assert rep["lateness_ms"]["p50"] >= 0.0 and "p99" in rep["lateness_ms"]
    assert rep["wall_seconds"] == pytest.approx(sc.duration_s + rep["slipped_ms"] * 1e-3, abs=0.05)
    assert not summary["diverged"]
    # both ran ahead of other work (nice -10) where the launcher may lower niceness, and say so
    if os.geteuid() == 0:
        assert summary["process_priority"] == "nice -10"
    else:
        assert summary["process_priority"] == "nice -10" or "CAP_SYS_NICE" in summary["process_priority"]


def test_a_port_chosen_for_a_child_is_free_and_under_the_kernels_ephemeral_range(monkeypatch):
    # the kernel hands ports of its ephemeral range to every socket bound to port 0 (a
    # ground-station link, another test's process): a port chosen there for a child to bind
    # seconds later could be gone by then (EADDRINUSE in a CI run)
    import socket
    from pathlib import Path

    with monkeypatch.context() as m:      # no range to read: the kernel's pick, free now
        m.setattr(launcher, "_EPHEMERAL_RANGE", Path("/nonexistent/ip_local_port_range"))
        assert launcher._chosen_port_range() == (0, 0)
        _bound_in(p := launcher.free_udp_port(), p + 1).close()
    lo, hi = launcher._chosen_port_range()
    if hi == 0:                           # (not Linux: nothing more to check)
        return
    first = int(launcher._EPHEMERAL_RANGE.read_text().split()[0])
    assert 1024 <= lo < hi == first
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        assert not lo <= taken.getsockname()[1] < hi      # the kernel's picks are above
    busy = _bound_in(lo, hi)                              # someone holds this one
    with busy:
        free = _bound_in(busy.getsockname()[1] + 1, hi)
        free_port = free.getsockname()[1]
        free.close()
        picks = iter([busy.getsockname()[1], busy.getsockname()[1], free_port])

        class Picks:
            def randrange(self, a, b):
                assert (a, b) == (lo, hi)
                return next(picks)

        monkeypatch.setattr(launcher.random, "SystemRandom", Picks)
        assert launcher.free_udp_port() == free_port      # the busy one twice, then the free one
    monkeypatch.undo()
    for _ in range(20):
        port = launcher.free_udp_port()
        assert lo <= port < hi
        _bound_in(port, port + 1).close()                 # free


def _bound_in(lo: int, hi: int):
    """A UDP socket bound to the first port of [lo, hi) free on 127.0.0.1."""
    import socket

    for port in range(lo, hi):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(("127.0.0.1", port))
            return s
        except OSError:
            s.close()
    raise AssertionError(f"no free port in [{lo}, {hi})")


def test_niceness_choice():
    assert launcher.resolve_nice("auto", realtime=True) == launcher.REAL_TIME_NICE == -10
    assert launcher.resolve_nice("auto", realtime=False) is None       # lockstep left alone
    assert launcher.resolve_nice(None, realtime=True) is None and launcher.resolve_nice(5, False) == 5
    r = subprocess.run(cli("fly", "--nice", "-30", "--in-process"), capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "niceness is between -20 and 19" in r.stderr


def test_fly_sets_parameters_by_their_mavlink_names(tmp_path):
    """--param NAME=VALUE: the gain flies (and is recorded); a bad name or value is exit 2."""
    def fly(*extra):
        return subprocess.run(cli("fly", "--in-process", "--duration", "3", "--json", *extra),
                              capture_output=True, text=True, timeout=300)
    base, changed = fly(), fly("--param", "bs_k3=6", "--out", str(tmp_path / "run"))
    assert base.returncode == changed.returncode == 0, changed.stderr
    assert json.loads(base.stdout)["rms_error_m"] != json.loads(changed.stdout)["rms_error_m"]
    assert json.loads((tmp_path / "run" / "config.json").read_text())["controller"]["law"]["k3"] == 6.0
    for bad, says in (("NOPE=1", "no parameter named 'NOPE'"), ("BS_K3=x", "expected NAME=VALUE"),
                      ("BS_K3=-1", "BS_K3")):
        r = fly("--param", bad)
        assert r.returncode == 2 and says in r.stderr, (bad, r.stderr[-300:])


@pytest.mark.parametrize("stall_s, slips", [(0.1, 0), (1.0, 1)])
def test_real_time_clock_catches_up_after_a_stall_and_re_bases_after_a_long_one(tmp_path, procs, env,
                                                                                 stall_s, slips):
    # the simulator is suspended (SIGSTOP) mid-flight: a stall shorter than --max-catchup is
    # flown back to back and the clock ends on the wall clock; a longer one is a counted slip
    import re
    import signal
    from importlib import resources

    from sitl.scenario import DEFAULT_SCENARIO

    # a calm flight (level, no disturbance or uncertainty): a second without states or control
    # must not end it, the clock is what is tested here
    text = resources.files("sitl.scenarios").joinpath(DEFAULT_SCENARIO).read_text()
    text = re.sub(r"amplitude = [0-9.]+", "amplitude = 0.0", text).replace("magnitude = 0.15", "magnitude = 0.0")
    text = text.replace("moment_Nm = 10.0", "moment_Nm = 0.0").replace("altitude_m = 450.0", "altitude_m = 350.0")
    calm = tmp_path / "calm.toml"
    calm.write_text(text)
    port = launcher.free_udp_port()
    ap = subprocess.Popen(cli("autopilot", "--hil", f"udpin:127.0.0.1:{port}", "--duration", "4",
                              "--scenario", str(calm), "--no-lockstep-flag", "--no-gcs"),
                          stderr=subprocess.PIPE, text=True, env=env)
    procs.append(ap)
    # the simulator starts once the autopilot has warmed up (its link line comes after): from a
    # cold kernel cache the autopilot compiles for tens of seconds, and the stall below must
    # fall in the flight, not in the simulator's wait for its first reply
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and ap.poll() is None and "HIL link" not in ap.stderr.readline():
        pass
    sim = subprocess.Popen(cli("sim", "--hil", f"udpout:127.0.0.1:{port}", "--duration", "4", "--real-time",
                               "--scenario", str(calm), "--max-catchup", "0.5", "--out", str(tmp_path)),
                           stderr=subprocess.PIPE, text=True, env=env)
    procs.append(sim)
    # its link line, printed once it has compiled (the compile note also says "real time")
    while time.monotonic() < deadline and sim.poll() is None and "HIL link" not in sim.stderr.readline():
        pass
    time.sleep(2.0)                       # start-up done, the clock is running
    sim.send_signal(signal.SIGSTOP)
    time.sleep(stall_s)
    sim.send_signal(signal.SIGCONT)
    _, err = sim.communicate(timeout=60)
    assert sim.returncode == 0, err
    rep = json.loads((tmp_path / "sim_report.json").read_text())
    assert rep["steps"] == 4000 and rep["slips"] == slips
    # the clock loses nothing but the slips: its drift at the end is the time slipped plus how
    # late the last tick ran (the machine's scheduling, which a busy machine makes tens of ms:
    # under three test workers it was 27 ms), and that last tick was not itself a slip
    clock = {k: rep[k] for k in ("drift_ms", "slipped_ms", "slips", "catchup_ticks", "lateness_ms")}
    last_ms = rep["lateness_ms"]["last"]
    assert 0.0 <= last_ms < 500.0, clock                          # --max-catchup 0.5
    assert rep["drift_ms"] == pytest.approx(rep["slipped_ms"] + last_ms, abs=3), clock
    if slips:
        assert rep["slipped_ms"] == pytest.approx(stall_s * 1e3, abs=150), clock
    else:
        assert rep["catchup_ticks"] >= 0.8 * stall_s * 1000, clock   # the missed ticks, flown late
        assert rep["slipped_ms"] == 0.0, clock


class FakeAutopilot:
    """An autopilot in a thread of the test: AutopilotCore on a udpin socket that sends a
    TIMESYNC request every ``every`` states (lockstep: before the state's reply; real time:
    after it), and in real time answers no state before ``first_delay_s`` and sends its first
    reply 20 ms after the state-0 copy it answers (between the simulator's 50 ms re-sends)."""

    def __init__(self, sc, realtime: bool, every: int = 100, first_delay_s: float = 0.0) -> None:
        import socket
        import threading

        from autopilot.core import AutopilotCore

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.ap = AutopilotCore(ControllerParams(), sc, lockstep=not realtime)
        self.realtime, self.every, self.first_delay_s = realtime, every, first_delay_s
        self.log: list[tuple] = []      # ("state", time_usec, bytes) | ("answer", tc1, ts1) | ("reply", t)
        self.requests: dict[int, int] = {}   # ts1 -> time_usec of the newest state before the request
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        from sitl.link import hil

        first_seen = None
        answered = 0
        while not self.stop.is_set():
            try:
                data, addr = self.sock.recvfrom(2048)
            except TimeoutError:
                continue
            f = hil.decode(data)
            if f.msgid == hil.TIMESYNC.msgid:
                self.log.append(("answer", f.fields[0], f.fields[1]))
                continue
            t_us = f.fields[0]
            self.log.append(("state", t_us, data))
            now = time.monotonic()
            first_seen = first_seen or now
            reply = self.ap.receive(data, now)
            if answered == 0 and self.realtime:
                if now - first_seen < self.first_delay_s:
                    continue
                time.sleep(0.02)
            ts1 = 2**60 + answered                           # unique, and past a float64's exact range
            request = answered % self.every == 1
            if request and not self.realtime:
                self._request(ts1, t_us, addr)
            self.sock.sendto(reply, addr)
            self.log.append(("reply", t_us))
            if request and self.realtime:
                self._request(ts1, t_us, addr)
            answered += 1

    def _request(self, ts1: int, t_us: int, addr) -> None:
        from sitl.link import hil

        self.requests[ts1] = t_us
        self.sock.sendto(hil.encode_timesync(0, ts1, 0, hil.AUTOPILOT_SYSID, hil.AUTOPILOT_COMPID), addr)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.sock.close()


def _fly_sim_against(fake, sc, tmp_path, procs, env, *extra):
    sim = subprocess.Popen(cli("sim", "--hil", f"udpout:127.0.0.1:{fake.port}", "--duration", repr(sc.duration_s),
                               "--timeout", "20", "--out", str(tmp_path), *extra),
                           stderr=subprocess.PIPE, text=True, env=env)
    procs.append(sim)
    _, err = sim.communicate(timeout=120)
    time.sleep(0.2)                               # the last answers in flight
    fake.close()
    assert sim.returncode == 0, err
    return json.loads((tmp_path / "sim_report.json").read_text())


def test_lockstep_simulator_answers_timesync_with_t_k_and_flies_the_same_flight(tmp_path, procs, env):
    sc = short(0.6)
    fake = FakeAutopilot(sc, realtime=False)
    rep = _fly_sim_against(fake, sc, tmp_path, procs, env)
    answers = [(tc1, ts1) for kind, tc1, *rest in fake.log if kind == "answer" for ts1 in rest]
    assert len(answers) == len(fake.requests) == rep["timesync_answered"] == 6
    # asked before the reply to state k: the simulator is still at t_k (1 ns for t = 0)
    assert sorted(answers, key=lambda a: a[1]) == [(fake.requests[ts1] * 1000 or 1, ts1)
                                                   for ts1 in sorted(fake.requests)]
    assert np.array_equal(rundir.read_sim(tmp_path)[1], in_process.fly(sc).sim)   # requests change nothing
    assert rep["control_age_ms"]["max"] == 0.0 and rep["rejected"] == {}


def test_real_time_simulator_re_bases_on_the_first_reply_and_answers_timesync_on_its_clock(tmp_path, procs, env):
    sc = short(1.0)
    fake = FakeAutopilot(sc, realtime=True, first_delay_s=0.5)
    rep = _fly_sim_against(fake, sc, tmp_path, procs, env, "--real-time")
    first_reply = fake.log.index(("reply", 0))
    before = [e[1] for e in fake.log[:first_reply] if e[0] == "state"]
    after = [e[1] for e in fake.log[first_reply + 1:] if e[0] == "state"]
    assert set(before) == {0} and len(before) >= 5          # re-sent every 50 ms while waiting
    # the first reply makes it send the current state again and start the clock at once (a
    # re-send due later would come 30 ms after the reply; a 50 ms stall of the simulator could
    # add one), then step 1 one period on: no backlog
    assert after[:1] == [0] and after.count(0) <= 2 and after[after.count(0)] == sc.period_us
    assert rep["startup_wait_seconds"] >= 0.5 and rep["steps"] == sc.steps
    assert rep["wall_seconds"] < sc.duration_s + rep["slipped_ms"] * 1e-3 + 0.25     # the wait is apart
    # answers on the simulation clock: not before the newest state the request followed, and
    # (without a slip) not past the first state sent after the answer by more than --max-catchup
    answers = {}
    newest, pending = -1, []
    for e in fake.log:
        if e[0] == "state":
            newest = max(newest, e[1])
            for ts1 in pending:
                answers[ts1] = (answers[ts1][0], e[1])
            pending = []
        elif e[0] == "answer":
            answers[e[2]] = (e[1], None)
            pending.append(e[2])
    assert len(answers) == rep["timesync_answered"] >= 8 and set(answers) <= set(fake.requests)
    for ts1, (tc1, next_state_us) in answers.items():
        assert tc1 >= fake.requests[ts1] * 1000
        if next_state_us is not None and rep["slips"] == 0:
            assert tc1 <= (next_state_us + 20_000) * 1000 + 1_000_000
    assert rep["control_age_ms"]["p50"] >= 0.0 and sum(rep["control_age_periods"].values()) == sc.steps
