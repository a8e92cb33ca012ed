"""The ground-station comparison table (``docs/ground-stations-vs-px4.md``): two probe results
(:mod:`sitl.flight.gcs_probe`), PX4's and ours, side by side."""

from __future__ import annotations

import json
import math
from typing import Any

from sitl.flight.gcs_mavproxy import REQUESTS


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
