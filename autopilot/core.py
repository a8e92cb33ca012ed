"""The autopilot core (sans-IO): HIL_STATE in, HIL_ACTUATOR_CONTROLS out.

It runs on the simulator's clock: the step time is the state's ``time_usec``; the command
schedule is evaluated at that time. A repeated state (same time_usec, e.g. a simulator
re-sending while it waits) gets the same reply again without stepping the law twice.

Receive path: every refused datagram is counted per :class:`sitl.hil.Drop` kind (framing,
message, source system/component, NaN or impossible values, time going backwards); nothing
raises.

Failsafes (h11/aioquic style: the shell passes ``now`` and calls :meth:`handle_timer` at
:meth:`get_timer`; the core never reads a clock):

* Stale state stream: no new HIL_STATE for ``stale_timeout_s`` of the shell's clock →
  ``stale``, an event, and the output held at the trim elevator (real time: a trim frame is
  sent, time-stamped 1 µs after the last state so a real-time simulator takes it as newest
  and a lockstep one ignores it; lockstep: nothing is sent, the simulator waits).
* Recovery: the first new state after a stale stream (real time) or after a gap of more
  than ``reinit_gap_s`` of simulation time (also: joining a flight in progress, e.g. a
  restarted autopilot) re-initialises the estimator, observers and differentiators from
  the measured state, and the elevator fades linearly from the held output to the law's
  over ``recovery_s`` (bumpless). A lockstep stall without a gap changes nothing.
* Numerical guard (compiled, every step): a non-finite output or state, a state beyond
  1e9 or an estimate far from its measurement latches a :class:`Fault`; the step's output
  becomes the held output, the states re-initialise from the next measurement and the
  elevator fades back. The output is always within the effector limits.
"""

from __future__ import annotations

import enum
import math
from collections import Counter

import numpy as np
from numba import njit

from autopilot import acfb, eso_backstepping, pid
from autopilot import signals as sig
from autopilot.controller import N_CTRL_STATE, O_REFZ, ControllerParams, controller_step, estimate
from autopilot.estimator import M_H, M_VD, M_VE, M_VN, S_H, S_MU, path_angle
from autopilot.estimator import N_STATE as N_EST_STATE
from autopilot.reference import reference_step
from sitl import hil
from sitl.aircraft import control_model
from sitl.scenario import Scenario


@njit(cache=True)
def autopilot_compute(kind: int, pc: np.ndarray, s_est: np.ndarray, s_ctrl: np.ndarray,
                      m: np.ndarray, h_cmd: float, u_fixed: np.ndarray, cmap: np.ndarray,
                      period_s: float):
    """(estimator state, controller state, outputs, 16 controls) for one wire measurement."""
    s_est, est = estimate(pc, s_est, m, period_s)
    s_ctrl, out = controller_step(kind, pc, s_ctrl, est, h_cmd, period_s)
    cmd = np.empty(4)
    cmd[0] = out[sig.DELTA1]
    cmd[1] = u_fixed[0]
    cmd[2] = u_fixed[1]
    cmd[3] = u_fixed[2]
    return s_est, s_ctrl, out, hil.actuators_to_controls(cmd, cmap)


@njit(cache=True)
def command_at(cmds: np.ndarray, t: float, h0: float) -> float:
    """Altitude commanded at t by the schedule [t_s, altitude_m] rows (h0 before the first)."""
    alt = h0
    for i in range(cmds.shape[0]):
        if cmds[i, 0] <= t + 1e-12:
            alt = cmds[i, 1]
    return alt


class Fault(enum.IntEnum):
    """Why the numerical guard replaced the output (latched; the ``fault`` output column)."""

    NONE = 0
    NON_FINITE = 1   # NaN/inf in the elevator command or in an estimator/controller state
    DIVERGED = 2     # a state beyond STATE_MAX, or an estimate far from its measurement


#: Numerical-guard bounds: an estimate this far from the measurement it filters, or any
#: estimator/controller state this large, is a diverging computation, not flight.
EST_H_DEVIATION_MAX_M = 50.0
EST_MU_DEVIATION_MAX_RAD = 0.5
STATE_MAX = 1e9
#: Failsafe event lines kept for the shell between two :meth:`AutopilotCore.pop_events`.
MAX_PENDING_EVENTS = 100


