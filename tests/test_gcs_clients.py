"""Real ground stations from PyPI against the autopilot process: MAVSDK (``mavsdk``, the native
binding, run in a child process), MAVProxy (``mavproxy.py``, commands on its stdin) and
pymavlink's ``mavlogdump.py``. Every process is started by the test, has a timeout and is
reaped (the ``procs`` fixture). Flights run in lockstep as fast as the loop goes: the
ground-station link keeps its wall-clock rates meanwhile (that is part of what is tested).
"""

from __future__ import annotations

import json
import math
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
from conftest import cli, took

from autopilot import signals as sig
from autopilot.controller import ControllerParams
from autopilot.core import AutopilotCore
from autopilot.reference import discretise, reference_step
from sitl import scenario
from sitl.flight import in_process as inproc
from sitl.flight import launcher
from sitl.flight.gcs_mavproxy import MavProxy
from sitl.simulator import SimulatorCore
from telemetry import history as hc
from telemetry import rundir

#: Parameters a ground station downloads (the autopilot's whole table).
N_PARAMS = len(ControllerParams().parameter_table())

pytestmark = pytest.mark.e2e

BIN = Path(sys.executable).parent
MAVPROXY = shutil.which("mavproxy.py", path=str(BIN)) or shutil.which("mavproxy.py")
MAVLOGDUMP = shutil.which("mavlogdump.py", path=str(BIN)) or shutil.which("mavlogdump.py")
LAT0, LON0 = 47.397742, 8.545594

# A MAVSDK ground station driven by JSON lines on stdin; one JSON reply per line on stdout
# (MAVSDK's own log goes to stderr).
MAVSDK_CLIENT = r'''
import asyncio, json, math, sys, time
import mavsdk
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

mavsdk.log_subscribe(lambda level, msg, f, line: print(f"[{level.name}] {msg}", file=sys.stderr, flush=True) or True)

def say(**kw):
    print(json.dumps(kw), flush=True)

async def keep(gen, store, key, fn):
    async for v in gen:
        store[key] = fn(v)
        store["n_" + key] = store.get("n_" + key, 0) + 1
        if key == "pos":
            store["samples"].append((time.monotonic(), v.absolute_altitude_m))

async def main(url):
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as m:
        if url == "later":      # started ahead: up and idle until told where to listen
            say(ev="ready")
            url = json.loads(await asyncio.get_running_loop().run_in_executor(None, sys.stdin.readline))["url"]
        await m.add_any_connection(url)
        say(ev="listening")
        system = await m.first_autopilot(timeout_s=60.0)
        if system is None:
            say(ev="no autopilot"); return
        tel, par, act = TelemetryAsync(system), ParamAsync(system), ActionAsync(system)
        store = {"samples": [], "texts": []}
        tasks = [asyncio.ensure_future(keep(tel.subscribe_position(), store, "pos",
                                            lambda p: (p.absolute_altitude_m, p.relative_altitude_m))),
                 asyncio.ensure_future(keep(tel.subscribe_attitude_euler(), store, "att", lambda a: a.pitch_deg)),
                 asyncio.ensure_future(keep(tel.subscribe_fixedwing_metrics(), store, "fw",
                                            lambda f: (f.airspeed_m_s, f.climb_rate_m_s))),
                 asyncio.ensure_future(keep(tel.subscribe_status_text(), store, "text",
                                            lambda s: store["texts"].append(s.text)))]
        say(ev="connected")
        loop = asyncio.get_running_loop()
        while True:
            line = await loop.run_in_executor(None, sys.stdin.readline)
            if not line:
                break
            req = json.loads(line)
            op = req["op"]
            try:
                if op == "params":
                    ap = await par.get_all_params()
                    say(op=op, n=len(ap.float_params), n_int=len(ap.int_params),
                        values={p.name: p.value for p in ap.float_params})
                elif op == "set":
                    await par.set_param_float(req["name"], req["value"])
                    say(op=op, ok=True)
                elif op == "get":
                    say(op=op, value=await par.get_param_float(req["name"]))
                elif op == "tel":
                    say(op=op, **{k: v for k, v in store.items() if k != "samples"})
                elif op == "goto":
                    store["samples"].clear()
                    await act.goto_location(req["lat"], req["lon"], req["alt"], 0.0)
                    say(op=op, ok=True)
                elif op == "wait_alt":
                    t_end = time.monotonic() + req["timeout"]
                    while time.monotonic() < t_end:
                        alt = store.get("pos", (math.nan,))[0]
                        if abs(alt - req["alt"]) <= req["tol"]:
                            break
                        await asyncio.sleep(0.05)
                    say(op=op, alt=store.get("pos", (math.nan,))[0], samples=store["samples"])
                elif op == "quit":
                    say(op=op); break
            except Exception as exc:
                say(op=op, ok=False, error=repr(exc))
        for t in tasks:
            t.cancel()

asyncio.run(main(sys.argv[1]))
'''


