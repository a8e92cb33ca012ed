"""The MAVSDK ground-station probe (:mod:`sitl.flight.gcs_probe`): a MAVSDK 4.x client in a child process
of its own, with a timeout per step, against a vehicle on UDP."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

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
                # on a busy machine the command's ack can miss MAVSDK's own retries (ActionError
                # TIMEOUT, seen against PX4 at load 11): a ground station sends it again, so do we
                for attempt in range(3):
                    target = (lat, lon, alt + OPT.get("climb_m", 10.0), float("nan"))
                    r = await step(ac, "goto", act.goto_location(*target))
                    if r["ok"] or "TIMEOUT" not in str(r.get("error")):
                        break
                    ac["goto"]["attempt"] = attempt + 1
                await asyncio.sleep(1.5)
                ac["flight_mode_after_goto"] = store["flight_mode"].get("last")
            if ms.get("upload", {}).get("ok"):
                # PX4 denies Mission mode until the navigator has checked the new mission (its
                # feasibility check runs after the upload's ack): a ground station retries, so do we
                for attempt in range(3):
                    if (await step(ms, "start", mis.start_mission()))["ok"]:
                        break
                    ms["start"]["attempt"] = attempt + 1
                    await asyncio.sleep(2.0)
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
