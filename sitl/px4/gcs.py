"""The ground station a PX4 flight needs, sans-IO: heartbeats, alignment, arming, the mode, the
altitude command schedule.

:class:`GroundStation` takes each MAVLink message PX4 sends (pymavlink message objects) and
returns the messages to send back; it reads no clock but PX4's own (``time_boot_ms`` of the
messages that carry it), so in lockstep it paces itself on simulated time whatever the real-time
factor: a heartbeat every :data:`HEARTBEAT_S`, centred MANUAL_CONTROL every
:data:`MANUAL_S`, a command re-sent every :data:`RETRY_S` until PX4 acknowledges it.

The sequence (each step recorded in :attr:`GroundStation.events` with PX4's time):

1. ``heartbeat``: PX4's first HEARTBEAT.
2. ``aligned``: ESTIMATOR_STATUS reports attitude and vertical velocity (EKF2's tilt
   alignment); ``position_valid``: it reports absolute horizontal and vertical position and a
   GLOBAL_POSITION_INT has come (EKF2 has a global origin).
3. ``mode``: Position mode (``custom_mode`` main mode POSCTL) with centred MANUAL_CONTROL, then
   ``armed`` (MAV_CMD_COMPONENT_ARM_DISARM). PX4's fixed-wing Position mode holds the altitude
   it is armed at and a straight course with centred sticks
   (``src/modules/fw_pos_control/FixedwingPositionControl.cpp: control_manual_position``: the
   altitude setpoint is frozen while the pitch stick is centred, the heading is locked while
   the roll stick is centred), which the hand check confirmed. Arming in Hold would not: the
   loiter setpoint stays idle when Hold was entered disarmed
   (``src/modules/navigator/loiter.cpp: Loiter::set_loiter_position``) and DO_REPOSITION is
   ignored until armed (``src/modules/navigator/navigator_main.cpp``, the
   ``VEHICLE_CMD_DO_REPOSITION && ARMING_STATE_ARMED`` branch).
4. ``command``: each entry of the scenario's altitude schedule at its time on the scenario
   clock (which starts when PX4 arms: the simulator holds the plant in trim until PX4's first
   armed controls) as MAV_CMD_DO_REPOSITION (COMMAND_INT, MAV_FRAME_GLOBAL, altitude AMSL) with
   the change-mode flag, to a point :data:`AHEAD_M` ahead on the straight track: PX4 switches to
   Hold (``Commander.cpp``, ``VEHICLE_CMD_DO_REPOSITION``: ``AUTO_LOITER``), the navigator sets a
   loiter setpoint at that point and altitude, and the fixed-wing position controller flies a
   straight course toward it (NPFG far from the circle) while TECS tracks the altitude: a real
   setpoint (unlike arming in Hold), a straight course (the plant has no lateral dynamics),
   and a command PX4 acknowledges (unlike stick inputs in Position mode, which command a climb
   rate, not an altitude).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mav

#: Pacing on PX4's clock [s].
HEARTBEAT_S = 0.5
MANUAL_S = 0.05
RETRY_S = 1.0
#: Reposition target distance ahead on the track [m]: far beyond any flight (100 s at 22 m/s is
#: 2.2 km), so the loiter circle is never reached and the course stays straight.
AHEAD_M = 50_000.0
EARTH_RADIUS_M = 6_371_000.0

#: PX4's custom_mode main modes (``src/modules/commander/px4_custom_mode.h``).
PX4_MAIN_MODE_ALTCTL = 2
PX4_MAIN_MODE_POSCTL = 3
PX4_MAIN_MODE_AUTO = 4
PX4_AUTO_SUB_LOITER = 3
#: ESTIMATOR_STATUS flags used (MAVLink ESTIMATOR_STATUS_FLAGS).
_ALIGNED = mav.ESTIMATOR_ATTITUDE | mav.ESTIMATOR_VELOCITY_VERT
_POSITION = mav.ESTIMATOR_POS_HORIZ_ABS | mav.ESTIMATOR_POS_VERT_ABS

GCS_SYSID = 255
GCS_COMPID = mav.MAV_COMP_ID_MISSIONPLANNER


def px4_mode_name(custom_mode: int) -> str:
    """PX4's mode name for a HEARTBEAT ``custom_mode`` (``px4_custom_mode.h``)."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    names = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED", 8: "RATTITUDE"}
    if main == PX4_MAIN_MODE_AUTO:
        autos = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND", 8: "FOLLOW_TARGET",
                 9: "PRECLAND"}
        return "AUTO." + autos.get(sub, str(sub))
    return names.get(main, f"MAIN{main}")