class JsonClient:
    """The MAVSDK child: write a request, wait for its reply (with a timeout)."""

    def __init__(self, path: Path, url: str, procs, env, log: Path):
        self.err = open(log, "w")
        self.p = subprocess.Popen([sys.executable, str(path), url], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                  stderr=self.err, text=True, env=env, bufsize=1)
        procs.append(self.p)
        self.q: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.p.stdout:
            if line.startswith("{"):
                self.q.put(json.loads(line))

    def reply(self, timeout: float) -> dict:
        try:
            return self.q.get(timeout=timeout)
        except queue.Empty:
            raise AssertionError(f"MAVSDK client silent for {timeout} s (exit {self.p.poll()})") from None

    def ask(self, wait: float = 30.0, **req) -> dict:
        self.p.stdin.write(json.dumps(req) + "\n")
        self.p.stdin.flush()
        r = self.reply(wait)
        assert r.get("op") == req["op"], r
        return r

    def close(self):
        try:
            self.ask(op="quit", wait=10)
        except (AssertionError, BrokenPipeError, OSError):
            pass
        try:
            self.p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.p.kill()
        self.err.close()


def mavproxy(cwd: Path, port: int, procs, env) -> MavProxy:
    """The harness's MAVProxy driver listening on ``port``, its process cleaned up with the test's."""
    mp = MavProxy(f"udpin:127.0.0.1:{port}", cwd, env)
    procs.append(mp.p)
    return mp


def scenario_file(tmp: Path, duration_s: float, h_cmd: float | None) -> Path:
    text = resources.files("sitl.scenarios").joinpath(scenario.DEFAULT_SCENARIO).read_text()
    text = text.replace("duration_s = 100.0", f"duration_s = {duration_s!r}")
    if h_cmd is not None:
        text = text.replace("altitude_m = 450.0", f"altitude_m = {h_cmd!r}")
    path = tmp / "scenario.toml"
    path.write_text(text)
    return path


class Flight:
    """The autopilot with ground-station links, then the simulator, over UDP in lockstep."""

    def __init__(self, tmp: Path, procs, env, scn: Path, gcs_ports: list[int], extra: tuple[str, ...] = ()):
        self.tmp, self.procs, self.env, self.scn = tmp, procs, env, scn
        self.out = tmp / "run"
        self.hil = launcher.free_udp_port()
        args = ["autopilot", "--hil", f"udpin:127.0.0.1:{self.hil}", "--scenario", str(scn), "--out", str(self.out),
                "--param-file", str(tmp / "params.parm"), "--idle-exit", "120"]
        for p in gcs_ports:
            args += ["--gcs", f"udpout:127.0.0.1:{p}"]
        args += list(extra)
        self.ap_err = open(tmp / "autopilot.err", "w")
        self.ap = subprocess.Popen(cli(*args), stderr=self.ap_err, env=env)
        procs.append(self.ap)
        self.sim = None

    def fly(self):
        self.sim_err = open(self.tmp / "sim.err", "w")
        self.sim = subprocess.Popen(cli("sim", "--hil", f"udpout:127.0.0.1:{self.hil}", "--scenario", str(self.scn),
                                        "--out", str(self.out), "--timeout", "30"), stderr=self.sim_err, env=self.env)
        self.procs.append(self.sim)

    def wait_landed(self, timeout: float = 120.0):
        assert self.sim.wait(timeout=timeout) == 0, (self.tmp / "sim.err").read_text()[-2000:]

    def stop(self) -> dict:
        """SIGTERM the autopilot; returns its histories and the ground-station event log."""
        self.ap.send_signal(signal.SIGTERM)
        assert self.ap.wait(timeout=30) == 0, (self.tmp / "autopilot.err").read_text()[-2000:]
        self.ap_err.close()
        _, simh = rundir.read_sim(self.out)
        _, aph, _ = rundir.read_autopilot(self.out)
        return {"sim": simh, "ap": aph, "events": json.loads((self.out / "gcs_events.json").read_text()),
                "report": json.loads((self.out / "autopilot_report.json").read_text())}


