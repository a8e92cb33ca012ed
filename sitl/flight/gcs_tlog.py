"""A MAVProxy telemetry log read both ways (:mod:`sitl.flight.gcs_probe`): per direction the message
types, counts and rates, and the fields a ground station keys on."""

from __future__ import annotations

from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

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