@njit(cache=True)
def numeric_fault(s_est: np.ndarray, s_ctrl: np.ndarray, out: np.ndarray, m: np.ndarray) -> int:
    """:class:`Fault` code of one step's result (0 when sound)."""
    if not math.isfinite(out[sig.DELTA1]):
        return 1
    big = False
    for i in range(s_est.size):
        if not math.isfinite(s_est[i]):
            return 1
        big = big or abs(s_est[i]) > STATE_MAX
    for i in range(s_ctrl.size):
        if not math.isfinite(s_ctrl[i]):
            return 1
        big = big or abs(s_ctrl[i]) > STATE_MAX
    if big or abs(s_est[S_H] - m[M_H]) > EST_H_DEVIATION_MAX_M:
        return 2
    if abs(s_est[S_MU] - path_angle(m[M_VN], m[M_VE], m[M_VD])) > EST_MU_DEVIATION_MAX_RAD:
        return 2
    return 0


@njit(cache=True)
def guarded_compute(kind: int, pc: np.ndarray, s_est: np.ndarray, s_ctrl: np.ndarray,
                    m: np.ndarray, h_cmd: float, u_fixed: np.ndarray, cmap: np.ndarray,
                    period_s: float):
    """:func:`autopilot_compute` and the numerical guard: (…, controls, fault code).

    The elevator in ``out`` is clamped to the effector limit of the channel map (the
    controls already are, by :func:`sitl.hil.actuators_to_controls`).
    """
    s_est, s_ctrl, out, controls = autopilot_compute(kind, pc, s_est, s_ctrl, m, h_cmd, u_fixed,
                                                     cmap, period_s)
    fault = numeric_fault(s_est, s_ctrl, out, m)
    lim = cmap[4]
    if abs(out[sig.DELTA1]) > lim:
        out[sig.DELTA1] = min(max(out[sig.DELTA1], -lim), lim)
    return s_est, s_ctrl, out, controls, fault


@njit(cache=True)
def autopilot_step(kind: int, pc: np.ndarray, s_est: np.ndarray, s_ctrl: np.ndarray, v: np.ndarray,
                   t: float, cmds: np.ndarray, h0: float, h_cmd_override: float, u_fixed: np.ndarray,
                   cmap: np.ndarray, period_s: float, buf: np.ndarray, time_usec: int, seq: int,
                   wire: np.ndarray):
    """One control step from HIL_STATE wire fields ``v`` (float64[16], wire order) to the
    framed reply, in one compiled call (the hot path): :func:`sitl.hil.wire_to_measurement`,
    :func:`command_at` (``h_cmd_override`` NaN: the schedule), :func:`guarded_compute` and
    :func:`sitl.hil.controls_frame_into` (``wire`` = [mode, flags, sysid, compid]).
    Returns (outputs, reply length, fault code).

    The new estimator and controller states and the reply are written into ``s_est``,
    ``s_ctrl`` and ``buf`` in place: output arguments, against the house style, because
    boxing fresh arrays per step is a measurable share of the step (scripts/bench.py). On a
    fault the caller re-initialises both states and frames the held output instead
    (:meth:`AutopilotCore._on_fault`).
    """
    m = hil.wire_to_measurement(v[2], v[5], v[9], v[10], v[11], v[12], v[13], v[15])
    h_cmd = command_at(cmds, t, h0) if math.isnan(h_cmd_override) else h_cmd_override
    s_e, s_c, out, controls, fault = guarded_compute(kind, pc, s_est, s_ctrl, m, h_cmd, u_fixed,
                                                     cmap, period_s)
    s_est[:] = s_e
    s_ctrl[:] = s_c
    n = hil.controls_frame_into(buf, time_usec, controls, wire[0], wire[1], seq, wire[2], wire[3])
    return out, n, fault


#: Where each controller (by ControllerKind value) keeps its reference filter [h_d, ḣ_d] and
#: the command of its previous step.
REF_SLOTS = {0: (eso_backstepping.S_REF, eso_backstepping.S_CMD_PREV), 1: (acfb.S_REF, acfb.S_CMD_PREV),
             2: (pid.S_REF, pid.S_CMD_PREV)}
#: Where a controller's observer reads the elevator held over the last period (the ESO of
#: Eq. (27) takes φ4 δ as a known input). While the output is held or fading, the elevator
#: actually sent goes there (back-calculation): otherwise the ESO books the difference
#: between its law's δ and the applied one as disturbance, fights the fade, and the
#: recovery from a 1 s outage diverges (measured). The comparators have no such input.
APPLIED_ELEVATOR_SLOT = {0: eso_backstepping.S_DELTA_PREV}