def mavsdk_client(tmp: Path, procs, env, port: int | None) -> JsonClient:
    """The MAVSDK child listening on ``port``; ``None``: starting, to :func:`mavsdk_listen` later."""
    path = tmp / "mavsdk_client.py"
    path.write_text(MAVSDK_CLIENT)
    c = JsonClient(path, "later" if port is None else f"udpin://127.0.0.1:{port}", procs, env, tmp / "mavsdk.err")
    if port is not None:
        # its server started and listening (importing mavsdk and starting mavsdk_server took over
        # 30 s on a loaded machine): a lockstep flight flown after this is seen from its start
        assert c.reply(180).get("ev") == "listening"
    return c


def mavsdk_listen(c: JsonClient, port: int) -> None:
    """A client started with ``port=None`` (once up) opens its connection now (a ground station joining)."""
    assert c.reply(180).get("ev") == "ready"
    c.p.stdin.write(json.dumps({"url": f"udpin://127.0.0.1:{port}"}) + "\n")
    c.p.stdin.flush()
    assert c.reply(30).get("ev") == "listening"


def follows_reference_filter(ap: np.ndarray, j: int, cmd: float, params: ControllerParams, period_s: float):
    """From row j on, h_d is the paper's filter driven by ``cmd``, bit for bit (CSV keeps repr)."""
    zoh = discretise(params.reference, period_s)
    for k in range(j, len(ap) - 1):
        nxt = reference_step(zoh, ap[k, sig.H_D:sig.H_D_DOT + 1], cmd)
        if not (ap[k + 1, sig.H_D] == nxt[0] and ap[k + 1, sig.H_D_DOT] == nxt[1]):
            return False
    return True


def gs_file_pairs(path: Path) -> list[tuple[str, float]]:
    from autopilot.ground_station import parse_param_file

    return parse_param_file(path.read_text())


def wall_times(tlog: Path, msg_type: str) -> np.ndarray:
    """(arrival wall time [s], time_boot_ms or 0) of one message type from the autopilot in a tlog."""
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(tlog))
    out = []
    while (m := log.recv_match(type=msg_type)) is not None:
        if m.get_srcSystem() == 1 and m.get_srcComponent() == 1:
            out.append((m._timestamp, getattr(m, "time_boot_ms", 0)))
    return np.array(out, dtype=float)


def row_after(t_us: int) -> int:
    """Index of the first control step taken after sim time ``t_us`` (1 kHz)."""
    return t_us // 1000 + 1


def replay(sc, params: ControllerParams, events: list[dict]):
    """Fly the same scenario in memory, applying the logged changes after the logged steps."""
    sim, ap = SimulatorCore(sc), AutopilotCore(params, sc)
    pending = sorted(events, key=lambda e: e["after_time_us"])
    for _ in range(sc.steps):
        while pending and pending[0]["after_time_us"] == ap.last_time_usec:
            e = pending.pop(0)
            if e["event"] == "param":
                params = params.with_parameter(e["name"], e["value"])
                ap.set_params(params)
            else:
                ap.set_altitude_target(e["alt_m"])
        assert took(sim, ap.receive(sim.state_frame()))
    return sim.flown(), ap.history()


# ------------------------------------------------------------------------------------- tests

