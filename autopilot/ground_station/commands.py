"""COMMAND_LONG / COMMAND_INT: every command is answered with COMMAND_ACK to its sender
(UNSUPPORTED for unknown ones); ids, frames and indices that are NaN, ±inf or not whole are DENIED."""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mav

from autopilot.ground_station import failures, missions, modes, params, streams
from autopilot.ground_station.events import Rx
from autopilot.ground_station.targets import target_in_frame

#: COMMAND_LONG/INT params (0-based) that are integers: ids, frames, indices, actions.
INT_PARAMS: dict[int, tuple[int, ...]] = {
    mav.MAV_CMD_REQUEST_MESSAGE: (0,), mav.MAV_CMD_SET_MESSAGE_INTERVAL: (0,),
    mav.MAV_CMD_GET_MESSAGE_INTERVAL: (0,), mav.MAV_CMD_DO_CHANGE_ALTITUDE: (1,),
    mav.MAV_CMD_DO_SET_MODE: (1, 2), mav.MAV_CMD_PREFLIGHT_STORAGE: (0,), mav.MAV_CMD_DO_SET_MISSION_CURRENT: (0,),
    mav.MAV_CMD_INJECT_FAILURE: (0, 1, 2)}


def whole(v: float) -> float | None:
    """``v`` if it is a whole number a MAVLink id or index can be (|v| < 2**31), else None."""
    return v if math.isfinite(v) and v == int(v) and abs(v) < 2**31 else None


def on_command_long(rx: Rx, m):
    p = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
    command(rx, m.command, p, None)


def on_command_int(rx: Rx, m):
    p = (m.param1, m.param2, m.param3, m.param4, m.x, m.y, m.z)
    command(rx, m.command, p, m.frame)


def command(rx: Rx, cmd: int, p: tuple, frame: int | None) -> None:
    """Execute ``cmd`` with params ``p`` (``frame`` of a COMMAND_INT, else None); ACK, then what it asked for."""
    gcs, link_id, snap, src = rx.gcs, rx.link_id, rx.snap, rx.src
    gcs.stats[f"command_{cmd}"] += 1
    after = []
    result = mav.MAV_RESULT_UNSUPPORTED
    p = [whole(v) if k in INT_PARAMS.get(cmd, ()) else v for k, v in enumerate(p)]
    if any(p[k] is None for k in INT_PARAMS.get(cmd, ())):
        result = mav.MAV_RESULT_DENIED      # an id, frame or index that is NaN, ±inf or not whole
    elif cmd == mav.MAV_CMD_REQUEST_MESSAGE or cmd == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
        msgid = int(p[0]) if cmd == mav.MAV_CMD_REQUEST_MESSAGE else mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION
        msgs = streams.requested(gcs, msgid, snap)
        result = mav.MAV_RESULT_UNSUPPORTED if msgs is None else \
            (mav.MAV_RESULT_ACCEPTED if msgs else mav.MAV_RESULT_TEMPORARILY_REJECTED)
        after = msgs or []
    elif cmd == mav.MAV_CMD_GET_HOME_POSITION:
        result, after = mav.MAV_RESULT_ACCEPTED, [streams.home(gcs)]
    elif cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
        result = streams.set_interval(gcs, link_id, int(p[0]), p[1])
    elif cmd == mav.MAV_CMD_GET_MESSAGE_INTERVAL:
        msgid = int(p[0])
        iv = gcs.links[link_id].interval_s.get(msgid)
        if iv is None:
            result = mav.MAV_RESULT_UNSUPPORTED
        else:
            result = mav.MAV_RESULT_ACCEPTED
            after = [mav.MAVLink_message_interval_message(msgid, int(round(iv * 1e6)) if iv > 0 else -1)]
    elif cmd == mav.MAV_CMD_DO_CHANGE_ALTITUDE:
        result = target_in_frame(gcs, p[0], int(p[1]), "DO_CHANGE_ALTITUDE")
    elif cmd == mav.MAV_CMD_DO_REPOSITION:
        alt = p[6]
        if alt is None or not math.isfinite(alt):
            result = mav.MAV_RESULT_ACCEPTED       # no altitude part: nothing to change
        else:
            result = target_in_frame(gcs, alt, frame if frame is not None else mav.MAV_FRAME_GLOBAL, "DO_REPOSITION")
    elif cmd == mav.MAV_CMD_DO_SET_MODE:
        result = modes.set_mode(gcs, p, snap)
    elif cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
        if p[0] >= 0.5 or not gcs.flying:
            result = mav.MAV_RESULT_ACCEPTED
        else:
            gcs.text(mav.MAV_SEVERITY_WARNING, "disarm refused: HIL flight in progress")
            result = mav.MAV_RESULT_DENIED
    elif cmd == mav.MAV_CMD_PREFLIGHT_STORAGE:
        result = params.storage(gcs, int(p[0]))
    elif cmd == mav.MAV_CMD_MISSION_START:
        result = missions.start(gcs, int(p[0]) if math.isfinite(p[0]) and 0 < p[0] < 2**31 else 0)
    elif cmd == mav.MAV_CMD_DO_SET_MISSION_CURRENT:
        result = missions.set_current(gcs, int(p[0]))
    elif cmd == mav.MAV_CMD_INJECT_FAILURE:
        result = failures.inject(gcs, p, snap)
    if result != mav.MAV_RESULT_ACCEPTED:
        gcs.stats["command_refused"] += 1
    rx.reply(mav.MAVLink_command_ack_message(cmd, result, 0, 0, src[0], src[1]))
    for msg in after:
        rx.reply(msg)
