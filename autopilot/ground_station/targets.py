"""Altitude targets (guided): the input of the reference filter, checked against [alt_min, alt_max].

From MAV_CMD_DO_CHANGE_ALTITUDE, MAV_CMD_DO_REPOSITION (altitude part), SET_POSITION_TARGET_GLOBAL_INT,
guided MISSION_ITEMs (:mod:`.missions`) and the mission itself."""

from __future__ import annotations

import math
from enum import Enum

from pymavlink.dialects.v20 import common as mav

from autopilot.ground_station.events import AltitudeTarget, Rx

# PX4's custom modes (``src/modules/commander/px4_custom_mode.h``: PX4_CUSTOM_MAIN_MODE_*,
# PX4_CUSTOM_SUB_MODE_AUTO_*), reported and set by :mod:`.modes`
MAIN_POSCTL, MAIN_AUTO = 3, 4
SUB_AUTO_LOITER, SUB_AUTO_MISSION = 3, 4


class NavMode(Enum):
    """What the altitude command follows, as (PX4 main mode, sub mode)."""

    SCHEDULE = (MAIN_POSCTL, 0)              # the scenario's schedule: POSCTL
    HOLD = (MAIN_AUTO, SUB_AUTO_LOITER)      # a ground-station target: AUTO.LOITER ("Hold")
    MISSION = (MAIN_AUTO, SUB_AUTO_MISSION)  # the mission: AUTO.MISSION


def target_in_frame(gcs, alt: float, frame: int, source: str) -> int:
    """Target ``alt`` given in ``frame`` (global, or relative to home); the MAV_RESULT."""
    if frame in (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT):
        absolute = alt
    elif frame in (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
        absolute = alt + gcs.config.home_alt_m
    else:
        gcs.text(mav.MAV_SEVERITY_WARNING, f"{source}: altitude frame {frame} not supported")
        return mav.MAV_RESULT_DENIED
    return mav.MAV_RESULT_ACCEPTED if target(gcs, absolute, source) else mav.MAV_RESULT_DENIED


def target(gcs, alt_m: float, source: str, from_mission: bool = False) -> bool:
    """Command ``alt_m`` [m AMSL] (an AltitudeTarget event if it changed); a guided target
    pauses a mission in flight. False if outside the limits."""
    c = gcs.config
    if not (math.isfinite(alt_m) and c.alt_min_m <= alt_m <= c.alt_max_m):
        gcs.text(mav.MAV_SEVERITY_WARNING, f"{source}: {alt_m:g} m outside [{c.alt_min_m:g}, {c.alt_max_m:g}]")
        gcs.stats["target_rejected"] += 1
        return False
    if not from_mission:
        gcs.nav_mode = NavMode.HOLD
    if gcs.mission_active and not from_mission:
        gcs.mission_active = False
        gcs.text(mav.MAV_SEVERITY_INFO, "mission paused by a guided altitude target")
    if alt_m != gcs.target_alt_m:
        gcs.target_alt_m = alt_m
        gcs.events.append(AltitudeTarget(alt_m, source))
        gcs.stats["targets"] += 1
        gcs.text(mav.MAV_SEVERITY_INFO, f"altitude target {alt_m:.1f} m ({source})")
    return True


def on_set_position_target_global_int(rx: Rx, m):
    if m.type_mask & mav.POSITION_TARGET_TYPEMASK_Z_IGNORE:
        return
    target_in_frame(rx.gcs, m.alt, m.coordinate_frame, "SET_POSITION_TARGET")