def test_mavsdk_reads_the_truth_lists_and_sets_parameters_and_commands_a_climb(tmp_path, procs, env):
    port = launcher.free_udp_port()
    client = mavsdk_client(tmp_path, procs, env, port)
    flight = Flight(tmp_path, procs, env, scenario_file(tmp_path, 60.0, 350.0), [port])
    assert client.reply(90).get("ev") == "connected"
    allp = client.ask(op="params")
    table = ControllerParams().parameter_table()
    assert allp["n"] == len(table) and allp["n_int"] == 0                 # all REAL32, all of them
    assert allp["values"]["BS_K1"] == 5.0 and allp["values"]["EQ_S2"] == pytest.approx(0.02)
    assert client.ask(op="set", name="BS_K3", value=8.5) == {"op": "set", "ok": True}
    assert client.ask(op="get", name="BS_K3")["value"] == 8.5
    bad = client.ask(op="set", name="BS_K3", value=500.0, wait=60)
    assert bad["ok"] is False                                            # refused (old value echoed)
    assert client.ask(op="get", name="BS_K3")["value"] == 8.5
    flight.fly()
    t_end = time.monotonic() + 60
    while not math.isfinite(client.ask(op="tel").get("pos", [math.nan])[0]):
        assert time.monotonic() < t_end, "no position from MAVSDK"
        time.sleep(0.1)
    assert client.ask(op="goto", lat=LAT0, lon=LON0, alt=360.0) == {"op": "goto", "ok": True}
    climb = client.ask(op="wait_alt", alt=360.0, tol=1.0, timeout=60, wait=90)
    flight.wait_landed()
    time.sleep(1.0)                                                       # streams carry the final state
    final = client.ask(op="tel")
    client.close()
    run = flight.stop()
    sim, ap, events = run["sim"], run["ap"], run["events"]
    # what MAVSDK shows is the simulator's truth (the last state flown)
    truth = sim[-1]
    assert final["pos"][0] == pytest.approx(truth[hc.C_H], abs=0.02)
    assert final["pos"][1] == pytest.approx(truth[hc.C_H], abs=0.02)       # home at 0 m AMSL
    assert final["att"] == pytest.approx(math.degrees(truth[hc.C_THETA]), abs=1e-3)
    assert final["fw"][0] == pytest.approx(scenario.load().aircraft.V_m_s, abs=0.02)
    assert final["n_pos"] > 20 and final["n_att"] > 40
    assert any("engaged" in t for t in final["texts"]) and any("altitude target 360.0" in t for t in final["texts"])
    # the parameter and the target reached the core between steps, and were logged
    assert [(e["event"], e.get("name")) for e in events] == [("param", "BS_K3"), ("altitude", None)]
    assert events[0]["after_time_us"] == -1                          # set before the first step
    t_c = events[1]["after_time_us"]
    assert 0 <= t_c <= 20_000_000
    j = row_after(t_c)
    params = ControllerParams().with_parameter("BS_K3", 8.5)
    assert np.all(ap[:j, sig.H_D] == 350.0)
    assert follows_reference_filter(ap, j, 360.0, params, 1e-3)            # through the reference filter
    assert ap[-1, sig.H_D] > 359.0 and abs(sim[-1, hc.C_H] - ap[-1, sig.H_D]) < 0.05
    # and MAVSDK watched the climb live
    alts = [a for _, a in climb["samples"] if math.isfinite(a)]
    # (a lockstep climb lasts about a wall-clock second at this machine's speed, so the
    # number of samples in it follows the flight's speed: a few, not a fixed count)
    assert len(alts) >= 4 and alts[0] < 352.0 and max(alts) > 359.0
    assert np.all(np.diff(alts) > -0.05)


