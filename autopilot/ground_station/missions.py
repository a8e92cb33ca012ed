"""The mission protocol: an altitude profile of NAV_WAYPOINT items flown in order after
MAV_CMD_MISSION_START (acceptance radius param2, default ``GcsConfig.accept_radius_m``; hold
param1 [s of sim time]); fence and rally lists are empty (uploads refused) so clients do not
time out. MISSION_ITEM(_INT) with current = 2 (guided) or 3 (MAVProxy's ``changealt``) is an
altitude target."""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mav

from autopilot import signals as sig
from autopilot.ground_station.events import Rx
from autopilot.ground_station.targets import NavMode, target, target_in_frame
from autopilot.ground_station.wire import clamp_i32

# MISSION_STATE (not in pymavlink's common yet)
MISSION_STATE_NO_MISSION, MISSION_STATE_NOT_STARTED, MISSION_STATE_ACTIVE, MISSION_STATE_COMPLETE = 1, 2, 3, 5


@dataclass
class Item:
    seq: int
    frame: int
    command: int
    params: tuple        # param1..param4
    x: int
    y: int
    z: float
    alt_m: float         # absolute target altitude [m AMSL]


def mission_ack(rx: Rx, result: int, mission_type: int = mav.MAV_MISSION_TYPE_MISSION) -> None:
    rx.reply(mav.MAVLink_mission_ack_message(rx.src[0], rx.src[1], result, mission_type))


def mission_current(gcs):
    """MISSION_CURRENT (a stream, and sent whenever the current item changes)."""
    n = len(gcs.mission)
    state = (MISSION_STATE_NO_MISSION if n == 0 else MISSION_STATE_ACTIVE if gcs.mission_active
             else MISSION_STATE_NOT_STARTED)
    return mav.MAVLink_mission_current_message(gcs.mission_seq if n else 0, n, state, 0)


def on_mission_request_list(rx: Rx, m):
    n = len(rx.gcs.mission) if m.mission_type == mav.MAV_MISSION_TYPE_MISSION else 0
    rx.reply(mav.MAVLink_mission_count_message(rx.src[0], rx.src[1], n, m.mission_type))


def item_message(gcs, it: Item, src, as_int: bool):
    current = 1 if (gcs.mission_active and it.seq == gcs.mission_seq) else 0
    if as_int:
        return mav.MAVLink_mission_item_int_message(src[0], src[1], it.seq, it.frame, it.command, current, 1,
                                                    *it.params, it.x, it.y, it.z, mav.MAV_MISSION_TYPE_MISSION)
    return mav.MAVLink_mission_item_message(src[0], src[1], it.seq, it.frame, it.command, current, 1,
                                            *it.params, it.x * 1e-7, it.y * 1e-7, it.z,
                                            mav.MAV_MISSION_TYPE_MISSION)


def on_mission_request_int(rx: Rx, m, as_int=True):
    if rx.link.upload is not None:
        return
    if m.mission_type != mav.MAV_MISSION_TYPE_MISSION or not 0 <= m.seq < len(rx.gcs.mission):
        mission_ack(rx, mav.MAV_MISSION_INVALID_SEQUENCE, m.mission_type)
        return
    rx.reply(item_message(rx.gcs, rx.gcs.mission[m.seq], rx.src, as_int))


def on_mission_request(rx: Rx, m):
    on_mission_request_int(rx, m, as_int=False)


def on_mission_count(rx: Rx, m):
    if m.mission_type != mav.MAV_MISSION_TYPE_MISSION:
        mission_ack(rx, mav.MAV_MISSION_ACCEPTED if m.count == 0
                    else mav.MAV_MISSION_UNSUPPORTED, m.mission_type)
        return
    if m.count == 0:
        clear(rx.gcs)
        mission_ack(rx, mav.MAV_MISSION_ACCEPTED)
        return
    rx.link.upload = {"count": m.count, "items": [], "src": rx.src}
    rx.reply(mav.MAVLink_mission_request_int_message(rx.src[0], rx.src[1], 0))