@njit(cache=True)
def reference_catch_up(ref_zoh: np.ndarray, s_ctrl: np.ndarray, i_ref: int, i_cmd: int,
                       cmds: np.ndarray, t_last_s: float, period_s: float, n: int, h0: float,
                       h_cmd_override: float) -> np.ndarray:
    """Controller state with its reference filter stepped the n − 1 periods of lost states
    after ``t_last_s`` (the step's own period is the controller's), so h_d keeps to the
    simulation clock. ``h_cmd_override`` NaN: the command schedule."""
    s = s_ctrl.copy()
    for j in range(1, n):
        s[i_ref:i_ref + 2] = reference_step(ref_zoh, s[i_ref:i_ref + 2], s[i_cmd])
        t = t_last_s + j * period_s
        s[i_cmd] = command_at(cmds, t, h0) if math.isnan(h_cmd_override) else h_cmd_override
    return s


def trim_elevator_rad(sc: Scenario) -> float:
    """δ1LR of the nominal model in level flight at the scenario's initial α, q = 0 (q̇ = 0 in Eq. (2))."""
    _, _, f_q, phi4 = control_model(sc.nominal.to_array(), 0.0, sc.alpha0_rad, 0.0)
    return -f_q / phi4


class AutopilotCore:
    """Estimator + selected controller behind the HIL wire contract, no I/O."""

    def __init__(self, params: ControllerParams, sc: Scenario, sysid: int = hil.AUTOPILOT_SYSID,
                 compid: int = hil.AUTOPILOT_COMPID, sim_sysid: int = hil.SIM_SYSID,
                 channel_map: hil.ChannelMap | None = None, lockstep: bool = True,
                 sim_compid: int = hil.SIM_COMPID, stale_timeout_s: float = 0.5,
                 reinit_gap_s: float = 0.1, recovery_s: float = 2.0) -> None:
        """``stale_timeout_s`` [s of the shell's clock]: no new state for this long → stale;
        ``reinit_gap_s`` [s of simulation time]: a longer jump in time_usec re-initialises;
        ``recovery_s`` [s of simulation time]: fade from the held output to the law's (2 s: the
        ESO law recovers from a 3 s outage in the paper scenario, 0.5 s only from 1 s)."""
        if not (stale_timeout_s > 0 and reinit_gap_s > 0 and recovery_s >= 0):
            raise ValueError("stale_timeout_s and reinit_gap_s must be > 0, recovery_s >= 0")
        self.period_us = sc.period_us
        self.period_s = sc.period_us * 1e-6
        self.set_params(params)
        self.cmds = sc.command_array()
        self.h0 = sc.h0_m
        self.u_fixed = np.array([sc.delta2_rad, sc.delta3_rad, sc.throttle])
        self.cmap = (channel_map or hil.ChannelMap()).to_array()
        self.sysid, self.compid, self.sim_sysid = sysid, compid, sim_sysid
        self.flags = hil.FLAG_LOCKSTEP if lockstep else 0
        self._wire = np.array([hil.MODE_ARMED_HIL, self.flags, sysid, compid], dtype=np.int64)
        self._buf = np.empty(hil.FRAME_MAX, np.uint8)   # the compiled step frames the reply into it
        self.s_est = np.zeros(N_EST_STATE)
        self.s_ctrl = np.zeros(N_CTRL_STATE)
        self.seq = 0
        self.last_time_usec = -1
        self.last_reply = b""
        self.rows: list[np.ndarray] = []
        self.times_us: list[int] = []
        self.rejected: Counter = Counter()
        self.h_cmd_override: float | None = None
        self.sim_compid = sim_compid
        self.last_drop: hil.Drop | None = None   # kind of the last datagram refused (for logging)
        self.repeats = 0
        # failsafes
        self.stale_timeout_s = stale_timeout_s
        self.reinit_gap_us = int(round(reinit_gap_s * 1e6))
        self.recovery_steps = int(round(recovery_s / self.period_s))
        self.trim_delta_rad = trim_elevator_rad(sc)
        self.last_rx_s: float | None = None    # shell clock at the last state (None: not armed)
        self.stale = False
        self.stale_events = 0
        self.reinits = 0
        self.fault = Fault.NONE                # first fault, latched
        self.faults: Counter = Counter()
        self.delta_out_rad: float | None = None  # elevator last sent [rad]
        self._events: list[str] = []          # failsafe event lines for the shell (bounded)
        self._trim_sent_s: float | None = None
        self._fade_from = 0.0
        self._fade_left = 0

    def set_params(self, params: ControllerParams) -> None:
        """Take new parameters; they apply from the next control step."""
        self.params = params
        self.kind = int(params.kind)
        self.pc = params.flatten(self.period_s)

    def receive(self, data: bytes, now: float | None = None) -> bytes | None:
        """Take one datagram; return the HIL_ACTUATOR_CONTROLS reply to a new (or repeated) state.

        ``now`` [s, the shell's monotonic clock] arms the stale-stream failsafe. Checks, in
        order, each refusal counted under its Drop kind: framing, message (HIL_STATE; a
        heartbeat is ignored uncounted), source (system and component id), content
        (:func:`sitl.hil.check_state`), time (backwards: STALE_TIME). Never raises.
        """
        code, time_usec, v = hil.decode_state(data, self.sim_sysid, self.sim_compid)
        if code:
            if code in (hil.HEARTBEAT_CODE, hil.TIMESYNC_CODE):
                self.last_drop = None
                return None
            return self._refuse(hil.DROP_OF_CODE[code])
        self.last_drop = None
        if time_usec == self.last_time_usec:
            self.repeats += 1
            self._alive(now, time_usec)
            return self.last_reply
        if time_usec < self.last_time_usec:
            return self._refuse(hil.Drop.STALE_TIME)
        was_stale = self._alive(now, time_usec)
        dt = self.period_s
        gap_us = time_usec - self.last_time_usec
        if self.last_time_usec < 0:
            if time_usec > self.reinit_gap_us:     # joining a flight in progress
                self._reinit(self.trim_delta_rad, f"joined the flight at time_usec={time_usec}")
        elif (was_stale and not self.flags & hil.FLAG_LOCKSTEP) or gap_us > self.reinit_gap_us:
            held = self.delta_out_rad if self.delta_out_rad is not None else self.trim_delta_rad
            self._reinit(held, f"states resumed at time_usec={time_usec} (gap {gap_us * 1e-6:.3f} s)")
        elif gap_us > self.period_us:
            # lost states (real time): step over the whole gap, and keep the reference
            # filter on the simulation clock instead of one period behind per lost state
            dt = gap_us * 1e-6
            i_ref, i_cmd = REF_SLOTS[self.kind]
            self.s_ctrl = reference_catch_up(
                self.pc[O_REFZ:O_REFZ + 6], self.s_ctrl, i_ref, i_cmd, self.cmds,
                self.last_time_usec * 1e-6, self.period_s, int(round(gap_us / self.period_us)), self.h0,
                math.nan if self.h_cmd_override is None else self.h_cmd_override)
        out, n, fault = autopilot_step(
            self.kind, self.pc, self.s_est, self.s_ctrl, v, time_usec * 1e-6, self.cmds, self.h0,
            math.nan if self.h_cmd_override is None else self.h_cmd_override, self.u_fixed,
            self.cmap, dt, self._buf, time_usec, self.seq, self._wire)
        controls = None
        if fault:
            out, controls = self._on_fault(Fault(fault), out, time_usec)
        elif self._fade_left:
            controls = self._fade(out)
        if self.fault:
            out[sig.FAULT] = float(self.fault)
        self.delta_out_rad = float(out[sig.DELTA1])
        self.rows.append(out)
        self.times_us.append(time_usec)
        if controls is None:       # the law's output, framed by the compiled step
            reply = self._buf[:n].tobytes()
        else:                      # held or fading: frame what is sent instead
            reply = hil.encode_hil_actuator_controls(time_usec, controls, hil.MODE_ARMED_HIL,
                                                     self.flags, self.seq, self.sysid, self.compid)
        self.seq = (self.seq + 1) & 0xFF
        self.last_time_usec = time_usec
        self.last_reply = reply
        return reply

    def _refuse(self, kind: hil.Drop) -> None:
        self.rejected[kind] += 1
        self.last_drop = kind
        return None

    def _alive(self, now: float | None, time_usec: int) -> bool:
        """A state arrived: re-arm the stale timer; True if the stream had gone stale."""
        if now is not None:
            self.last_rx_s = now
        was = self.stale
        if was:
            self.stale = False
            self._trim_sent_s = None
            self._event(f"HIL_STATE stream back at time_usec={time_usec}")
        return was

    def _event(self, line: str) -> None:
        if len(self._events) < MAX_PENDING_EVENTS:
            self._events.append(line)

    def _reinit(self, held_rad: float, why: str) -> None:
        """Estimator, observers and differentiators restart from the next measurement;
        the elevator fades from ``held_rad`` to the law's output."""
        self.s_est = np.zeros(N_EST_STATE)
        self.s_ctrl = np.zeros(N_CTRL_STATE)
        self._applied(held_rad)
        self.reinits += 1
        self._fade_from = held_rad
        self._fade_left = self.recovery_steps
        self._event(f"{why}: estimator, observers and differentiators re-initialised from the "
                    f"measured state; elevator fades from {math.degrees(held_rad):.2f} deg over "
                    f"{self.recovery_steps} steps")

    def _cmd_controls(self, delta_rad: float) -> np.ndarray:
        cmd = np.array([delta_rad, self.u_fixed[0], self.u_fixed[1], self.u_fixed[2]])
        return hil.actuators_to_controls(cmd, self.cmap)

    def _fade(self, out: np.ndarray) -> np.ndarray:
        """Bumpless transfer: δ = δ_law + w (δ_held − δ_law), w = n_left / n falling to 1/n."""
        w = self._fade_left / self.recovery_steps
        self._fade_left -= 1
        d = out[sig.DELTA1] + w * (self._fade_from - out[sig.DELTA1])
        out[sig.DELTA1] = d
        self._applied(d)
        return self._cmd_controls(d)

    def _applied(self, delta_rad: float) -> None:
        slot = APPLIED_ELEVATOR_SLOT.get(self.kind)
        if slot is not None:
            self.s_ctrl[slot] = delta_rad

    def _on_fault(self, fault: Fault, out: np.ndarray, time_usec: int):
        """The guard fired: hold the last sound output, latch, re-initialise, fade back."""
        self.faults[fault] += 1
        if not self.fault:
            self.fault = fault
            self._event(f"FAULT {fault.name} latched at time_usec={time_usec}: output held, "
                        f"states re-initialised")
        held = self.delta_out_rad if self.delta_out_rad is not None else self.trim_delta_rad
        lim = self.cmap[4]
        held = min(max(held, -lim), lim)
        prev = self.rows[-1] if self.rows else np.zeros(sig.N_OUT)
        out = np.where(np.isfinite(out), out, prev)   # telemetry: no NaN rows
        out[sig.DELTA1] = held
        self._reinit(held, f"fault {fault.name}")
        return out, self._cmd_controls(held)

    # -- timer (stale-stream failsafe) -------------------------------------------------------
    def get_timer(self) -> float | None:
        """When :meth:`handle_timer` next has something to do [the shell's clock], or None."""
        if self.last_rx_s is None:
            return None
        if not self.stale:
            return self.last_rx_s + self.stale_timeout_s
        if self.flags & hil.FLAG_LOCKSTEP:
            return None
        since = self.last_rx_s if self._trim_sent_s is None else self._trim_sent_s
        return since + self.stale_timeout_s

    def handle_timer(self, now: float) -> bytes | None:
        """Declare the stream stale when it is; returns a trim frame to send to the simulator
        (real time only: on entering stale, then every ``stale_timeout_s`` while it lasts)."""
        if self.last_rx_s is None:
            return None
        if not self.stale:
            if now - self.last_rx_s < self.stale_timeout_s:
                return None
            self.stale = True
            self.stale_events += 1
            self._event(f"no new HIL_STATE for {now - self.last_rx_s:.2f} s after "
                        f"time_usec={self.last_time_usec}: stale, holding trim elevator "
                        f"{math.degrees(self.trim_delta_rad):.2f} deg")
        elif self._trim_sent_s is None or now - self._trim_sent_s < self.stale_timeout_s:
            return None
        if self.flags & hil.FLAG_LOCKSTEP:
            return None
        self._trim_sent_s = now
        self.delta_out_rad = self.trim_delta_rad
        frame = hil.encode_hil_actuator_controls(
            self.last_time_usec + 1, self._cmd_controls(self.trim_delta_rad),
            hil.MODE_ARMED_HIL, self.flags, self.seq, self.sysid, self.compid)
        self.seq = (self.seq + 1) & 0xFF
        return frame

    def pop_events(self) -> list[str]:
        """Failsafe events since the last call, one line each (the shell logs them)."""
        ev, self._events = self._events, []
        return ev

    def failsafe_report(self) -> dict:
        """Counters for the process report."""
        return {"repeats": self.repeats, "stale": self.stale, "stale_events": self.stale_events,
                "reinits": self.reinits, "fault": self.fault.name.lower(),
                "faults": {k.name.lower(): v for k, v in self.faults.items()},
                "trim_elevator_rad": self.trim_delta_rad}

    def history(self) -> np.ndarray:
        return np.array(self.rows) if self.rows else np.zeros((0, sig.N_OUT))
