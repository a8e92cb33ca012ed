"""The simulator's side of PX4 SITL's lockstep link (sans-IO core): what Gazebo does for PX4.

PX4 v1.14's ``simulator_mavlink`` (``src/modules/simulation/simulator_mavlink/
SimulatorMavlink.cpp``) connects to its simulator over TCP (:mod:`sitl.link.tcp_link`) and reads:

    HIL_SENSOR   ``handle_message_hil_sensor``: with ``id`` 0 it sets PX4's clock to
                 ``time_usec`` (``px4_clock_settime``) and lets the lockstep scheduler run one
                 step (``px4_lockstep_progress``): PX4's time moves only with these. So every
                 HIL_SENSOR carries a new, later ``time_usec``; time 0 is never sent (PX4's
                 modules take a 0 timestamp for "never published": ``send_controls`` sends
                 nothing while ``_actuator_outputs.timestamp`` is 0), the first is one period.
                 ``update_sensors`` reads the fields by ``fields_updated`` masks
                 (``SimulatorMavlink.hpp`` ``SensorSource``: ACCEL 0b111, GYRO 0b111000, MAG
                 0b111000000, BARO 0b1101000000000 = abs_pressure, pressure_alt, temperature,
                 DIFF_PRESS 0b10000000000); the RESET bit (31) is not read. Units: accel
                 m/s² body FRD with gravity (PX4Accelerometer FIFO at g/2048 per count), gyro
                 rad/s, mag gauss, abs_pressure hPa (× 100 to Pa), diff_pressure hPa, temperature
                 °C (taken with the baro bits only). We send all 13 field bits every step (every
                 sensor sampled at the step rate: :meth:`sitl.sensors.SensorParams.every_step` overrides the scenario's
                 sensor rates of :mod:`sitl.sensors` here), RESET on the very first.
    HIL_GPS      ``handle_message_hil_gps``: lat/lon degE7, alt mm (also as alt_ellipsoid),
                 eph/epv cm, vel/vn/ve/vd cm/s, cog cdeg (65535 = unknown), fix_type,
                 satellites_visible, ``id`` selects the GPS instance; 10 Hz here.
    HIL_STATE_QUATERNION  ``handle_message_hil_state_quaternion``: ground truth only (the
                 ``*_groundtruth`` topics); PX4 asks for it on connect with COMMAND_LONG
                 MAV_CMD_SET_MESSAGE_INTERVAL (511), param1 = 115, param2 = 5000 µs
                 (``request_hil_state_quaternion``), and we send it at the interval asked.
    HEARTBEAT    not read (``handle_message`` has no case for it); sent at 1 Hz of simulation
                 time anyway, system 1 / component 200, MAV_TYPE_GENERIC, MAV_AUTOPILOT_INVALID,
                 as our board link and Gazebo's ``MavlinkInterface::SendHeartbeat`` (which sends
                 it in HIL mode only), so a MAVLink tool on the link sees who we are.

and answers (``SimulatorMavlink::send``/``send_controls``/``actuator_controls_from_outputs``):
after each lockstep step whose ``actuator_outputs_sim`` was published, one
HIL_ACTUATOR_CONTROLS with ``time_usec`` = PX4's clock (= the HIL_SENSOR's ``time_usec``),
``controls[i]`` = output i (``PWM_MAIN_FUNCn``, :mod:`sitl.px4.airframe`), all 0 unless armed,
``mode`` = 1 (MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) | 128 when armed, ``flags`` = 1 (lockstep). PX4
publishes outputs only once its output module runs (≈ 0.05 s of simulated time after start,
measured), so there is no reply to the first steps.

Lockstep, as Gazebo-classic's ``mavlink_interface.cpp`` (``pollForMAVLinkMessages``): before
the first HIL_ACTUATOR_CONTROLS the simulator does not wait (the shell paces the steps on the
wall clock, as Gazebo's world runs in real time); from the first one on, each step's frames
are sent and the simulator waits for the reply whose ``time_usec`` is the step's (Gazebo takes
any reply; we match the time, and count others), then flies the period with it. A reply that
does not come within ``stall_s`` (Gazebo: a 1 s poll timeout) lets the step go on with the
controls held (counted, ``reply_stalls``); the shell gives up after its own timeout.

Held phase (before the flight). PX4 needs seconds of sensors to align EKF2, pass its preflight
checks and arm. Until the first *armed* reply with a live elevator (nonzero; at most
:data:`LIVE_WAIT_STEPS` armed replies), the plant is not flown: the link reports steady
level trim flight at the scenario's initial altitude, pitch θ0 = α0 (flight-path angle 0), body
rates 0, airspeed V, specific force −g in body axes (fx = g sin θ0, fz = −g cos θ0), heading
the track's, and a position that advances along the track at V (the GPS velocity it reports),
through the same sensor models (:class:`sitl.sensors.SensorSuite`, the scenario's ``[sensors]``:
noise, so that PX4's stale-data checks pass). When the first armed reply comes, the flight
starts at the next step: the simulator core (:class:`sitl.simulator.SimulatorCore`, sensors
mode) is made with the track's start moved to where the held phase got to (so the GPS position
is continuous), its step 0 is the wire step after the armed reply (``started_after_s`` = that
step's time), and the scenario's clock (disturbances, command schedule, the pulse at 60 s) and
its ``duration_s`` count from there. The held phase's sensor state (biases drawn from the same
seed) is not carried over: the flight's suite starts fresh, so the bias random walk of the held
phase (< 0.1 mg, < 10 °/h × t) is undone at the start.

Wire time: ``time_usec`` = (wire step + 1) × period, the held steps then the flight's; the
flight's step k goes out at ``started_us + k T``. The core's frames carry its own time (k T):
:func:`restamp` rewrites time, sequence number and fields_updated (the RESET bit of the core's
step 0 is cleared: PX4 was not reset) and makes the CRC again.

The core owns no socket and reads no clock; the shell (:mod:`sitl.px4.sim_process`) feeds it.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from sitl import geodesy
from sitl.aircraft import MU, P_G, P_V, THETA, TRACK, H, Q
from sitl.link import hil
from sitl.link.framing import HEADER_V2, STX_V2, msgid_of
from sitl.plant import TRUTH_FX, TRUTH_FZ, initial_state, truth
from sitl.px4.airframe import Px4ChannelMap
from sitl.scenario import Scenario
from sitl.sensors import SensorParams, SensorSuite
from sitl.simulator import SimulatorCore

#: MAVLink ids PX4 sends or asks for.
CMD_SET_MESSAGE_INTERVAL = mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL      # 511
HIL_STATE_QUATERNION_ID = mavlink2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION  # 115
_CONTROLS_ID = mavlink2.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS
_COMMAND_LONG_ID = mavlink2.MAVLINK_MSG_ID_COMMAND_LONG
_HEARTBEAT_ID = mavlink2.MAVLINK_MSG_ID_HEARTBEAT
#: Armed replies whose elevator output is exactly 0 (PX4's allocator not yet running its
#: armed outputs: 13 steps, 52 ms, measured) keep the plant held, up to this many [steps]:
#: flying them dropped the untrimmed plant into q = -89 deg/s before PX4's first elevator.
LIVE_WAIT_STEPS = 125
#: PX4's ``mode_flag_armed`` (SimulatorMavlink.cpp): the reply's mode bit for an armed vehicle.
MODE_ARMED = 128

_HSQ = hil.layout_of(mavlink2.MAVLink_hil_state_quaternion_message)
_LAYOUTS = {hil.HIL_SENSOR.msgid: hil.HIL_SENSOR, hil.HIL_GPS.msgid: hil.HIL_GPS}
_SENSOR_FIELDS_AT = mavlink2.MAVLink_hil_sensor_message.ordered_fieldnames.index("fields_updated")
assert mavlink2.MAVLink_hil_sensor_message.ordered_fieldnames[0] == "time_usec"
assert mavlink2.MAVLink_hil_gps_message.ordered_fieldnames[0] == "time_usec"


def restamp(frame: bytes, time_usec: int, seq: int, clear_reset: bool = False) -> bytes:
    """A HIL_SENSOR or HIL_GPS frame of ours with ``time_usec`` and sequence number ``seq``
    (and fields_updated without RESET when ``clear_reset``), framed again (MAVLink 2 trailing
    zeros stripped anew, CRC made again)."""
    lay = _LAYOUTS[msgid_of(frame)]
    n = frame[1]
    payload = frame[HEADER_V2:HEADER_V2 + n] + bytes(lay.length - n)
    fields = list(lay.packer.unpack(payload))
    fields[0] = time_usec
    if clear_reset and lay is hil.HIL_SENSOR:
        fields[_SENSOR_FIELDS_AT] &= ~hil.UPDATED_RESET & 0xFFFFFFFF
    return hil.frame(lay, lay.packer.pack(*fields), seq, frame[5], frame[6])


def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of the 3-2-1 rotation body → NED (PX4 ``matrix::Quatf(Eulerf)``)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


class Px4SimLink:
    """PX4 SITL's simulator, no I/O: frames for each step, PX4's replies in, the plant flown.

    Calls (the shell's):

        link.frames()            this step's frames (HEARTBEAT / HIL_STATE_QUATERNION when due,
                                 HIL_GPS when due, then HIL_SENSOR), same bytes when asked again
        link.receive(frame)      one whole frame from PX4 (True when it answered this step)
        link.answered            this step's HIL_ACTUATOR_CONTROLS has come
        link.lockstep_ready      PX4 has replied once: from now on each step waits for its reply
        link.step()              go to the next step (flying the period once the flight runs)
        link.done                the scenario has been flown to its end (or diverged)

    ``sc`` steps at the sensor rate (one HIL_SENSOR a step: the caller passes
    ``sc.with_rate(250)``); ``sensors``: the sensor models' parameters (default the scenario's);
    ``channel_map``: PX4's outputs → our effectors (:mod:`sitl.px4.airframe`).
    """

    def __init__(self, sc: Scenario, channel_map: Px4ChannelMap, sensors: SensorParams | None = None,
                 sysid: int = hil.SIM_SYSID, compid: int = hil.SIM_COMPID, heartbeat_hz: float = 1.0) -> None:
        self.sc = sc
        self.sensors = (sensors if sensors is not None else sc.sensors).every_step(sc.rate_hz)
        self.cmap = channel_map
        self.sysid, self.compid = sysid, compid
        self.period_us = sc.period_us
        self.p = sc.aircraft.to_array()
        self.geo = sc.geodesy.to_array()
        self.v = float(self.p[P_V])
        # held phase: level trim flight at h0, θ = α0, position along the track
        self.x_held = initial_state(sc.h0_m, 0.0, sc.alpha0_rad, 0.0)
        self.held_suite = SensorSuite(self.sensors, self.period_us, self.geo, self.x_held)
        g = float(self.p[P_G])
        th = float(self.x_held[THETA])
        self.f_held = (g * math.sin(th), -g * math.cos(th))
        self.core: SimulatorCore | None = None
        self.started_us: int | None = None      # wire time of the flight's step 0
        self.n = 0                               # wire steps so far
        self.seq = 0
        self.hb_period_us = int(round(1e6 / heartbeat_hz))
        self.next_hb_us = 0
        self.hsq_interval_us: int | None = None  # HIL_STATE_QUATERNION interval PX4 asked for
        self.next_hsq_us = 0
        self.px4: tuple[int, int] | None = None  # PX4's (sysid, compid), from its first frame
        self.px4_heartbeat: dict | None = None
        self.commands: list[dict] = []
        self.answered = False
        self.first_reply_us: int | None = None
        self.armed = False
        self.last_mode: int | None = None
        self.last_flags: int | None = None
        self.controls = np.zeros(16)             # PX4's last controls (its output order)
        self._fresh = False
        self.replies = 0
        self.replies_armed = 0
        self.armed_dead_steps = 0            # armed replies with the elevator output still 0
        self.stale = Counter()                   # replies not for this step, by kind
        self.reply_stalls = 0                    # steps gone on without their reply
        self._waited = False                     # this step's frames went out in lockstep (waited for)
        self.from_px4 = Counter()
        self.sent = Counter()
        self._frames: list[bytes] | None = None

    # -- time ------------------------------------------------------------------------------
    @property
    def wire_us(self) -> int:
        """``time_usec`` of the current step (never 0: the first step is one period)."""
        return (self.n + 1) * self.period_us

    @property
    def flying(self) -> bool:
        return self.core is not None

    @property
    def lockstep_ready(self) -> bool:
        """PX4 has answered once: from now on every step waits for its reply."""
        return self.first_reply_us is not None

    @property
    def done(self) -> bool:
        return self.core is not None and self.core.done

    @property
    def started_after_s(self) -> float | None:
        """Simulated time from the first HIL_SENSOR to the flight's step 0 [s]. PX4's clock
        (hrt, ``time_boot_ms`` of its MAVLink streams) reads ``started_us`` at the flight's
        step 0, so flight time t = PX4 time − ``started_us`` (report: ``started_px4_time_us``)."""
        return None if self.started_us is None else (self.started_us - self.period_us) * 1e-6

    def flight_time_s(self) -> float:
        """The scenario's clock at the current step [s] (negative in the held phase: unknown, NaN)."""
        return math.nan if self.core is None else self.core.t_us * 1e-6

    # -- frames ----------------------------------------------------------------------------
    def _next_seq(self) -> int:
        s = self.seq
        self.seq = (self.seq + 1) & 0xFF
        return s

    def frames(self) -> list[bytes]:
        """This step's frames, in order (same bytes when asked again)."""
        if self._frames is None:
            self._frames = self._make_frames()
            self._waited = self.lockstep_ready   # the shell waits for this step's reply
        return self._frames

    def _make_frames(self) -> list[bytes]:
        t = self.wire_us
        out: list[bytes] = []
        if t >= self.next_hb_us:
            self.next_hb_us = t + self.hb_period_us
            out.append(self._frame(hil.HEARTBEAT, hil.HEARTBEAT.packer.pack(
                0, mavlink2.MAV_TYPE_GENERIC, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 3)))
        if self.hsq_interval_us is not None and t >= self.next_hsq_us:
            self.next_hsq_us = max(self.next_hsq_us + self.hsq_interval_us, t)
            out.append(self._state_quaternion(t))
        if self.core is None:
            self.x_held[TRACK] = self._held_track_m(t)       # level at V: the track advances
            imu, gps = self.held_suite.sample(t, self.x_held, *self.f_held, self.v)
            if gps is not None:
                out.append(hil.encode_hil_gps(t, gps, self._next_seq(), self.sysid, self.compid))
            out.append(hil.encode_hil_sensor(t, imu, self._next_seq(), self.sysid, self.compid))
        else:
            first = self.core.k == 0
            for f in self.core.frames():
                out.append(restamp(f, t, self._next_seq(), clear_reset=first))
        for f in out:
            self.sent[_name(msgid_of(f))] += 1
        return out

    def _frame(self, layout, payload: bytes) -> bytes:
        return hil.frame(layout, payload, self._next_seq(), self.sysid, self.compid)

    def truth(self, t_us: int) -> dict:
        """Ground truth at the current step: altitude, pitch, pitch rate, flight-path angle,
        north/east from the original start [m], body specific force [m/s²]."""
        if self.core is None:
            x = self.x_held
            fx, fz = self.f_held
            track = self._held_track_m(t_us)
        else:
            c = self.core
            x = c.x
            tr = truth(c.t_us * 1e-6, x, c.u, c.p, c.w, c.pn)
            fx, fz = float(tr[TRUTH_FX]), float(tr[TRUTH_FZ])
            track = self._track_at_start_m + float(x[TRACK])
        return {"h_m": float(x[H]), "theta_rad": float(x[THETA]), "q_rad_s": float(x[Q]),
                "mu_rad": float(x[MU]), "track_m": track, "fx": fx, "fz": fz}

    def _held_track_m(self, t_us: int) -> float:
        return self.v * (t_us - self.period_us) * 1e-6

    def _state_quaternion(self, t: int) -> bytes:
        """HIL_STATE_QUATERNION of the truth (PX4 ``handle_message_hil_state_quaternion``: the
        quaternion body → NED, rates rad/s, lat/lon degE7, alt mm, NED velocity cm/s, specific
        force mG, airspeeds cm/s)."""
        tr = self.truth(t)
        psi = float(self.geo[2])
        q = euler_to_quaternion(0.0, tr["theta_rad"], psi)
        lat, lon = geodesy.lat_lon_deg(tr["track_m"] * math.cos(psi), tr["track_m"] * math.sin(psi), self.geo)
        vn, ve, vd = geodesy.velocity_ned(self.v, tr["mu_rad"], psi)
        mg = 1000.0 / hil.G0_M_S2
        m = mavlink2.MAVLink_hil_state_quaternion_message(
            t, [float(v) for v in q], 0.0, tr["q_rad_s"], 0.0, int(round(lat * 1e7)), int(round(lon * 1e7)),
            int(round(tr["h_m"] * 1000)), int(round(vn * 100)), int(round(ve * 100)), int(round(vd * 100)),
            int(round(self.v * 100)), int(round(self.v * 100)),
            int(round(tr["fx"] * mg)), 0, int(round(tr["fz"] * mg)))
        return self._frame(_HSQ, _pack_fields(_HSQ, m))

    # -- receive ---------------------------------------------------------------------------
    def receive(self, frame: bytes) -> bool:
        """One whole frame from PX4 (the stream parser's); True when it was the
        HIL_ACTUATOR_CONTROLS answering the current step (or PX4's first reply, which may
        answer an earlier step of the free run before lockstep: its controls are taken)."""
        msgid = msgid_of(frame)
        self.from_px4[_name(msgid)] += 1
        if self.px4 is None and frame[0] == STX_V2:
            self.px4 = (frame[5], frame[6])
        if msgid == _CONTROLS_ID:
            return self._controls(frame)
        if msgid == _COMMAND_LONG_ID:
            self._command(frame)
        elif msgid == _HEARTBEAT_ID and self.px4_heartbeat is None:
            m = _decode(frame)
            if m is not None:
                self.px4_heartbeat = {"sysid": m.get_srcSystem(), "compid": m.get_srcComponent(),
                                      "type": m.type, "autopilot": m.autopilot, "base_mode": m.base_mode,
                                      "at_us": self.wire_us}
        return False

    def _command(self, frame: bytes) -> None:
        """COMMAND_LONG: MAV_CMD_SET_MESSAGE_INTERVAL for HIL_STATE_QUATERNION sets its interval
        (param2 µs; < 0 stops it, 0 = PX4's own default, which we take as its 5000 µs)."""
        m = _decode(frame)
        if m is None:
            return
        self.commands.append({"command": m.command, "param1": m.param1, "param2": m.param2, "at_us": self.wire_us})
        if m.command == CMD_SET_MESSAGE_INTERVAL and int(m.param1) == HIL_STATE_QUATERNION_ID:
            if m.param2 < 0:
                self.hsq_interval_us = None
            else:
                self.hsq_interval_us = int(m.param2) if m.param2 > 0 else 5000
                self.next_hsq_us = self.wire_us

    def _controls(self, frame: bytes) -> bool:
        got = hil.decode(frame)
        if isinstance(got, hil.Drop):
            self.stale[got.value] += 1
            return False
        time_usec, flags, controls, mode = got.fields[0], got.fields[1], got.fields[2:18], got.fields[18]
        if self.px4 is not None and (got.sysid, got.compid) != self.px4:
            self.stale["wrong_source"] += 1
            return False
        if time_usec > self.wire_us:
            self.stale["future"] += 1
            return False
        if self.first_reply_us is None:      # PX4's first reply (to a step of the free run)
            self.first_reply_us = time_usec
        elif time_usec < self.wire_us:
            self.stale["not_this_step"] += 1
            return False
        if self.answered:
            self.stale["duplicate"] += 1
            return False
        self.replies += 1
        self.answered = time_usec == self.wire_us
        self.last_mode, self.last_flags = mode, flags
        self.armed = bool(mode & MODE_ARMED)
        self.replies_armed += self.armed
        self.controls = np.array(controls, dtype=np.float64)
        self._fresh = True
        return True

    # -- step ------------------------------------------------------------------------------
    def step(self) -> None:
        """Go to the next wire step: in the held phase, start the flight after the first armed
        reply; in flight, fly the period with PX4's newest controls (held when none came)."""
        # a stall: a step sent in lockstep gone on without its reply (not the free-run step
        # during which PX4's first, late reply came: that one was paced, not waited for)
        if not self.answered and self._waited:
            self.reply_stalls += 1
        if self.core is None:
            if self.armed and (self.controls[self.cmap.elevator] != 0.0
                               or self.armed_dead_steps >= LIVE_WAIT_STEPS):
                self._start()
            elif self.armed:
                self.armed_dead_steps += 1
        else:
            if self._fresh:
                self.core.apply_controls(self.cmap.to_ours(self.controls, self.sc))
            self.core.advance_holding()
        self._fresh = False
        self.answered = False
        self.n += 1
        self._frames = None

    def _start(self) -> None:
        """The first armed reply: the flight starts at the next wire step, the track's start
        moved to where the held phase got to (GPS continuous)."""
        t0 = self.wire_us + self.period_us
        d = self._held_track_m(t0)
        psi = float(self.geo[2])
        lat, lon = geodesy.lat_lon_deg(d * math.cos(psi), d * math.sin(psi), self.geo)
        self._track_at_start_m = d
        sc = dataclasses.replace(self.sc, geodesy=self.sc.geodesy.replace(lat0_deg=lat, lon0_deg=lon))
        self.core = SimulatorCore(sc, sysid=self.sysid, compid=self.compid, lockstep=False,
                                  protocol=hil.Protocol.SENSORS, sensors=self.sensors)
        self.core.report_actuators = False   # PX4 does not read ACTUATOR_OUTPUT_STATUS
        self.started_us = t0

    def report(self) -> dict:
        c = self.core
        return {"wire_steps": self.n, "wire_time_s": self.wire_us * 1e-6, "period_us": self.period_us,
                "px4": None if self.px4 is None else {"sysid": self.px4[0], "compid": self.px4[1]},
                "px4_heartbeat": self.px4_heartbeat, "commands": self.commands,
                "hil_state_quaternion_interval_us": self.hsq_interval_us,
                "first_reply_s": None if self.first_reply_us is None else self.first_reply_us * 1e-6,
                "started_after_s": self.started_after_s, "started_px4_time_us": self.started_us,
                "flight_steps": None if c is None else c.k,
                "replies": self.replies, "replies_armed": self.replies_armed,
                "armed_dead_steps": self.armed_dead_steps, "reply_stalls": self.reply_stalls,
                "replies_refused": dict(self.stale), "last_mode": self.last_mode, "last_flags": self.last_flags,
                "sent": dict(self.sent), "from_px4": dict(self.from_px4),
                "channel_map": self.cmap.report()}


def _pack_fields(layout, m) -> bytes:
    """The payload of pymavlink message ``m`` in wire order (arrays flattened)."""
    vals = []
    for name in m.ordered_fieldnames:
        v = getattr(m, name)
        vals.extend(v if isinstance(v, list | tuple) else [v])
    return layout.packer.pack(*vals)


_MAV = mavlink2.MAVLink(None)


def _decode(frame: bytes):
    try:
        return _MAV.decode(bytearray(frame))
    except Exception:      # pymavlink's MAVError and struct errors on a frame it cannot take
        return None


def _name(msgid: int) -> str:
    cls = mavlink2.mavlink_map.get(msgid)
    return cls.msgname if cls is not None else f"MSG_{msgid}"


__all__ = ["Px4SimLink", "restamp", "euler_to_quaternion", "MODE_ARMED"]