def ahead(lat_deg: float, lon_deg: float, heading_rad: float, dist_m: float) -> tuple[float, float]:
    """The point ``dist_m`` from (lat, lon) along the initial bearing ``heading_rad``
    (great circle, spherical Earth) [deg]."""
    lat1, lon1, d = math.radians(lat_deg), math.radians(lon_deg), dist_m / EARTH_RADIUS_M
    lat2 = math.asin(math.sin(lat1) * math.cos(d) + math.cos(lat1) * math.sin(d) * math.cos(heading_rad))
    lon2 = lon1 + math.atan2(math.sin(heading_rad) * math.sin(d) * math.cos(lat1),
                             math.cos(d) - math.sin(lat1) * math.sin(lat2))
    return math.degrees(lat2), math.degrees(lon2)


@dataclass
class GroundStation:
    """Sans-IO ground station (module docstring).

    ``schedule``: (t_s, altitude_m AMSL) on the scenario clock; ``heading_rad``: the track's
    heading (0 = north). ``target_system``: PX4's MAV_SYS_ID (instance + 1).
    """

    schedule: tuple[tuple[float, float], ...]
    heading_rad: float
    target_system: int
    events: list[dict] = field(default_factory=list)
    statustext: list[tuple[float, str]] = field(default_factory=list)
    phase: str = "wait_heartbeat"
    px4_time_s: float = -1.0
    armed: bool = False
    mode: str = ""
    armed_time_s: float | None = None
    _next_hb: float = 0.0
    _next_manual: float = 0.0
    _next_retry: float = 0.0
    _sent: int = 0           # schedule entries acknowledged
    _est_flags: int = 0
    _have_gpos: bool = False
    _lat_lon: tuple[float, float] = (math.nan, math.nan)

    def _event(self, name: str, **detail) -> None:
        self.events.append({"event": name, "px4_time_s": self.px4_time_s,
                            "scenario_time_s": (None if self.armed_time_s is None
                                                else self.px4_time_s - self.armed_time_s), **detail})

    # --- messages out -----------------------------------------------------------------------
    def _heartbeat(self):
        return mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)

    def _manual(self):
        # x pitch, y roll, r yaw centred; z throttle mid (PX4: 500 is centred for "z" in [0, 1000])
        return mav.MAVLink_manual_control_message(self.target_system, 0, 0, 500, 0, 0)

    def _set_mode_posctl(self):
        return mav.MAVLink_command_long_message(
            self.target_system, 1, mav.MAV_CMD_DO_SET_MODE, 0, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            PX4_MAIN_MODE_POSCTL, 0, 0, 0, 0, 0)

    def _arm(self):
        return mav.MAVLink_command_long_message(self.target_system, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                1, 0, 0, 0, 0, 0, 0)

    def _reposition(self, alt_m: float):
        lat, lon = ahead(*self._lat_lon, self.heading_rad, AHEAD_M)
        return mav.MAVLink_command_int_message(
            self.target_system, 1, mav.MAV_FRAME_GLOBAL, mav.MAV_CMD_DO_REPOSITION, 0, 0,
            -1, mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0, math.nan,
            int(round(lat * 1e7)), int(round(lon * 1e7)), float(alt_m))

    # --- messages in ------------------------------------------------------------------------
    def receive(self, msg) -> list:
        """Take one message from PX4; return the messages to send (pymavlink objects)."""
        t = msg.get_type()
        if msg.get_srcSystem() != self.target_system:
            return []
        tb = getattr(msg, "time_boot_ms", None)
        if tb is not None and t != "HEARTBEAT":
            self.px4_time_s = max(self.px4_time_s, tb * 1e-3)
        out = []
        if t == "HEARTBEAT" and msg.get_srcComponent() == 1:
            armed = bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
            mode = px4_mode_name(msg.custom_mode)
            if self.phase == "wait_heartbeat":
                self._event("heartbeat", autopilot=msg.autopilot, type=msg.type)
                self.phase = "wait_aligned"
            if mode != self.mode:
                self.mode = mode
                self._event("mode", mode=mode)
            if armed and not self.armed:
                self._armed_now()
            elif not armed and self.armed:
                self.armed = False
                self._event("disarmed")
        elif t == "ESTIMATOR_STATUS":
            new = msg.flags & ~self._est_flags
            self._est_flags = msg.flags
            if new & _ALIGNED and (msg.flags & _ALIGNED) == _ALIGNED and not self._has("aligned"):
                self._event("aligned", flags=msg.flags)
        elif t == "GLOBAL_POSITION_INT":
            self._lat_lon = (msg.lat * 1e-7, msg.lon * 1e-7)
            self._have_gpos = True
        elif t == "STATUSTEXT":
            self.statustext.append((self.px4_time_s, msg.text))
        elif t == "COMMAND_ACK":
            self._event("ack", command=msg.command, result=msg.result)
            if (msg.command == mav.MAV_CMD_COMPONENT_ARM_DISARM and msg.result == mav.MAV_RESULT_ACCEPTED
                    and not self.armed):
                self._armed_now()
            if (msg.command == mav.MAV_CMD_DO_REPOSITION and msg.result == mav.MAV_RESULT_ACCEPTED
                    and self.phase == "flying" and self._sent < len(self.schedule)):
                self._sent += 1
                self._next_retry = self.px4_time_s
        if self.phase == "wait_heartbeat" or self.px4_time_s < 0:
            return out
        now = self.px4_time_s
        if now >= self._next_hb:
            out.append(self._heartbeat())
            self._next_hb = now + HEARTBEAT_S
        if now >= self._next_manual:
            out.append(self._manual())
            self._next_manual = now + MANUAL_S
        if self.phase == "wait_aligned":
            if (self._est_flags & _POSITION) == _POSITION and self._have_gpos and self._has("aligned"):
                self._event("position_valid", lat=self._lat_lon[0], lon=self._lat_lon[1])
                self.phase = "arming"
                self._next_retry = now
        if now >= self._next_retry:
            if self.phase == "arming":
                if self.mode != "POSCTL":
                    out.append(self._set_mode_posctl())
                    self._event("sent", what="DO_SET_MODE POSCTL")
                else:
                    out.append(self._arm())
                    self._event("sent", what="ARM")
                self._next_retry = now + RETRY_S
            elif self.phase == "flying" and self._sent < len(self.schedule):
                t_s, alt = self.schedule[self._sent]
                if now - self.armed_time_s >= t_s:
                    out.append(self._reposition(alt))
                    self._event("sent", what="DO_REPOSITION", schedule_t_s=t_s, altitude_m=alt)
                    self._next_retry = now + RETRY_S
        return out

    def _armed_now(self) -> None:
        """PX4 armed (its ARM acknowledgement or a HEARTBEAT with SAFETY_ARMED, whichever first):
        the scenario clock starts here as far as the ground station knows."""
        self.armed = True
        self.armed_time_s = self.px4_time_s
        self._event("armed")
        if self.phase == "arming":
            self.phase = "flying"
            self._next_retry = self.px4_time_s

    def _has(self, name: str) -> bool:
        return any(e["event"] == name for e in self.events)

    def first(self, name: str) -> dict | None:
        """The first event called ``name``."""
        return next((e for e in self.events if e["event"] == name), None)