def test_mavproxy_status_params_changealt_and_tlog(tmp_path, procs, env):
    port = launcher.free_udp_port()
    mp = mavproxy(tmp_path, port, procs, env)
    flight = Flight(tmp_path, procs, env, scenario_file(tmp_path, 30.0, 350.0), [port])
    mp.expect(rf"Received {N_PARAMS} parameters", timeout=90)              # FTP NAKed, parameter protocol at once
    mark = mp.send("status")
    mp.expect(r"HEARTBEAT \{type : 1, autopilot : 0", since=mark)
    mark = mp.send("param set BS_K2 8.5")
    mp.expect(r"AP: param BS_K2 = 8\.5", since=mark)
    mark = mp.send("param fetch BS_K2")
    mp.expect(r"BS_K2 = 8\.5000000", since=mark)
    mark = mp.send("param set BS_K2 0.1")
    mp.expect(r"AP: param BS_K2=0\.1 rejected: outside \[0\.5, 100\]", since=mark)
    mark = mp.send("long PREFLIGHT_STORAGE 1")                      # persist the changed parameters
    mp.expect(r"AP: params saved to params\.parm", since=mark)
    assert gs_file_pairs(tmp_path / "params.parm") == [("BS_K2", 8.5)]
    flight.fly()
    mp.expect(r"AP: controller ESO engaged", timeout=60)
    mark = mp.send("changealt 365")
    mp.expect(r"Got COMMAND_ACK: DO_CHANGE_ALTITUDE: ACCEPTED", since=mark)
    mark = mp.send("status ATTITUDE")
    mp.expect(r"ATTITUDE \{time_boot_ms : \d+", since=mark)
    flight.wait_landed()
    mp.close()
    run = flight.stop()
    events = run["events"]
    assert [(e["event"], e.get("name"), e.get("alt_m")) for e in events] == [
        ("param", "BS_K2", None), ("altitude", None, 365.0)]      # changealt's MISSION_ITEM repeat: no new target
    j = row_after(events[1]["after_time_us"])
    assert follows_reference_filter(run["ap"], j, 365.0, ControllerParams().with_parameter("BS_K2", 8.5), 1e-3)
    assert run["sim"][-1, hc.C_H] > run["sim"][j, hc.C_H] + 5.0       # changealt moved the vehicle
    # the telemetry log reads back with pymavlink's mavlogdump.py
    dump = subprocess.run([sys.executable, MAVLOGDUMP, "--types", "HEARTBEAT,PARAM_VALUE,ATTITUDE,STATUSTEXT",
                           str(mp.tlog)], capture_output=True, text=True, timeout=60)
    assert dump.returncode == 0, dump.stderr
    lines = dump.stdout.splitlines()
    # (how many ATTITUDEs it holds is 10 Hz × the lockstep flight's wall time, 2-4 s here and
    # shorter on a faster machine: the rate check below judges the stream, not a count)
    assert sum("ATTITUDE {" in ln for ln in lines) >= 5 and sum("HEARTBEAT {" in ln for ln in lines) >= 3
    assert any("PARAM_VALUE {param_id : BS_K2, param_value : 8.5" in ln for ln in lines)
    assert any("rejected" in ln for ln in lines if "STATUSTEXT" in ln)
    # wall-clock rates held while the lockstep loop ran flat out (no starvation by HIL callbacks)
    att = wall_times(mp.tlog, "ATTITUDE")                           # (wall s, sim ms) while sim time moves
    moving = att[att[:, 1] < att[-1, 1]]
    t0, t1 = moving[0, 0], moving[-1, 0]
    sim_s = (moving[-1, 1] - moving[0, 1]) * 1e-3
    # (how much faster than real time the lockstep ran depends on the machine's load: 0.35x was
    # seen beside a long flight at load 11; the rates below are what must hold either way)
    hb = wall_times(mp.tlog, "HEARTBEAT")[:, 0]
    hb = hb[(hb >= t0 - 2.0) & (hb <= t1 + 2.0)]      # at least 3 at 1 Hz, however short the flight
    assert len(hb) >= 3 and np.max(np.diff(hb)) < 2.0 and abs(np.median(np.diff(hb)) - 1.0) < 0.05
    assert 8.0 < (len(moving) - 1) / (t1 - t0) < 11.5                  # ATTITUDE at its default 10 Hz
    print(f"lockstep x{sim_s / (t1 - t0):.1f}: heartbeat gaps {np.round(np.diff(hb), 3).tolist()} s, "
          f"ATTITUDE {(len(moving) - 1) / (t1 - t0):.2f} Hz", file=sys.stderr)


