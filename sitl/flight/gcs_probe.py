"""Ground-station probes against any MAVLink vehicle on UDP: the same questions put by the same
real clients to PX4 SITL and to our autopilot, answered as a dict (issue 19, item 4(b)).

Three probes, each a real ground station in a child process of its own (started here, with a
timeout, always reaped):

* :func:`probe_mavsdk` — MAVSDK 4.x (the native binding, as ``tests/test_gcs_clients.py``):
  the telemetry plugin's subscriptions (position, home, attitude, velocity, flight mode,
  armed, in_air / landed state, health, battery, GPS info and raw GPS, heading, altitude,
  fixed-wing metrics, RC status, epoch time, status texts), the info plugin (version,
  identification, product, flight information), the param plugin (list, get, set, set back),
  the action plugin (arm, hold, goto at +``climb_m``, disarm) and the mission plugin (upload
  two waypoints, download them, start, progress). Each call gets its own timeout; a failure
  is the client's error text, never an exception here.
* :func:`probe_mavproxy` — MAVProxy: parameter download, ``status``, ``param show`` /
  ``param set`` / ``param fetch``, ``mode`` (the list, then a change), ``changealt``, and
  ``long REQUEST_MESSAGE`` for AUTOPILOT_VERSION, PROTOCOL_VERSION and HOME_POSITION; its
  telemetry log is then read back.
* :func:`tlog_summary` — a tlog both ways (MAVProxy records what it sends and what it
  receives): per direction the message types, counts and rates, plus the fields a ground
  station keys on (HEARTBEAT, SYS_STATUS sensor bits, AUTOPILOT_VERSION capabilities,
  EXTENDED_SYS_STATE, HOME_POSITION, GPS_RAW_INT, BATTERY_STATUS).

Endpoints are written as the vehicle's side seen from the client, in pymavlink's syntax:
``udpout:127.0.0.1:P`` sends to a vehicle listening on P (PX4's GCS port 18570 + instance, its
API port 14580 + instance; our ``--gcs udpin:127.0.0.1:P``), ``udpin:127.0.0.1:P`` listens for a
vehicle sending to P (our default ``--gcs udpout``). Nothing here listens on 14550.

:func:`compare` turns two results (PX4's, ours) into the rows of the table in
``docs/ground-stations-vs-px4.md``. This module only starts clients; it imports no core.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Iterator
from pathlib import Path
from typing import Any

BIN = Path(sys.executable).parent

#: The MAVSDK client: argv = URL, then a JSON object of options; prints one JSON object (the
#: results) on stdout, its log on stderr. Every step has its own timeout.
MAVSDK_CLIENT = r'''
import asyncio, json, math, sys, time
import mavsdk
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.info import InfoAsync
from mavsdk.asyncio.plugins.mission import MissionAsync
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.mission import MissionItem, MissionPlan

mavsdk.log_subscribe(lambda level, msg, f, line: print(f"[{level.name}] {msg}", file=sys.stderr, flush=True) or True)
URL, OPT = sys.argv[1], json.loads(sys.argv[2])
T = OPT.get("step_timeout_s", 10.0)

def plain(v, depth=0):
    """A MAVSDK value as JSON: enums by name, objects by their public fields, NaN as None."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, (bool, int, str)) or v is None:
        return v.name if hasattr(v, "name") and not isinstance(v, bool) and type(v).__name__ != "int" else v
    if isinstance(v, (list, tuple)):
        return [plain(x, depth + 1) for x in v[:20]]
    if isinstance(v, dict):
        return {str(k): plain(x, depth + 1) for k, x in v.items()}
    if depth > 3:
        return repr(v)
    if not hasattr(v, "__dict__"):
        return repr(v)
    return {k: plain(x, depth + 1) for k, x in vars(v).items() if not k.startswith("_")}

async def step(res, name, coro, timeout=None):
    t0 = time.monotonic()
    try:
        v = await asyncio.wait_for(coro, timeout or T)
        res[name] = {"ok": True, "value": plain(v), "s": round(time.monotonic() - t0, 3)}
    except asyncio.TimeoutError:
        res[name] = {"ok": False, "error": f"timeout after {timeout or T} s"}
    except Exception as exc:
        res[name] = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
    return res[name]

async def counted(coro):
    v = await coro
    return {"n_int": len(v.int_params), "n_float": len(v.float_params), "n_custom": len(v.custom_params)}

async def first(gen):
    async for v in gen:
        return v

TOPICS = ["position", "home", "in_air", "landed_state", "armed", "attitude_euler", "velocity_ned", "gps_info",
          "raw_gps", "battery", "flight_mode", "health", "health_all_ok", "status_text", "fixedwing_metrics",
          "heading", "altitude", "rc_status", "unix_epoch_time", "vtol_state"]

