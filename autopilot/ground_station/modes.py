"""Flight modes as PX4 encodes them, so that MAVSDK (and any client that decodes PX4's custom
mode for a non-ArduPilot vehicle) shows and sets them: HEARTBEAT ``custom_mode`` and
MAV_CMD_DO_SET_MODE.

PX4's encoding (``src/modules/commander/px4_custom_mode.h``, union ``px4_custom_mode``):
``custom_mode = reserved (bits 0-15) | main_mode << 16 | sub_mode << 24``. We keep our
:class:`autopilot.controller.ControllerKind` in the reserved low 16 bits (as before: 0 ESO,
1 ACFB, 2 PID), and add the main/sub mode once the controller flies (before the first state
there is no mode: ``custom_mode`` = the kind alone):

* ``POSCTL`` (main 3): the scenario's altitude schedule along the straight track (PX4's
  fixed-wing Position mode with centred sticks holds altitude and course: what we fly);
* ``AUTO.LOITER`` ("Hold", main 4 sub 3): a ground-station altitude target is flown (goto /
  DO_REPOSITION, DO_CHANGE_ALTITUDE, SET_POSITION_TARGET, guided MISSION_ITEM, a hold, a
  mission paused or finished), as PX4 reports after DO_REPOSITION (``navigator_main.cpp``:
  a reposition switches to AUTO_LOITER) and at the end of a mission (``mission.cpp``: loiter);
* ``AUTO.MISSION`` (main 4 sub 4): the uploaded mission flies.

MAV_CMD_DO_SET_MODE (param1 base mode, param2 custom main mode, param3 custom sub mode, the
way MAVSDK sends PX4 modes, ``system_impl.cpp: make_command_flight_mode``):

* main 4 sub 3 (Hold, MAVSDK ``action.hold`` / ``mission.pause_mission``): hold the current
  altitude estimate ĥ (an altitude target; a mission in flight is paused);
* main 4 sub 4 (Mission, MAVSDK ``mission.start_mission``): start or resume the mission at its
  current item;
* main 3 sub 0 (Position): accepted while it is the mode already; the scenario's schedule
  is not resumed once a ground station took over (DENIED with a reason);
* param2 0, 1, 2 with sub 0: as before, the controller kind (CTRL_KIND, not in flight) —
  this is why PX4's MANUAL (1) and ALTCTL (2) cannot be selected;
* anything else: DENIED with a STATUSTEXT naming the mode.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mav

from autopilot import signals as sig
from autopilot.ground_station import missions, params, targets
from autopilot.ground_station.targets import NavMode


def custom_mode(gcs) -> int:
    """HEARTBEAT custom_mode: the controller kind in bits 0-15, PX4's main / sub mode above
    once the controller flies."""
    snap = gcs.last_snap
    kind = snap.kind if snap is not None else gcs.params.kind_value
    if not gcs.flying:
        return kind
    mode = NavMode.MISSION if gcs.mission_active else gcs.nav_mode
    main, sub = mode.value
    return kind | main << 16 | sub << 24


def set_mode(gcs, p: list, snap) -> int:
    """MAV_CMD_DO_SET_MODE with params ``p`` (0-based); the MAV_RESULT."""
    main, sub = int(p[1]), int(p[2]) if p[2] is not None else 0
    if main in (0, 1, 2) and sub == 0:
        return params.set_mode(gcs, main)
    if (main, sub) == NavMode.HOLD.value:
        return hold(gcs, snap)
    if (main, sub) == NavMode.MISSION.value:
        return missions.start(gcs, gcs.mission_seq)
    if (main, sub) == NavMode.SCHEDULE.value:
        if gcs.flying and gcs.nav_mode is NavMode.SCHEDULE and not gcs.mission_active:
            return mav.MAV_RESULT_ACCEPTED
        gcs.text(mav.MAV_SEVERITY_WARNING, "mode POSCTL: the scenario's altitude schedule is not resumed once a "
                                           "ground station set a target (use a target or hold)")
        return mav.MAV_RESULT_DENIED
    gcs.text(mav.MAV_SEVERITY_WARNING, f"mode main {main} sub {sub} not supported (PX4 modes: Hold 4/3, "
                                       "Mission 4/4, Position 3/0)")
    return mav.MAV_RESULT_DENIED


def hold(gcs, snap) -> int:
    """Hold the current altitude estimate ĥ (an altitude target named "hold"); the MAV_RESULT."""
    if snap is None or snap.out is None or not math.isfinite(snap.out[sig.H_EST]):
        gcs.text(mav.MAV_SEVERITY_WARNING, "hold: no altitude estimate yet")
        return mav.MAV_RESULT_TEMPORARILY_REJECTED
    h = snap.out[sig.H_EST]
    if gcs.mission_active:
        gcs.mission_active = False
        gcs.text(mav.MAV_SEVERITY_INFO, "mission paused (hold)")
        gcs.broadcast(missions.mission_current(gcs))
    ok = targets.target(gcs, round(h, 2), "hold")
    return mav.MAV_RESULT_ACCEPTED if ok else mav.MAV_RESULT_DENIED