def test_mavproxy_tunes_a_users_law_mid_flight_and_the_replay_reproduces_it(tmp_path, procs, env):
    """docs/own-controller.md step 4 with MAVProxy itself: a law loaded from examples/ shows its
    parameters beside the autopilot's, takes a gain within its bounds mid-flight, refuses one
    outside them, and the journal carries the change so that replay reproduces the flight."""
    from examples.pd import PDParams

    port = launcher.free_udp_port()
    mp = mavproxy(tmp_path, port, procs, env)
    flight = Flight(tmp_path, procs, env, scenario_file(tmp_path, 40.0, 350.0), [port],
                    extra=("--controller", "examples.pd:Law"))
    # (the law's kernels compile on its first flight: up to minutes on a loaded 2-core machine)
    n = int(mp.expect(r"Received (\d+) parameters", timeout=400).group(1))
    assert n == N_PARAMS + len(PDParams.table())             # the law's gains listed too
    mark = mp.send("param show PD_K_H")
    mp.expect(r"PD_K_H\s+1\.0", since=mark)
    flight.fly()
    mp.expect(r"AP: controller \S+ engaged", timeout=60)
    mark = mp.send("param set PD_K_H 2")
    mp.expect(r"AP: param PD_K_H = 2", since=mark)
    mark = mp.send("param set PD_K_H 500")
    mp.expect(r"AP: param PD_K_H=500 rejected: outside \[0, 100\]", since=mark)
    flight.wait_landed()
    mp.close()
    run = flight.stop()
    changes = [(e["event"], e.get("name"), e.get("value")) for e in run["events"]]
    assert changes == [("param", "PD_K_H", 2.0)]                          # the refused value never reached the law
    assert b"examples.pd:Law" in (flight.out / "autopilot_journal.bin").read_bytes()   # replay loads it from there
    rep = subprocess.run(cli("replay", str(flight.out), "--json"), capture_output=True, text=True, env=env,
                         timeout=300)
    assert rep.returncode == 0, rep.stderr[-2000:]
    res = json.loads(rep.stdout)
    assert res["reproduced"] is True and res["param_changes"] == 1


def test_two_ground_stations_share_telemetry_and_parameters_and_retune_mid_flight(tmp_path, procs, env):
    p_mp, p_sdk = launcher.free_udp_port(), launcher.free_udp_port()
    mp = mavproxy(tmp_path, p_mp, procs, env)
    client = mavsdk_client(tmp_path, procs, env, p_sdk)
    scn = scenario_file(tmp_path, 30.0, None)                    # the paper's 350 -> 450 m step, 30 s
    flight = Flight(tmp_path, procs, env, scn, [p_mp, p_sdk])
    assert client.reply(90).get("ev") == "connected"
    mp.expect(rf"Received {N_PARAMS} parameters", timeout=90)
    assert client.ask(op="set", name="EMU_W1", value=5.0)["ok"]     # MAVSDK sets ...
    mp.expect(r"AP: param EMU_W1 = 5")
    mark = mp.send("param show EMU_W1")
    mp.expect(r"EMU_W1\s+5\.0", since=mark)                          # ... MAVProxy sees it
    flight.fly()
    t_end = time.monotonic() + 60
    while (client.ask(op="tel").get("pos") or [0])[0] < 360.0:     # climbing
        assert time.monotonic() < t_end
        time.sleep(0.05)
    mark = mp.send("param set BS_K1 2.5")                            # MAVProxy retunes mid-flight ...
    mp.expect(r"AP: param BS_K1 = 2\.5", since=mark)
    assert client.ask(op="get", name="BS_K1")["value"] == 2.5       # ... MAVSDK sees it
    flight.wait_landed()
    time.sleep(0.5)
    tel = client.ask(op="tel")
    client.close()
    mp.close()
    run = flight.stop()
    assert tel["n_pos"] > 10 and tel["n_att"] > 20                   # both received telemetry
    dump = subprocess.run([sys.executable, MAVLOGDUMP, "--types", "ATTITUDE", str(mp.tlog)],
                          capture_output=True, text=True, timeout=60)
    assert dump.stdout.count("ATTITUDE {") > 20
    events = run["events"]
    assert [(e["event"], e["name"], e["value"]) for e in events] == [("param", "EMU_W1", 5.0), ("param", "BS_K1", 2.5)]
    t_c = events[1]["after_time_us"]
    assert t_c > 0
    # the change shows in the time history: identical to the flight without it up to the
    # change, different after it; the retuned flight stays bounded
    sc = scenario.load(str(scn))
    base_params = ControllerParams().with_parameter("EMU_W1", 5.0)
    base_sim, base_ap = replay(sc, base_params, [])
    ap, sim = run["ap"], run["sim"]
    j = row_after(t_c)
    assert np.array_equal(ap[:j], base_ap[:j]) and not np.array_equal(ap[j:j + 200], base_ap[j:j + 200])
    assert abs(ap[j + 100, sig.Z_MU] - base_ap[j + 100, sig.Z_MU]) > 0            # μ_r uses k1 at once
    assert np.max(np.abs(ap[:, sig.Z_H])) < 1.0 and np.max(np.abs(ap[:, sig.DELTA1])) < 0.44
    assert np.max(np.abs(sim[j:, hc.C_ALPHA])) <= np.max(np.abs(base_sim[:, hc.C_ALPHA]))  # no worse than start-up
    assert abs(sim[-1, hc.C_H] - base_sim[-1, hc.C_H]) < 1.0 and not run["report"]["errors"]
    # and the flight is reproducible from the logged changes, bit for bit
    re_sim, re_ap = replay(sc, ControllerParams(), events)
    assert np.array_equal(re_ap, ap) and np.array_equal(re_sim, sim)