async def watch(tel, topic, store):
    try:
        async for v in getattr(tel, "subscribe_" + topic)():
            s = store[topic]
            s["n"] += 1
            s["last"] = plain(v)
            if s["n"] == 1:
                s["first_s"] = round(time.monotonic() - store["_t0"], 3)
            if topic == "flight_mode":
                s.setdefault("seen", [])
                if plain(v) not in s["seen"]:
                    s["seen"].append(plain(v))
            if topic == "status_text":
                s.setdefault("texts", []).append(getattr(v, "text", ""))
                s["texts"] = s["texts"][-30:]
    except Exception as exc:
        store[topic]["error"] = f"{type(exc).__name__}: {exc}"

async def main():
    out = {"url": URL}
    t_start = time.monotonic()
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as m:
        await m.add_any_connection(URL)
        system = await m.first_autopilot(timeout_s=OPT.get("connect_timeout_s", 60.0))
        if system is None:
            out["connected"] = False
            print(json.dumps(out), flush=True)
            return
        out["connected"] = True
        out["connect_s"] = round(time.monotonic() - t_start, 3)
        tel, info, par = TelemetryAsync(system), InfoAsync(system), ParamAsync(system)
        act, mis = ActionAsync(system), MissionAsync(system)
        store = {t: {"n": 0} for t in TOPICS}
        store["_t0"] = time.monotonic()
        tasks = [asyncio.ensure_future(watch(tel, t, store)) for t in TOPICS]
        await asyncio.sleep(OPT.get("listen_s", 8.0))
        listened = time.monotonic() - store["_t0"]
        inf = out["info"] = {}
        await step(inf, "version", info.get_version())
        await step(inf, "identification", info.get_identification())
        await step(inf, "product", info.get_product())
        await step(inf, "speed_factor", info.get_speed_factor())
        await step(inf, "flight_information", first(info.subscribe_flight_information()))
        pr = out["param"] = {}
        await step(pr, "get_all", counted(par.get_all_params()), timeout=OPT.get("param_timeout_s", 60.0))
        name, new = OPT["param"], OPT["param_value"]
        got = await step(pr, "get", par.get_param_float(name))
        await step(pr, "set", par.set_param_float(name, new))
        await step(pr, "get_after_set", par.get_param_float(name))
        if got["ok"]:
            await step(pr, "set_back", par.set_param_float(name, got["value"]))
        pos = store["position"].get("last") or {}
        lat, lon = pos.get("latitude_deg"), pos.get("longitude_deg")
        alt, rel = pos.get("absolute_altitude_m"), pos.get("relative_altitude_m")
        ms = out["mission"] = {}
        if None not in (lat, lon, rel):
            hdg = math.radians((store["heading"].get("last") or {}).get("heading_deg") or 0.0)
            items = []
            for k, d in enumerate((OPT.get("wp_ahead_m", 600.0), 2 * OPT.get("wp_ahead_m", 600.0))):
                dlat = d * math.cos(hdg) / 6378137.0
                dlon = d * math.sin(hdg) / (6378137.0 * math.cos(math.radians(lat)))
                items.append(MissionItem(lat + math.degrees(dlat), lon + math.degrees(dlon),
                                         rel + OPT.get("climb_m", 10.0) * (k + 1), float("nan"), True,
                                         float("nan"), float("nan"), None, float("nan"), float("nan"),
                                         OPT.get("accept_m", 5.0), float("nan"), float("nan"), None))
            await step(ms, "upload", mis.upload_mission(MissionPlan(items)), timeout=20.0)
            dl = await step(ms, "download", mis.download_mission(), timeout=20.0)
            if dl["ok"]:
                dl["value"] = [{"lat": i["latitude_deg"], "lon": i["longitude_deg"],
                                "rel_alt": i["relative_altitude_m"]} for i in dl["value"]["mission_items"]]
        else:
            ms["upload"] = {"ok": False, "error": "no position from telemetry"}
        ac = out["action"] = {}
        if OPT.get("actions", True):
            await step(ac, "arm", act.arm())
            await asyncio.sleep(0.5)
            await step(ac, "hold", act.hold())
            await asyncio.sleep(1.5)
            ac["flight_mode_after_hold"] = store["flight_mode"].get("last")
            if None not in (lat, lon, alt):
                await step(ac, "goto", act.goto_location(lat, lon, alt + OPT.get("climb_m", 10.0), float("nan")))
                await asyncio.sleep(1.5)
                ac["flight_mode_after_goto"] = store["flight_mode"].get("last")
            if ms.get("upload", {}).get("ok"):
                await step(ms, "start", mis.start_mission())
                await asyncio.sleep(2.0)
                await step(ms, "progress", mis.mission_progress(), timeout=3.0)
                ac["flight_mode_after_mission_start"] = store["flight_mode"].get("last")
                await step(ms, "pause", mis.pause_mission())
            await step(ac, "disarm", act.disarm())
            await asyncio.sleep(1.0)
        store.pop("_t0")
        for s in store.values():
            if "first_s" not in s and s["n"]:
                pass
        out["telemetry"] = store
        out["listen_s"] = round(listened, 3)
        for t in tasks:
            t.cancel()
    print(json.dumps(out), flush=True)