def on_mission_item_int(rx: Rx, m, scale=1):
    current = m.current
    if current in (2, 3):   # guided target (ArduPilot) / change altitude (MAVProxy changealt)
        ok = m.command == mav.MAV_CMD_NAV_WAYPOINT and \
            target_in_frame(rx.gcs, m.z, m.frame, "guided MISSION_ITEM") == mav.MAV_RESULT_ACCEPTED
        mission_ack(rx, mav.MAV_MISSION_ACCEPTED if ok else mav.MAV_MISSION_DENIED)
        return
    up = rx.link.upload
    if up is None or m.mission_type != mav.MAV_MISSION_TYPE_MISSION:
        return
    if m.seq != len(up["items"]):
        rx.reply(mav.MAVLink_mission_request_int_message(rx.src[0], rx.src[1], len(up["items"])))
        return
    if m.command != mav.MAV_CMD_NAV_WAYPOINT:
        rx.link.upload = None
        rx.gcs.text(mav.MAV_SEVERITY_WARNING, f"mission item {m.seq}: only NAV_WAYPOINT (altitude) supported")
        mission_ack(rx, mav.MAV_MISSION_UNSUPPORTED)
        return
    if m.frame in (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT):
        alt = m.z
    elif m.frame in (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
        alt = m.z + rx.gcs.config.home_alt_m
    else:
        rx.link.upload = None
        mission_ack(rx, mav.MAV_MISSION_UNSUPPORTED_FRAME)
        return
    if not (math.isfinite(alt) and rx.gcs.config.alt_min_m <= alt <= rx.gcs.config.alt_max_m):
        rx.link.upload = None
        rx.gcs.text(mav.MAV_SEVERITY_WARNING, f"mission item {m.seq}: altitude {alt:g} m outside limits")
        mission_ack(rx, mav.MAV_MISSION_INVALID_PARAM7)
        return
    x, y = (m.x, m.y) if scale == 1 else (clamp_i32(m.x * 1e7), clamp_i32(m.y * 1e7))
    up["items"].append(Item(m.seq, m.frame, m.command, (m.param1, m.param2, m.param3, m.param4), x, y, m.z, alt))
    if len(up["items"]) < up["count"]:
        rx.reply(mav.MAVLink_mission_request_int_message(rx.src[0], rx.src[1], len(up["items"])))
        return
    rx.gcs.mission = up["items"]
    rx.link.upload = None
    rx.gcs.mission_seq = 0
    rx.gcs.mission_active = False
    mission_ack(rx, mav.MAV_MISSION_ACCEPTED)
    rx.gcs.text(mav.MAV_SEVERITY_INFO, f"mission of {len(rx.gcs.mission)} altitude waypoints stored")


def on_mission_item(rx: Rx, m):
    on_mission_item_int(rx, m, scale=1e7)


def on_mission_clear_all(rx: Rx, m):
    if m.mission_type == mav.MAV_MISSION_TYPE_MISSION:
        clear(rx.gcs)
    mission_ack(rx, mav.MAV_MISSION_ACCEPTED, m.mission_type)


def on_mission_set_current(rx: Rx, m):
    set_current(rx.gcs, m.seq)


def clear(gcs) -> None:
    gcs.mission, gcs.mission_seq, gcs.mission_active = [], 0, False


def set_current(gcs, seq: int) -> int:
    """MISSION_SET_CURRENT / MAV_CMD_DO_SET_MISSION_CURRENT; the MAV_RESULT."""
    if not 0 <= seq < len(gcs.mission):
        return mav.MAV_RESULT_DENIED
    gcs.mission_seq = seq
    gcs.reach_since = None
    if gcs.mission_active:
        target(gcs, gcs.mission[seq].alt_m, f"mission item {seq}", from_mission=True)
    gcs.broadcast(mission_current(gcs))
    return mav.MAV_RESULT_ACCEPTED


def start(gcs, first: int) -> int:
    """MAV_CMD_MISSION_START at item ``first``; the MAV_RESULT."""
    if not 0 <= first < len(gcs.mission):
        gcs.text(mav.MAV_SEVERITY_WARNING, "mission start: no mission (or bad first item)")
        return mav.MAV_RESULT_DENIED
    gcs.mission_active = True
    gcs.mission_seq = first
    gcs.reach_since = None
    gcs.text(mav.MAV_SEVERITY_INFO, f"mission started at item {first}")
    target(gcs, gcs.mission[first].alt_m, f"mission item {first}", from_mission=True)
    gcs.broadcast(mission_current(gcs))
    return mav.MAV_RESULT_ACCEPTED


def progress(gcs, snap) -> None:
    """Advance the mission in flight: an item is reached once ĥ is within its acceptance
    radius for its hold time (sim time); then the next item is targeted."""
    it = gcs.mission[gcs.mission_seq]
    radius = it.params[1] if it.params[1] > 0 else gcs.config.accept_radius_m
    if abs(snap.out[sig.H_EST] - it.alt_m) > radius:
        gcs.reach_since = None
        return
    if gcs.reach_since is None:
        gcs.reach_since = snap.time_usec
    if snap.time_usec - gcs.reach_since < max(it.params[0], 0.0) * 1e6:
        return
    gcs.broadcast(mav.MAVLink_mission_item_reached_message(it.seq))
    gcs.reach_since = None
    if gcs.mission_seq + 1 < len(gcs.mission):
        gcs.mission_seq += 1
        target(gcs, gcs.mission[gcs.mission_seq].alt_m, f"mission item {gcs.mission_seq}", from_mission=True)
    else:
        gcs.mission_active = False
        gcs.nav_mode = NavMode.HOLD      # PX4 loiters at the last item (navigator/mission.cpp)
        gcs.text(mav.MAV_SEVERITY_INFO, f"mission complete at t={snap.time_usec * 1e-6:.1f} s")
    gcs.broadcast(mission_current(gcs))