def test_two_clients_attached_do_not_change_the_paper_scenario(tmp_path, procs, env):
    """Paper scenario over UDP with MAVProxy and MAVSDK attached vs the same cores with no ground
    station at all (in memory; test_sitl_two_process shows that equals the UDP run bit for bit)."""
    sc = scenario.load()
    params = ControllerParams()
    alone = inproc.fly(sc, params)
    p_mp, p_sdk = launcher.free_udp_port(), launcher.free_udp_port()
    mp = mavproxy(tmp_path, p_mp, procs, env)
    client = mavsdk_client(tmp_path, procs, env, p_sdk)
    mp.expect(r"MAV>", timeout=180)                          # MAVProxy up and listening too
    watched, out1, st1 = launcher.fly_two_process(
        sc, params, None, str(tmp_path / "watched"), timeout_s=30,
        autopilot_args=["--gcs", f"udpout:127.0.0.1:{p_mp}", "--gcs", f"udpout:127.0.0.1:{p_sdk}"])
    assert client.reply(30).get("ev") == "connected"
    mp.expect(rf"Received {N_PARAMS} parameters", timeout=30)
    tel = client.ask(op="tel")
    client.close()
    mp.close()
    assert st1 == 0
    assert tel["n_pos"] > 10
    report = json.loads((out1 / "autopilot_report.json").read_text())["gcs"]
    # both links were live for the whole flight: the default streams are ~60 messages/s of wall
    # time (a lockstep flight now takes a few seconds), and each client talked back
    wall = watched["launcher_wall_seconds"]
    assert [(ln["tx"] > 30 * wall, ln["rx_messages"] > 3) for ln in report["links"]] == [(True, True)] * 2, \
        (wall, report["links"])
    metrics = alone.metrics
    assert {k: watched[k] for k in metrics} == metrics                     # every metric, exactly
    w = rundir.read(out1)
    assert np.array_equal(w["sim"], alone.sim) and np.array_equal(w["ap"], alone.ap)
    print(f"paper scenario, two clients attached vs none: max|e| {watched['max_abs_error_m']!r} vs "
          f"{metrics['max_abs_error_m']!r}, real-time factor {watched['real_time_factor']:.1f}", file=sys.stderr)


def test_clients_installed():
    """The clients come from the test extra; fail loudly (not skip) if they are missing."""
    assert MAVPROXY and MAVLOGDUMP, "pip install -e .[test] installs MAVProxy and pymavlink's tools"
    import mavsdk  # noqa: F401

    assert os.access(MAVPROXY, os.R_OK)