asyncio.run(main())
'''


def _mavsdk_url(url: str) -> str:
    """pymavlink's ``udpout:H:P`` / ``udpin:H:P`` as MAVSDK writes it (``udpout://H:P``)."""
    scheme, _, rest = url.partition(":")
    if scheme not in ("udpin", "udpout"):
        raise ValueError(f"{url!r}: expected udpin:HOST:PORT or udpout:HOST:PORT")
    return f"{scheme}://{rest}"


def probe_mavsdk(url: str, workdir: Path, *, param: str, param_value: float, actions: bool = True,
                 listen_s: float = 8.0, climb_m: float = 10.0, timeout_s: float = 180.0,
                 env: dict | None = None) -> dict:
    """Run the MAVSDK probe against ``url``; the client's results (``connected`` False if no
    autopilot answered). ``param`` is a REAL32 parameter the vehicle has, set to
    ``param_value`` and back."""
    workdir.mkdir(parents=True, exist_ok=True)
    script = workdir / "mavsdk_probe.py"
    script.write_text(MAVSDK_CLIENT)
    opt = {"param": param, "param_value": param_value, "actions": actions, "listen_s": listen_s,
           "climb_m": climb_m}
    with open(workdir / "mavsdk_probe.err", "w") as err:
        p = subprocess.Popen([sys.executable, str(script), _mavsdk_url(url), json.dumps(opt)],
                             stdout=subprocess.PIPE, stderr=err, text=True, env=env)
        try:
            stdout, _ = p.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.communicate(timeout=10)
            return {"url": url, "connected": False, "error": f"MAVSDK probe timed out after {timeout_s} s"}
    for line in reversed(stdout.splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    return {"url": url, "connected": False, "error": f"MAVSDK probe exited {p.returncode} without a result"}


class _MavProxy:
    """MAVProxy with commands on stdin; its output collected for :meth:`expect`."""

    def __init__(self, url: str, workdir: Path, env: dict | None, source_system: int):
        exe = shutil.which("mavproxy.py", path=str(BIN)) or shutil.which("mavproxy.py")
        if exe is None:
            raise FileNotFoundError("mavproxy.py not found (pip install -e .[test] installs MAVProxy)")
        self.tlog = workdir / "mavproxy.tlog"
        self.p = subprocess.Popen([sys.executable, exe, f"--master={url}", f"--logfile={self.tlog}",
                                   f"--state-basedir={workdir}", f"--source-system={source_system}"],
                                  cwd=workdir, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True, env=env, bufsize=1)
        self.out = ""
        self.lock = threading.Lock()
        threading.Thread(target=self._read, daemon=True).start()
        self.send("set requireexit True")          # so that "exit" ends it at once

    def _read(self):
        for line in self.p.stdout:
            with self.lock:
                self.out += line

    def send(self, line: str) -> int:
        with self.lock:
            mark = len(self.out)
        self.p.stdin.write(line + "\n")
        self.p.stdin.flush()
        return mark

    def expect(self, pattern: str, timeout: float, since: int = 0) -> re.Match | None:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            with self.lock:
                m = re.search(pattern, self.out[since:])
            if m or self.p.poll() is not None:
                return m
            time.sleep(0.05)
        return None

    def since(self, mark: int) -> str:
        with self.lock:
            return self.out[mark:]

    def close(self):
        try:
            self.send("exit")
            self.p.wait(timeout=15)
        except (subprocess.TimeoutExpired, BrokenPipeError, OSError):
            self.p.kill()
            self.p.wait(timeout=5)


def probe_mavproxy(url: str, workdir: Path, *, param: str, param_value: float, mode: str | None = None,
                   alt_m: float | None = None, params_timeout_s: float = 60.0, env: dict | None = None,
                   source_system: int = 250) -> dict:
    """Run the MAVProxy probe against ``url``: parameters, status, mode, changealt, requested
    messages; its tlog summarised by :func:`tlog_summary`. ``mode``: the mode to change to
    (None: the first in MAVProxy's list); ``alt_m``: the changealt target (None: skipped)."""
    workdir.mkdir(parents=True, exist_ok=True)
    mp = _MavProxy(url, workdir, env, source_system)
    res: dict[str, Any] = {"url": url}
    t0 = time.monotonic()
    try:
        m = mp.expect(r"Received (\d+) parameters", params_timeout_s)
        res["params_received"] = int(m.group(1)) if m else None
        res["params_s"] = round(time.monotonic() - t0, 3)
        res["ftp_used"] = bool(re.search(r"ftp|FTP", mp.since(0)) and "param.pck" in mp.since(0))
        mark = mp.send("status")
        mp.expect(r"SYS_STATUS \{", 5, mark)
        time.sleep(0.3)
        text = mp.since(mark)
        res["status_types"] = sorted(set(re.findall(r"^([A-Z_0-9]+) \{", text, re.M)))
        hb = re.search(r"HEARTBEAT \{([^}]*)\}", text)
        res["status_heartbeat"] = hb.group(1) if hb else None
        mark = mp.send(f"param fetch {param}")           # one value, whether or not the list is complete
        m = mp.expect(rf"{param} = (-?[0-9.e+-]+)", 10, mark)
        res["param_fetch"] = float(m.group(1)) if m else None
        mark = mp.send(f"param show {param}")
        m = mp.expect(rf"{param}\s+(-?[0-9.e+-]+)", 5, mark)
        res["param_show"] = float(m.group(1)) if m else None
        # MAVProxy prints a fetched value only when it changes what it holds: read = either
        res["param_read"] = res["param_fetch"] if res["param_fetch"] is not None else res["param_show"]
        mark = mp.send(f"param set {param} {param_value!r}")
        time.sleep(1.5)
        mark2 = mp.send(f"param fetch {param}")
        m = mp.expect(rf"{param} = (-?[0-9.e+-]+)", 10, mark2)
        res["param_set_then_fetch"] = float(m.group(1)) if m else None
        res["param_set_output"] = mp.since(mark)[-400:]
        if res["param_read"] is not None:
            mp.send(f"param set {param} {res['param_read']!r}")
            time.sleep(0.5)
        mark = mp.send("mode")
        m = mp.expect(r"Available modes: *(.*)", 5, mark)
        modes = re.split(r"[,\s]+", m.group(1).strip()) if m else []
        res["modes"] = modes
        res["mode_before"] = _mode_line(mp.since(0))
        if modes or mode:
            target = mode or modes[0]
            mark = mp.send(f"mode {target}")
            time.sleep(2.0)
            res["mode_set"] = target
            res["mode_output"] = mp.since(mark)[-400:]
            res["mode_after"] = _mode_line(mp.since(mark))
        if alt_m is not None:
            mark = mp.send(f"changealt {alt_m!r}")
            mp.expect(r"Got COMMAND_ACK: DO_CHANGE_ALTITUDE", 15, mark)
            time.sleep(1.0)                              # its MISSION_ITEM's MISSION_ACK
            res["changealt_output"] = mp.since(mark)[-400:]
        for msgid in REQUESTS.values():
            mp.send(f"long REQUEST_MESSAGE {msgid}")
            time.sleep(1.0)
        time.sleep(4.0)                                  # the last answers, on a loaded machine
        res["texts"] = re.findall(r"(?:AP|APM|PX4): (.*)", mp.since(0))[-40:]
        res["session_s"] = round(time.monotonic() - t0, 3)
    finally:
        mp.close()
        (workdir / "mavproxy.out").write_text(mp.since(0))
    res["tlog"] = tlog_summary(mp.tlog, source_system)
    # the ACKs from the tlog (MAVProxy prints some late, REQUEST_MESSAGE's not at all), in order
    all_acks = res["tlog"].get("acks", [])
    res["mode_acks"] = [r for c, r in all_acks if c == "DO_SET_MODE"]
    if alt_m is not None:
        res["changealt_acks"] = [f"{c}: {r}" for c, r in all_acks if c == "DO_CHANGE_ALTITUDE"]
    acks = [r for c, r in all_acks if c == "REQUEST_MESSAGE"][-len(REQUESTS):]
    for (name, _), ack in zip(REQUESTS.items(), acks + ["no ACK"] * (len(REQUESTS) - len(acks)), strict=True):
        res[f"request_{name}"] = ack
    return res


#: Messages the MAVProxy probe asks for with MAV_CMD_REQUEST_MESSAGE, in this order.
REQUESTS = {"AUTOPILOT_VERSION": 148, "PROTOCOL_VERSION": 300, "HOME_POSITION": 242, "FLIGHT_INFORMATION": 264}


def _mode_line(text: str) -> str | None:
    """The last mode name MAVProxy put in its prompt or announced (``MODE> `` / ``Mode X``)."""
    names = re.findall(r"^([A-Z][A-Za-z0-9_.()]*)> ", text, re.M) + \
        re.findall(r"\bMode ([A-Z][A-Za-z0-9_.()]*)", text)
    return names[-1] if names else None


#: MAV_PROTOCOL_CAPABILITY bit names (common.xml).
_CAPS = ("MISSION_FLOAT", "PARAM_FLOAT", "MISSION_INT", "COMMAND_INT", "PARAM_ENCODE_BYTEWISE", "FTP",
         "SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT", "TERRAIN",
         "SET_ACTUATOR_TARGET", "FLIGHT_TERMINATION", "COMPASS_CALIBRATION", "MAVLINK2", "MISSION_FENCE",
         "MISSION_RALLY", "RESERVED2", "PARAM_ENCODE_C_CAST", "COMPONENT_IMPLEMENTS_GIMBAL_MANAGER",
         "COMPONENT_ACCEPTS_GCS_CONTROL")


def capability_names(caps: int) -> list[str]:
    """AUTOPILOT_VERSION.capabilities as MAV_PROTOCOL_CAPABILITY names."""
    return [n for k, n in enumerate(_CAPS) if caps >> k & 1]


def sensor_names(bits: int) -> list[str]:
    """MAV_SYS_STATUS_SENSOR bits as names (pymavlink's enum)."""
    from pymavlink.dialects.v20 import common as mav

    entries = mav.enums["MAV_SYS_STATUS_SENSOR"]
    return [entries[v].name.removeprefix("MAV_SYS_STATUS_").removeprefix("SENSOR_") for v in sorted(entries)
            if v and v & bits and bin(v).count("1") == 1]


def _enum(enum: str, value: int) -> str:
    from pymavlink.dialects.v20 import common as mav

    e = mav.enums[enum].get(value)
    return e.name.split("_", 2)[-1] if e is not None and enum == "MAV_CMD" else \
        (e.name.removeprefix(enum + "_") if e is not None else str(value))


def tlog_summary(tlog: Path, gcs_sysid: int) -> dict:
    """What each side sent in a MAVProxy tlog: per direction the message types with count and
    rate [Hz over the log's span], and the fields of the vehicle's key messages."""
    from pymavlink import mavutil

    if not tlog.exists():
        return {"error": f"{tlog} missing"}
    log = mavutil.mavlink_connection(str(tlog))
    times: dict[str, dict[str, list[float]]] = {"vehicle": defaultdict(list), "gcs": defaultdict(list)}
    last: dict[str, Any] = {}
    vehicle: tuple[int, int] | None = None
    comps: Counter = Counter()
    acks: list[tuple[str, str]] = []
    cmds: Counter = Counter()
    while (m := log.recv_match()) is not None:
        t = m.get_type()
        if t == "BAD_DATA":
            continue
        src = (m.get_srcSystem(), m.get_srcComponent())
        if src[0] == gcs_sysid:
            times["gcs"][t].append(m._timestamp)
            if t in ("COMMAND_LONG", "COMMAND_INT"):
                cmds[_enum("MAV_CMD", m.command)] += 1
            continue
        if t == "COMMAND_ACK":
            acks.append((_enum("MAV_CMD", m.command), _enum("MAV_RESULT", m.result)))
        if vehicle is None and t == "HEARTBEAT" and m.autopilot != mavutil.mavlink.MAV_AUTOPILOT_INVALID:
            vehicle = src
        comps[f"{src[0]}/{src[1]}"] += 1
        times["vehicle"][t].append(m._timestamp)
        if src == vehicle or vehicle is None:
            last[t] = m.to_dict()
    out: dict[str, Any] = {"vehicle_ids": f"{vehicle[0]}/{vehicle[1]}" if vehicle else None,
                           "components": dict(comps), "acks": acks, "gcs_commands": dict(cmds)}
    for side, d in times.items():
        span = {}
        for t, ts in sorted(d.items()):
            rate = (len(ts) - 1) / (ts[-1] - ts[0]) if len(ts) > 2 and ts[-1] > ts[0] else None
            span[t] = {"n": len(ts), "hz": round(rate, 2) if rate else None}
        out[side] = span
    hb = last.get("HEARTBEAT")
    if hb:
        out["HEARTBEAT"] = {k: hb[k] for k in ("type", "autopilot", "base_mode", "custom_mode", "system_status",
                                                "mavlink_version")}
    ss = last.get("SYS_STATUS")
    if ss:
        out["SYS_STATUS"] = {"present": sensor_names(ss["onboard_control_sensors_present"]),
                             "enabled": sensor_names(ss["onboard_control_sensors_enabled"]),
                             "healthy": sensor_names(ss["onboard_control_sensors_health"]),
                             "voltage_battery": ss["voltage_battery"], "battery_remaining": ss["battery_remaining"],
                             "load": ss["load"], "errors_comm": ss["errors_comm"]}
    av = last.get("AUTOPILOT_VERSION")
    if av:
        sw = av["flight_sw_version"]
        out["AUTOPILOT_VERSION"] = {"capabilities": capability_names(av["capabilities"]),
                                    "flight_sw_version": f"{sw >> 24 & 255}.{sw >> 16 & 255}.{sw >> 8 & 255}"
                                                         f" type {sw & 255}",
                                    "uid": av["uid"], "vendor_id": av["vendor_id"], "product_id": av["product_id"]}
    for t, keys in (("EXTENDED_SYS_STATE", ("vtol_state", "landed_state")),
                    ("HOME_POSITION", ("latitude", "longitude", "altitude")),
                    ("GPS_RAW_INT", ("fix_type", "satellites_visible", "eph", "epv")),
                    ("BATTERY_STATUS", ("battery_remaining", "voltages", "current_battery")),
                    ("PROTOCOL_VERSION", ("version", "min_version", "max_version"))):
        if t in last:
            out[t] = {k: last[t][k] for k in keys}
    return out


def probe(mavsdk_url: str | None, mavproxy_url: str | None, workdir: Path, *, param: str, param_value: float,
          alt_m: float | None = None, mode: str | None = None, actions: bool = True, listen_s: float = 8.0,
          env: dict | None = None) -> dict:
    """Both probes at once (each on its own link of the vehicle): ``{"mavsdk": …, "mavproxy": …}``."""
    res: dict[str, Any] = {}

    def run_mavsdk():
        res["mavsdk"] = probe_mavsdk(mavsdk_url, workdir / "mavsdk", param=param, param_value=param_value,
                                     actions=actions, listen_s=listen_s, env=env)

    th = None
    if mavsdk_url:
        th = threading.Thread(target=run_mavsdk)
        th.start()
    if mavproxy_url:
        res["mavproxy"] = probe_mavproxy(mavproxy_url, workdir / "mavproxy", param=param, param_value=param_value,
                                         mode=mode, alt_m=alt_m, env=env)
    if th is not None:
        th.join()
    return res


# ---------------------------------------------------------------------------- the comparison

def _get(d: dict, *path, default=None):
    for k in path:
        if not isinstance(d, dict) or k not in d:
            return default
        d = d[k]
    return d


def _topic(r: dict, name: str) -> str:
    s = _get(r, "mavsdk", "telemetry", name) or {}
    if not s.get("n"):
        return "never" + (f" ({s['error']})" if s.get("error") else "")
    last = s.get("last")
    if isinstance(last, dict):
        last = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in list(last.items())[:6]}
    return f"{s['n']}× {json.dumps(last)}"[:160]


def _step(r: dict, *path) -> str:
    s = _get(r, "mavsdk", *path)
    if s is None:
        return "not run"
    if s.get("ok"):
        v = s.get("value")
        return "ok" + (f" {json.dumps(v)[:120]}" if v not in (None, [], {}) else "")
    return s.get("error", "failed")[:160]


def compare(px4: dict, ours: dict) -> list[tuple[str, str, str]]:
    """(probe, PX4's answer, ours) rows; the same probes, in the order of the table."""
    rows: list[tuple[str, str, str]] = []
    for t in ("position", "home", "attitude_euler", "velocity_ned", "heading", "altitude", "fixedwing_metrics",
              "flight_mode", "armed", "in_air", "landed_state", "health", "health_all_ok", "battery", "gps_info",
              "raw_gps", "rc_status", "unix_epoch_time", "vtol_state", "status_text"):
        rows.append((f"MAVSDK telemetry.{t}", _topic(px4, t), _topic(ours, t)))
    for path in (("info", "version"), ("info", "identification"), ("info", "product"),
                 ("info", "speed_factor"), ("info", "flight_information"), ("param", "get_all"), ("param", "get"),
                 ("param", "set"),
                 ("param", "get_after_set"), ("mission", "upload"), ("mission", "download"),
                 ("action", "arm"), ("action", "hold"), ("action", "goto"), ("mission", "start"),
                 ("mission", "progress"), ("mission", "pause"), ("action", "disarm")):
        rows.append((f"MAVSDK {'.'.join(path)}", _step(px4, *path), _step(ours, *path)))
    for key in ("flight_mode_after_hold", "flight_mode_after_goto", "flight_mode_after_mission_start"):
        rows.append((f"MAVSDK {key}", str(_get(px4, "mavsdk", "action", key)),
                     str(_get(ours, "mavsdk", "action", key))))
    for key in ("params_received", "params_s", "status_heartbeat", "param_read", "param_set_then_fetch",
                "modes", "mode_before",
                "mode_set", "mode_acks", "mode_after", "changealt_acks", *[f"request_{n}" for n in REQUESTS]):
        rows.append((f"MAVProxy {key}", json.dumps(_get(px4, "mavproxy", key))[:160],
                     json.dumps(_get(ours, "mavproxy", key))[:160]))
    for key in ("HEARTBEAT", "SYS_STATUS", "AUTOPILOT_VERSION", "EXTENDED_SYS_STATE", "HOME_POSITION", "GPS_RAW_INT",
                "BATTERY_STATUS", "PROTOCOL_VERSION"):
        rows.append((f"tlog {key}", json.dumps(_get(px4, "mavproxy", "tlog", key))[:300],
                     json.dumps(_get(ours, "mavproxy", "tlog", key))[:300]))
    a = _get(px4, "mavproxy", "tlog", "vehicle") or {}
    b = _get(ours, "mavproxy", "tlog", "vehicle") or {}
    def fmt(s: dict | None) -> str:
        return "—" if s is None else f"{s['n']}" + (f" @ {s['hz']} Hz" if s.get("hz") else "")

    for t in sorted(set(a) | set(b)):
        rows.append((f"tlog vehicle → GCS {t}", fmt(a.get(t)), fmt(b.get(t))))
    return rows


def table_markdown(rows: list[tuple[str, str, str]]) -> str:
    """The rows as a Markdown table (| probe | PX4 | ours |)."""
    def cell(s: str) -> str:
        return s.replace("|", "\\|").replace("\n", " ")
    lines = ["| probe | PX4 v1.14 SITL | ours |", "|---|---|---|"]
    lines += [f"| {cell(a)} | {cell(b)} | {cell(c)} |" for a, b, c in rows]
    return "\n".join(lines) + "\n"


def finite(x: Any) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


# ---------------------------------------------------------------------------- the two vehicles

#: PX4 instances the probe uses (issue 19: the ground-station helper's range; flights take 40-199).
PX4_INSTANCES = range(30, 40)
#: PX4's stock GCS link (etc/init.d-posix/px4-rc.mavlink of v1.14.0): ``mavlink start -x -u
#: PORT -r 4000000 -f`` and these ``mavlink stream -r HZ -s NAME`` lines; its API link is
#: ``mavlink start -x -u PORT -r 4000000 -f -m onboard -o REMOTE``.
PX4_GCS_STREAMS = (("POSITION_TARGET_LOCAL_NED", 50), ("LOCAL_POSITION_NED", 50), ("GLOBAL_POSITION_INT", 50),
                   ("ATTITUDE", 50), ("ATTITUDE_QUATERNION", 50), ("ATTITUDE_TARGET", 50),
                   ("SERVO_OUTPUT_RAW_0", 50), ("RC_CHANNELS", 20), ("OPTICAL_FLOW_RAD", 10))


def _free_udp_port() -> int:
    from sitl.flight.launcher import free_udp_port

    return free_udp_port()


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "scripts.cli", *args]


@contextlib.contextmanager
def our_vehicle(workdir: Path, duration_s: float = 100.0, speed: float = 0.25, env: dict | None = None,
                startup_timeout_s: float = 300.0) -> Iterator[dict]:
    """Our autopilot in flight: ``saucer-sitl fly --real-time --speed 0.25`` of the paper
    scenario with two ground-station links ``--gcs udpin:127.0.0.1:P`` (clients send to P, as
    to PX4's ports); yields the probe's endpoints once simulated time has passed 0.5 s.
    Stopped with SIGTERM.

    A quarter of real time: the ground-station link runs on the wall clock as always, and a
    scheduling stall of the loaded machine costs the law a quarter of it in simulated time (at
    1x, with a load average of 17-38 on two cores, one probe flight diverged at t = 15.7 s with
    a control age p99 of 18 ms, and its ground station went with it)."""
    workdir.mkdir(parents=True, exist_ok=True)
    p_sdk, p_mp = _free_udp_port(), _free_udp_port()
    err = workdir / "fly.err"
    with open(err, "w") as e, open(workdir / "fly.out", "w") as o:
        fly = subprocess.Popen(_cli("fly", "--real-time", "--speed", repr(speed), "--duration", repr(duration_s),
                                    "--out", str(workdir / "run"),
                                    "--gcs", f"udpin:127.0.0.1:{p_sdk}", "--gcs", f"udpin:127.0.0.1:{p_mp}"),
                               stdout=o, stderr=e, env=env, cwd=workdir)
    try:
        t0 = time.monotonic()
        while not [x for x in re.findall(r"t=\s*([0-9.]+)/", err.read_text()) if float(x) > 0.5]:
            if fly.poll() is not None or time.monotonic() - t0 > startup_timeout_s:
                raise RuntimeError(f"our flight did not start: {err.read_text()[-1500:]}")
            time.sleep(0.2)
        yield {"vehicle": "ours", "mavsdk": f"udpout:127.0.0.1:{p_sdk}", "mavproxy": f"udpout:127.0.0.1:{p_mp}",
               "param": "BS_K3", "param_value": 8.5, "mode": "LOITER", "alt_m": 360.0, "params_timeout_s": 60.0,
               "startup_s": round(time.monotonic() - t0, 1)}
    finally:
        if fly.poll() is None:
            fly.terminate()
        try:
            fly.wait(timeout=30)
        except subprocess.TimeoutExpired:
            fly.kill()
            fly.wait(timeout=10)


@contextlib.contextmanager
def px4_vehicle(workdir: Path, px4_dir: str | os.PathLike | None = None, env: dict | None = None,
                startup_timeout_s: float = 240.0) -> Iterator[dict]:
    """PX4 v1.14 SITL on our simulator, with PX4's own two ground-station links.

    Our plant is PX4's simulator (``saucer-sitl sim --px4-sitl``, real time, HIL_SENSOR +
    HIL_GPS: the plant is held in level trim flight at the scenario's start until PX4 arms);
    PX4 runs in a fresh working directory on a free instance of :data:`PX4_INSTANCES` with the
    saucer's airframe (:func:`sitl.px4.instance.prepare`, :func:`~sitl.px4.instance.start`).
    Once EKF2 reports "Ready for takeoff", PX4's stock GCS link (normal mode,
    :data:`PX4_GCS_STREAMS`) and API link (onboard mode) are started with
    ``px4-mavlink --instance N start … -o PORT`` (then ``boot_complete``, which a link started
    after rcS needs before it sends anything), sending to ports of ours instead of 14550/14540+N.
    PX4 is stopped first (``px4-shutdown``), then the simulator."""
    from sitl.flight.px4_flight import SENSOR_RATE_HZ
    from sitl.px4 import instance as px4i

    workdir.mkdir(parents=True, exist_ok=True)
    d = px4i.resolve_px4_dir(px4_dir)
    claim = None
    for n in PX4_INSTANCES:
        with contextlib.suppress(px4i.Px4Error):
            claim = px4i.claim_instance(n)
            break
    if claim is None:
        raise RuntimeError(f"no free PX4 instance in {PX4_INSTANCES}")
    n = claim.number
    sim_err = workdir / "sim.err"
    px4 = None
    try:
        wd = px4i.prepare(d, workdir / "px4")
    except BaseException:
        claim.release()
        raise
    # the simulator's command line as fly --autopilot px4 builds it (sitl/flight/px4_flight.py),
    # in real time and with time to spare: the probe, not the scenario, decides when it ends
    with open(sim_err, "w") as e, open(workdir / "sim.out", "w") as o:
        sim = subprocess.Popen(_cli("sim", "--px4-sitl", "--px4-instance", str(n), "--px4-dir", str(wd.romfs),
                                    "--px4-autostart", str(px4i.SAUCER_AIRFRAME), "--sensor-rate",
                                    repr(SENSOR_RATE_HZ), "--real-time", "--duration", "600",
                                    "--startup-timeout", "600", "--out", str(workdir / "run")),
                               stdout=o, stderr=e, env=env, cwd=workdir)
    try:
        t0 = time.monotonic()
        while "listening on tcpin" not in sim_err.read_text():
            if sim.poll() is not None or time.monotonic() - t0 > startup_timeout_s:
                raise RuntimeError(f"our simulator did not listen: {sim_err.read_text()[-1500:]}")
            time.sleep(0.1)
        px4 = px4i.start(d, wd, claim, _free_udp_port(), speed_factor=1.0)
        while "Ready for takeoff" not in px4.console_path.read_text(errors="replace"):
            if px4.proc.poll() is not None or time.monotonic() - t0 > startup_timeout_s:
                raise RuntimeError(f"PX4 not ready: {px4.console_path.read_text(errors='replace')[-1500:]}")
            time.sleep(0.2)
        l_gcs, r_gcs, l_api, r_api = (_free_udp_port() for _ in range(4))
        client = wd.bindir / "px4-mavlink"

        def mavlink(*args: str) -> None:
            r = subprocess.run([str(client), "--instance", str(n), *args], capture_output=True, text=True,
                               timeout=20, cwd=workdir / "px4")
            if r.returncode != 0:
                raise RuntimeError(f"px4-mavlink {' '.join(args)}: exit {r.returncode} {r.stdout[-300:]}")

        mavlink("start", "-x", "-u", str(l_gcs), "-o", str(r_gcs), "-r", "4000000", "-f")
        for name, hz in PX4_GCS_STREAMS:
            mavlink("stream", "-r", str(hz), "-s", name, "-u", str(l_gcs))
        mavlink("start", "-x", "-u", str(l_api), "-o", str(r_api), "-r", "4000000", "-f", "-m", "onboard")
        mavlink("boot_complete")
        yield {"vehicle": "px4", "instance": n, "mavsdk": f"udpin:127.0.0.1:{r_api}",
               "mavproxy": f"udpin:127.0.0.1:{r_gcs}", "param": "FW_AIRSPD_TRIM", "param_value": 22.0,
               "params_timeout_s": 20.0, "mode": "LOITER", "alt_m": 360.0, "startup_s": round(time.monotonic() - t0, 1)}
    finally:
        try:
            if px4 is not None:
                px4.stop()                     # PX4 first: it spins if its simulator goes first
            else:
                claim.release()
        finally:
            if sim.poll() is None:
                sim.terminate()
            try:
                sim.wait(timeout=30)
            except subprocess.TimeoutExpired:
                sim.kill()
                sim.wait(timeout=10)


def probe_vehicle(v: dict, workdir: Path, env: dict | None = None) -> dict:
    """:func:`probe` with the endpoints and choices a vehicle context yields (PX4's 1000-odd
    parameters are not waited for: 20 s, then the probe goes on and fetches its one)."""
    res: dict[str, Any] = {"vehicle": {k: v[k] for k in v if k not in ("mavsdk", "mavproxy")}}

    def run_mavsdk():
        res["mavsdk"] = probe_mavsdk(v["mavsdk"], workdir / "mavsdk", param=v["param"], param_value=v["param_value"],
                                     env=env)

    th = threading.Thread(target=run_mavsdk)
    th.start()
    try:
        res["mavproxy"] = probe_mavproxy(v["mavproxy"], workdir / "mavproxy", param=v["param"],
                                         param_value=v["param_value"], mode=v["mode"], alt_m=v["alt_m"], env=env,
                                         params_timeout_s=v["params_timeout_s"])
    finally:
        th.join()
    return res