def test_mavsdk_and_mavproxy_join_a_real_time_flight_mid_way_without_disturbing_it(tmp_path, procs, env):
    """Real time, 30 s of the paper's scenario (its uncertainty and disturbances): at t ≈ 5 s
    MAVSDK and MAVProxy connect (a parameter download each, a parameter set each, a new
    altitude target of 460 m from MAVSDK). Before issue 10 the autopilot stalled up to
    ~60 ms here and the flight could diverge; the law now rides through such stalls
    (gaps stepped through, newest state only, nice -10)."""
    duration = 30.0     # the clients join at ~5 s; on a loaded machine they take longer to
                        # download and set (12.7 s seen, 26.6 s at load 11, MAVSDK's own start-up
                        # of up to 30 s included then; it is started ahead now), and the flight
                        # must outlast that
    p_mp, p_sdk = launcher.free_udp_port(), launcher.free_udp_port()
    # MAVSDK starting beside the flight's warm-up (its start-up is not the join), connecting at ~5 s
    client = mavsdk_client(tmp_path, procs, env, None)
    out = tmp_path / "run"
    fly = subprocess.Popen(cli("fly", "--real-time", "--duration", repr(duration), "--out", str(out), "--json",
                               "--gcs", f"udpout:127.0.0.1:{p_mp}", "--gcs", f"udpout:127.0.0.1:{p_sdk}"),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path)
    procs.append(fly)
    started: queue.Queue = queue.Queue()
    err: list[str] = []

    def read_err():
        for line in fly.stderr:
            err.append(line)
            if line.startswith("sim: HIL link"):
                started.put(time.monotonic())

    threading.Thread(target=read_err, daemon=True).start()
    try:
        t0 = started.get(timeout=300)                       # both processes warmed up, the clock runs
    except queue.Empty:
        raise AssertionError("the flight never started:\n" + "".join(err[-30:])) from None
    time.sleep(max(0.0, t0 + 3.5 - time.monotonic()))
    mp = mavproxy(tmp_path, p_mp, procs, env)               # slow to start: connects at ~5 s
    time.sleep(max(0.0, t0 + 4.5 - time.monotonic()))
    mavsdk_listen(client, p_sdk)
    assert client.reply(30).get("ev") == "connected"
    allp = client.ask(op="params")
    mp.expect(rf"Received {N_PARAMS} parameters", timeout=30)
    assert allp["n"] == len(ControllerParams().parameter_table())
    assert client.ask(op="set", name="BS_K3", value=8.5) == {"op": "set", "ok": True}
    assert client.ask(op="goto", lat=LAT0, lon=LON0, alt=460.0) == {"op": "goto", "ok": True}
    mark = mp.send("param set BS_K2 8.5")
    mp.expect(r"AP: param BS_K2 = 8\.5", since=mark)
    t_done = time.monotonic() - t0
    stdout, _ = fly.communicate(timeout=duration + 120)
    client.close()
    mp.close()
    assert fly.returncode == 0, "".join(err[-40:])
    summary = json.loads(stdout)
    report = json.loads((out / "autopilot_report.json").read_text())
    events = json.loads((out / "gcs_events.json").read_text())
    # the clients did what they asked, mid-flight, and the changes reached the core
    assert sorted((e["event"], e.get("name"), e.get("alt_m")) for e in events) == [
        ("altitude", None, 460.0), ("param", "BS_K2", None), ("param", "BS_K3", None)]
    t_join = min(e["after_time_us"] for e in events) * 1e-6
    assert 3.0 < t_join < duration - 4.0, t_join
    # the flight stayed in the paper's band through it (truth h against the reference h_d)
    _, simh = rundir.read_sim(out)
    _, aph, ap_t = rundir.read_autopilot(out)
    i_sim, i_ap = hc.pair_rows(len(simh), len(aph), ap_t, 1000)
    t = simh[i_sim, hc.C_T]
    err_h = np.abs(simh[i_sim, hc.C_H] - aph[i_ap, sig.H_D])
    assert not summary["diverged"] and summary["sim_report"]["steps"] == int(duration * 1000)
    assert np.max(err_h[t > 1.0]) < 0.2 and np.max(err_h[t > t_join]) < 0.2
    # the autopilot's own account: every reply timed, nothing compiled in flight
    lat = summary["autopilot_reply_latency_ms"]
    assert lat == report["reply_latency_ms"] and lat["n"] == report["steps"] + report["failsafe"]["repeats"] > 0
    assert lat["p50"] <= lat["p99"] <= lat["p99.9"] <= lat["max"]
    assert lat["p99.9"] < 50.0       # generous (0.2-4.6 ms measured here, 0.6 ms beside two CPU hogs)
    assert report["compiled_after_ready"] == []
    turns = report["gcs"]["turn_cpu_ms"]
    t_alt = next(e["after_time_us"] for e in events if e["event"] == "altitude")
    assert aph[-1, sig.H_D] > aph[np.searchsorted(ap_t, t_alt), sig.H_D] + 0.3   # the new target was flown towards
    print(f"real time, MAVSDK + MAVProxy joined at t={t_join:.2f} s (done {t_done:.1f} s): max|h-h_d| after "
          f"{np.max(err_h[t > t_join]):.4f} m; reply latency p50 {lat['p50']:.3f} / p99 {lat['p99']:.3f} / p99.9 "
          f"{lat['p99.9']:.3f} / max {lat['max']:.2f} ms; {report['superseded']} superseded; GCS turns CPU p99.9 "
          f"{turns['p99.9']:.3f} / max {turns['max']:.3f} ms, wall max {report['gcs']['turn_ms']['max']:.2f} ms",
          file=sys.stderr)
