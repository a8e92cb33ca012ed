"""The autopilot core (sans-IO): HIL_STATE in, HIL_ACTUATOR_CONTROLS out.

Sensors mode (``protocol="sensors"``, issue 13): HIL_SENSOR in instead, each one a sample
answered with one HIL_ACTUATOR_CONTROLS (the law runs at the IMU rate); HIL_GPS goes into
the INS (:mod:`autopilot.ins`) unanswered, and the INS gives the estimator the measurement
HIL_STATE gives it in state mode. Everything below holds for the samples of either mode
(a HIL_SENSOR with the reset bit, after the first, re-initialises as a time jump does, the
INS with it); the other protocol's messages are ignored and counted in ``ignored``, as a
PX4 board in HITL ignores HIL_STATE.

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
from typing import NamedTuple

import numpy as np
from numba import njit

from autopilot import acfb, eso_backstepping, ins, pid
from autopilot import signals as sig
from autopilot.controller import (
    N_CTRL_STATE,
    N_FLAT,
    O_EST,
    O_INS,
    O_LINK,
    O_NOM,
    O_REFZ,
    ControllerKind,
    ControllerParams,
    controller_step,
    estimate,
)
from autopilot.eso import DHAT, XHAT
from autopilot.estimator import N_STATE as N_EST_STATE
from autopilot.estimator import P_G, S_H, S_MU, path_angle
from autopilot.link_monitor import TIMESYNC_RATE_HZ, LinkMonitor
from autopilot.predictor import P_USE_DHAT, RING, delay_margin_s, delay_periods, predict
from autopilot.reference import reference_step
from sitl.aircraft import P_V, U_DELTA1, U_DELTA2, U_DELTA3, U_THROTTLE, control_model
from sitl.link import framing, hil
from sitl.link.hil import M_FX, M_FZ, M_H, M_PITCH, M_Q, M_VD, M_VE, M_VN
from sitl.scenario import Scenario, command_at


@njit(cache=True)
def autopilot_compute(kind: int, pc: np.ndarray, s_est: np.ndarray, s_ctrl: np.ndarray,
                      m: np.ndarray, h_cmd: float, u_fixed: np.ndarray, cmap: np.ndarray,
                      period_s: float, ring: np.ndarray, pos: int, n_pred: int):
    """(estimator state, controller state, outputs, 16 controls) for one wire measurement.

    With ``n_pred`` > 0 the controller flies on the estimate predicted ``n_pred`` periods
    ahead over the elevators held in ``ring`` (:func:`autopilot.predictor.predict`; the ESO
    law's disturbance estimates are held over the horizon when PRED_USE_DHAT is 1).
    """
    s_est, est = estimate(pc, s_est, m, period_s)
    if n_pred > 0:
        d_mu = 0.0
        d_q = 0.0
        if kind == 0 and pc[O_LINK + P_USE_DHAT] >= 0.5:
            d_mu = s_ctrl[eso_backstepping.S_ESO_MU + DHAT]
            d_q = s_ctrl[eso_backstepping.S_ESO_Q + DHAT]
        est = predict(pc[O_NOM:O_LINK], est, ring, pos, n_pred, period_s, d_mu, d_q)
    s_ctrl, out = controller_step(kind, pc, s_ctrl, est, h_cmd, period_s)
    cmd = np.empty(4)
    cmd[U_DELTA1] = out[sig.DELTA1]
    cmd[U_DELTA2] = u_fixed[0]        # u_fixed: [δ2LR, δ3, throttle], the scenario's fixed effectors
    cmd[U_DELTA3] = u_fixed[1]
    cmd[U_THROTTLE] = u_fixed[2]
    return s_est, s_ctrl, out, hil.actuators_to_controls(cmd, cmap)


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
                    period_s: float, ring: np.ndarray, pos: int, n_pred: int):
    """:func:`autopilot_compute` and the numerical guard: (…, controls, fault code).

    The elevator in ``out`` is clamped to the effector limit of the channel map (the
    controls already are, by :func:`sitl.hil.actuators_to_controls`).
    """
    s_est, s_ctrl, out, controls = autopilot_compute(kind, pc, s_est, s_ctrl, m, h_cmd, u_fixed,
                                                     cmap, period_s, ring, pos, n_pred)
    fault = numeric_fault(s_est, s_ctrl, out, m)
    lim = cmap[hil.CM_ELEVATOR_LIM]
    if abs(out[sig.DELTA1]) > lim:
        out[sig.DELTA1] = min(max(out[sig.DELTA1], -lim), lim)
    return s_est, s_ctrl, out, controls, fault


@njit(cache=True)
def autopilot_step(kind: int, pc: np.ndarray, s_est: np.ndarray, s_ctrl: np.ndarray, v: np.ndarray,
                   t: float, cmds: np.ndarray, h0: float, h_cmd_override: float, u_fixed: np.ndarray,
                   cmap: np.ndarray, period_s: float, buf: np.ndarray, time_usec: int, seq: int,
                   wire: np.ndarray, ring: np.ndarray, pos: int, n_pred: int):
    """One control step from HIL_STATE wire fields ``v`` (float64[16], wire order) to the
    framed reply, in one compiled call (the hot path): :func:`sitl.hil.wire_to_measurement`,
    :func:`command_at` (``h_cmd_override`` NaN: the schedule), :func:`guarded_compute` and
    :func:`sitl.hil.controls_frame_into` (``wire`` = [mode, flags, sysid, compid]).
    ``t`` [s] is the time the command schedule is read at (the state's time plus the
    predicted horizon). Returns (outputs, reply length, fault code).

    The new estimator and controller states and the reply are written into ``s_est``,
    ``s_ctrl`` and ``buf`` in place: output arguments, against the house style, because
    boxing fresh arrays per step is a measurable share of the step (sitl/flight/bench.py). On a
    fault the caller re-initialises both states and frames the held output instead
    (:meth:`AutopilotCore._on_fault`).
    """
    m = hil.wire_to_measurement(v[2], v[5], v[9], v[10], v[11], v[12], v[13], v[15])
    h_cmd = command_at(cmds, t, h0) if math.isnan(h_cmd_override) else h_cmd_override
    s_e, s_c, out, controls, fault = guarded_compute(kind, pc, s_est, s_ctrl, m, h_cmd, u_fixed,
                                                     cmap, period_s, ring, pos, n_pred)
    s_est[:] = s_e
    s_ctrl[:] = s_c
    n = hil.controls_frame_into(buf, time_usec, controls, wire[0], wire[1], seq, wire[2], wire[3])
    return out, n, fault


@njit(cache=True)
def autopilot_sensor_step(kind: int, pc: np.ndarray, s_ins: np.ndarray, s_est: np.ndarray,
                          s_ctrl: np.ndarray, imu: np.ndarray, t: float, cmds: np.ndarray, h0: float,
                          h_cmd_override: float, u_fixed: np.ndarray, cmap: np.ndarray, period_s: float,
                          buf: np.ndarray, time_usec: int, seq: int, wire: np.ndarray, ring: np.ndarray,
                          pos: int, n_pred: int):
    """:func:`autopilot_step` from a HIL_SENSOR sample ``imu`` (decoded, sitl.hil IMU_*):
    the INS (:func:`autopilot.ins.ins_imu`) makes the measurement the estimator takes from
    HIL_STATE in state mode, then the same guarded step and reply. ``s_ins`` is written in
    place too; a non-finite INS state is a NON_FINITE fault."""
    s_i, m = ins.ins_imu(pc[O_INS:N_FLAT], s_ins, imu, pc[O_EST + P_G], pc[O_NOM + P_V], period_s)
    h_cmd = command_at(cmds, t, h0) if math.isnan(h_cmd_override) else h_cmd_override
    s_e, s_c, out, controls, fault = guarded_compute(kind, pc, s_est, s_ctrl, m, h_cmd, u_fixed,
                                                     cmap, period_s, ring, pos, n_pred)
    if fault == 0:
        for i in range(ins.N_X):
            if not math.isfinite(s_i[i]):
                fault = 1
    s_ins[:] = s_i
    s_est[:] = s_e
    s_ctrl[:] = s_c
    n = hil.controls_frame_into(buf, time_usec, controls, wire[0], wire[1], seq, wire[2], wire[3])
    return out, n, fault


#: Where each controller (by ControllerKind value) keeps its reference filter [h_d, ḣ_d] and
#: the command of its previous step.
REF_SLOTS = {0: (eso_backstepping.S_REF, eso_backstepping.S_CMD_PREV), 1: (acfb.S_REF, acfb.S_CMD_PREV),
             2: (pid.S_REF, pid.S_CMD_PREV)}


@njit(cache=True)
def reference_lead(ref_zoh: np.ndarray, s_ctrl: np.ndarray, i_ref: int, i_cmd: int, n: int) -> None:
    """Step the controller's reference filter n periods ahead on its current command (in
    place): the filter is time-invariant, so from then on it gives h_d(t + n T), the
    reference the predicted state at t + n T is to meet."""
    for _ in range(n):
        s_ctrl[i_ref:i_ref + 2] = reference_step(ref_zoh, s_ctrl[i_ref:i_ref + 2], s_ctrl[i_cmd])


#: Where a controller's observer reads the elevator held over the last period (the ESO of
#: Eq. (27) takes φ4 δ as a known input). While the output is held or fading, the elevator
#: actually sent goes there (back-calculation): otherwise the ESO books the difference
#: between its law's δ and the applied one as disturbance, fights the fade, and the
#: recovery from a 1 s outage diverges (measured). The comparators have no such input.
APPLIED_ELEVATOR_SLOT = {0: eso_backstepping.S_DELTA_PREV}


def trim_elevator_rad(sc: Scenario) -> float:
    """δ1LR of the nominal model in level flight at the scenario's initial α, q = 0 (q̇ = 0 in Eq. (2))."""
    _, _, f_q, phi4 = control_model(sc.nominal.to_array(), 0.0, sc.alpha0_rad, 0.0)
    return -f_q / phi4


class Snapshot(NamedTuple):
    """What a ground station may see of an :class:`AutopilotCore` between two control steps
    (read-only, built by :meth:`AutopilotCore.snapshot` from the core's own state)."""

    time_usec: int                 # sim time of the last control step [µs]; -1 before the first
    steps: int                     # control steps taken
    state: tuple | None            # the last HIL_STATE answered (sensors mode: the INS estimate as
                                   # one): its 16 fields in wire units and
                                   # declaration order (time_usec, roll..yawspeed [rad, rad/s],
                                   # lat, lon [degE7], alt [mm], vx..vz [cm/s], xacc..zacc [mG])
    out: tuple | None              # last controller output row (autopilot.signals order)
    controls: tuple                # the 16 normalised controls of the last reply (float32 values)
    channels: tuple                # controls[] index of (δ1LR, δ2LR, δ3, throttle)
    h_cmd_m: float                 # altitude command in force (schedule or ground station) [m]
    eso_err: tuple | None          # (μ − μ̂ [rad], q − q̂ [rad/s]) of the ESO law, else None
    hil_silent_s: float            # shell clock since the last HIL_STATE [s] (inf before, or no now)
    stale: bool                    # the stale-stream failsafe is in force (:meth:`AutopilotCore.handle_timer`)
    kind: int                      # ControllerKind flying
    hil_rejected: int              # HIL datagrams refused


_NO_CONTROLS = (0.0,) * 16


class AutopilotCore:
    """Estimator + selected controller behind the HIL wire contract, no I/O."""

    def __init__(self, params: ControllerParams, sc: Scenario, sysid: int = hil.AUTOPILOT_SYSID,
                 compid: int = hil.AUTOPILOT_COMPID, sim_sysid: int = hil.SIM_SYSID,
                 channel_map: hil.ChannelMap | None = None, lockstep: bool = True,
                 sim_compid: int = hil.SIM_COMPID, stale_timeout_s: float = 0.5,
                 reinit_gap_s: float = 0.25, recovery_s: float = 2.0, engage_hold_s: float = 0.02,
                 engage_fade_s: float = 0.1, timesync_rate_hz: float = TIMESYNC_RATE_HZ,
                 protocol: hil.Protocol | str = hil.Protocol.STATE) -> None:
        """``protocol``: what the link carries (:class:`sitl.hil.Protocol`; sensors: each
        HIL_SENSOR is answered through the INS, each HIL_GPS goes into it unanswered);
        ``stale_timeout_s`` [s of the shell's clock]: no new state for this long → stale;
        ``reinit_gap_s`` [s of simulation time]: a longer jump in time_usec re-initialises;
        ``recovery_s`` [s of simulation time]: fade from the held output to the law's (2 s: the
        ESO law recovers from a 3 s outage in the paper scenario, 0.5 s only from 1 s);
        ``engage_hold_s`` [s of simulation time]: real time, on the first state and after each
        re-initialisation, trim (or the held output) is kept this long while the observers and
        differentiators converge, before the fade to the law's output begins; ``engage_fade_s``
        [s]: the fade at engagement (first state), shorter than a recovery's: the reference
        filter starts with the law, and a long fade leaves the aircraft behind it;
        ``timesync_rate_hz``: TIMESYNC requests per second in real time (0: none)."""
        if not (stale_timeout_s > 0 and reinit_gap_s > 0 and recovery_s >= 0 and engage_hold_s >= 0):
            raise ValueError("stale_timeout_s and reinit_gap_s must be > 0, recovery_s and engage_hold_s >= 0")
        #: The constructor's options besides params and scenario: with them a replay
        #: (:mod:`sitl.flight.replay`) builds the same core again.
        self.options = {"sysid": sysid, "compid": compid, "sim_sysid": sim_sysid, "sim_compid": sim_compid,
                        "channel_map": channel_map or hil.ChannelMap(), "lockstep": lockstep,
                        "stale_timeout_s": stale_timeout_s, "reinit_gap_s": reinit_gap_s,
                        "recovery_s": recovery_s, "engage_hold_s": engage_hold_s,
                        "engage_fade_s": engage_fade_s, "timesync_rate_hz": timesync_rate_hz,
                        "protocol": hil.Protocol(protocol).value}
        self.protocol = hil.Protocol(protocol)
        self.sensors = self.protocol is hil.Protocol.SENSORS
        #: The sample message of the link, and the other protocol's (ignored and counted).
        self.stream_name = "HIL_SENSOR" if self.sensors else "HIL_STATE"
        self._foreign = ({hil.HIL_STATE.msgid: "HIL_STATE"} if self.sensors else
                         {hil.HIL_SENSOR.msgid: "HIL_SENSOR", hil.HIL_GPS.msgid: "HIL_GPS"})
        self.ignored: Counter = Counter()      # messages of the other protocol, by name
        self.s_ins = np.zeros(ins.N_STATE)
        self.gps_fixes = 0                     # HIL_GPS fused
        self._gps_time_usec = -1
        self._gps_last: np.ndarray | None = None
        self.period_us = sc.period_us
        self.period_s = sc.period_us * 1e-6
        self.lockstep = lockstep
        self.delay_s = 0.0                     # loop delay predicted over [s of sim time]
        self.n_pred = 0                        # ... in periods
        self._lead_pending = 0                 # periods the reference filter is still to lead by
        self.beyond_delay_margin = False
        self.link = LinkMonitor(timesync_rate_hz)
        self._delay_candidate: tuple[int, int] = (0, 0)   # (n, answers in a row that asked for it)
        self._out: list[bytes] = []            # frames for the shell to send besides replies
        self._ring = np.zeros(RING)            # elevator sent per state [rad] (the predictor's input)
        self._pos = 0
        self._v_last: np.ndarray | None = None  # wire fields of the last state answered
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
        self._fade_steps = self.recovery_steps
        self._hold_left = 0
        self.engage_hold_steps = 0 if lockstep else int(round(engage_hold_s / self.period_s))
        self.engage_fade_steps = int(round(engage_fade_s / self.period_s))
        self.gap_steps = 0                     # states stepped through (interpolated) over gaps

    def set_params(self, params: ControllerParams) -> None:
        """Take new parameters; they apply from the next control step."""
        self.params = params
        self.kind = int(params.kind)
        self.pc = params.flatten(self.period_s)
        self._set_delay(self._configured_delay_s())

    def _configured_delay_s(self) -> float:
        """Loop delay [s]: none in lockstep (each reply flies its own period); else
        LINK_DELAY_MS, or the measured one (-1, the default; 0 before the first TIMESYNC)."""
        if self.lockstep:
            return 0.0
        if self.params.link.delay_ms >= 0.0:
            return self.params.link.delay_ms * 1e-3
        measured = self.link.loop_delay_s(self.period_s)
        return self.delay_s if measured is None else measured

    def _set_delay(self, delay_s: float) -> None:
        """Predict over ``delay_s`` (:mod:`autopilot.predictor`; the law's gains are not
        retuned) and say so past the delay margin; the reference filter is stepped ahead by
        the periods the horizon grew."""
        n = delay_periods(delay_s, self.period_s)
        self._lead_pending = max(self._lead_pending + n - self.n_pred, 0)
        self.n_pred = n
        self.delay_s = self.n_pred * self.period_s
        margin = delay_margin_s(self.params)
        if self.delay_s >= margin and not self.beyond_delay_margin:
            self._event(f"loop delay {self.delay_s * 1e3:.0f} ms is beyond the predictor's margin "
                        f"{margin * 1e3:.0f} ms (1 / (PRED_UNCERT x fastest ESO bandwidth)): the law may not hold")
        self.beyond_delay_margin = self.delay_s >= margin

    def datagrams_to_send(self) -> list[bytes]:
        """Frames for the simulator other than the replies (TIMESYNC requests); drains."""
        out, self._out = self._out, []
        return out

    def _on_timesync(self, v: np.ndarray, now: float | None) -> None:
        """A TIMESYNC answer: measure; in automatic mode change the horizon once the median
        of at least 5 answers has asked for the same one 3 answers in a row (one late answer,
        or the first ones of a process still starting, do not move it)."""
        if now is None or not self.link.on_answer(v[0], v[1], now):
            return
        if self.lockstep or self.params.link.delay_ms >= 0.0:
            return
        n = delay_periods(self._configured_delay_s(), self.period_s)
        seen = self._delay_candidate[1] + 1 if self._delay_candidate[0] == n else 1
        self._delay_candidate = (n, seen)
        if n != self.n_pred and seen >= 3 and len(self.link.rtt_s) >= 5:
            self._set_delay(n * self.period_s)
            self._event(f"loop delay {self.delay_s * 1e3:.0f} ms (TIMESYNC round trip "
                        f"{self.link.rtt_s[-1] * 1e3:.2f} ms): predicting {self.n_pred} periods ahead")

    def receive(self, data: bytes, now: float | None = None) -> bytes | None:
        """Take one datagram; return the HIL_ACTUATOR_CONTROLS reply to a new (or repeated) state.

        ``now`` [s, the shell's monotonic clock] arms the stale-stream failsafe. Checks, in
        order, each refusal counted under its Drop kind: framing, message (HIL_STATE; a
        heartbeat is ignored uncounted), source (system and component id), content
        (:func:`sitl.hil.check_state`), time (backwards: STALE_TIME). Never raises.
        """
        if self.sensors:
            return self._receive_sensors(data, now)
        code, time_usec, v = hil.decode_state(data, self.sim_sysid, self.sim_compid)
        if code:
            return self._not_a_sample(code, data, v, now)
        return self._on_sample(time_usec, v, now)

    def _receive_sensors(self, data: bytes, now: float | None) -> bytes | None:
        """Sensors mode: a HIL_SENSOR is a sample (answered, as a state is); a HIL_GPS goes
        into the INS unanswered; a reset bit after the first sample re-initialises."""
        code, msgid, time_usec, v = hil.decode_sensor_frame(data, self.sim_sysid, self.sim_compid)
        if code:
            return self._not_a_sample(code, data, v, now)
        if msgid == hil.HIL_GPS.msgid:
            self.last_drop = None
            self._on_gps(int(time_usec), v)
            return None
        reset = bool(int(v[hil.IMU_FIELDS]) & hil.UPDATED_RESET) and self.last_time_usec >= 0
        return self._on_sample(time_usec, v, now, reset and time_usec != self.last_time_usec)

    def _not_a_sample(self, code: int, data: bytes, v: np.ndarray, now: float | None) -> None:
        """A heartbeat, a TIMESYNC, the other protocol's message (ignored and counted, as PX4
        ignores HIL_STATE in HITL) or a refusal."""
        if code in (hil.HEARTBEAT_CODE, hil.TIMESYNC_CODE):
            self.last_drop = None
            if code == hil.TIMESYNC_CODE:
                self._on_timesync(v, now)
            return None
        if code == hil.C_UNKNOWN_MSG:
            name = self._foreign.get(framing.msgid_of(data))
            if name is not None:
                self.ignored[name] += 1
                self.last_drop = None
                return None
        return self._refuse(hil.DROP_OF_CODE[code])

    def _on_gps(self, time_usec: int, v: np.ndarray) -> None:
        """A HIL_GPS fix: fused into the INS once it has a sample (a fix repeated or older than
        the last one fused is ignored)."""
        if time_usec <= self._gps_time_usec or self.s_ins[ins.S_INIT] == 0.0:
            self.ignored["HIL_GPS"] += 1
            return
        self._gps_time_usec = time_usec
        self._gps_last = v
        self.s_ins = ins.ins_gps(self.pc[O_INS:N_FLAT], self.s_ins, v, self.period_s)
        self.gps_fixes += 1

    def _on_sample(self, time_usec: int, v: np.ndarray, now: float | None, reset: bool = False) -> bytes | None:
        """A sound HIL_STATE (state mode) or HIL_SENSOR (sensors mode) at ``time_usec``: the
        time checks, failsafes and one control step (:meth:`receive`). ``reset``: the
        simulator re-initialised its sensors (taken even if time went back)."""
        self.last_drop = None
        if time_usec == self.last_time_usec:
            self.repeats += 1
            self._alive(now, time_usec)
            return self.last_reply
        if time_usec < self.last_time_usec and not reset:
            return self._refuse(hil.Drop.STALE_TIME)
        was_stale = self._alive(now, time_usec)
        if now is not None and not self.lockstep:
            self.link.on_state(time_usec, now)
            ts1 = self.link.request_due(now)
            if ts1 is not None:
                self._out.append(hil.encode_timesync(0, ts1, self.seq, self.sysid, self.compid))
        gap_us = time_usec - self.last_time_usec
        if self.last_time_usec < 0:
            if time_usec > self.reinit_gap_us:     # joining a flight in progress
                self._reinit(self.trim_delta_rad, f"joined the flight at time_usec={time_usec}")
            elif not self.lockstep:                # engage: hold trim while the observers converge
                self._reinit(self.trim_delta_rad, "engaging", count=False, fade_steps=self.engage_fade_steps)
        elif reset:
            held = self.delta_out_rad if self.delta_out_rad is not None else self.trim_delta_rad
            self._reinit(held, f"sensors reset at time_usec={time_usec}")
        elif (was_stale and not self.lockstep) or gap_us > self.reinit_gap_us:
            held = self.delta_out_rad if self.delta_out_rad is not None else self.trim_delta_rad
            self._reinit(held, f"states resumed at time_usec={time_usec} (gap {gap_us * 1e-6:.3f} s)")
        elif gap_us > self.period_us:
            self._fly_gap(v, int(round(gap_us / self.period_us)))
        self._v_last = v
        out, n, fault = self._step(v, time_usec)
        controls = None
        if fault:
            out, controls = self._on_fault(Fault(fault), out, time_usec)
        elif self._fade_left or self._hold_left:
            controls = self._fade(out)
        if self.fault:
            out[sig.FAULT] = float(self.fault)
        self.delta_out_rad = float(out[sig.DELTA1])
        self._sent(self.delta_out_rad)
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
            self._event(f"{self.stream_name} stream back at time_usec={time_usec}")
        return was

    def _event(self, line: str) -> None:
        if len(self._events) < MAX_PENDING_EVENTS:
            self._events.append(line)

    def _reinit(self, held_rad: float, why: str, count: bool = True, fade_steps: int | None = None,
                reset_ins: bool = True) -> None:
        """Estimator, observers and differentiators (sensors mode: and the INS, unless
        ``reset_ins`` is False) restart from the next measurement;
        the elevator is held at ``held_rad`` for ``engage_hold_steps`` (real time), then fades
        to the law's output. The predictor's record says ``held_rad`` has been held."""
        self.s_est = np.zeros(N_EST_STATE)
        self.s_ctrl = np.zeros(N_CTRL_STATE)
        if reset_ins:
            self.s_ins = np.zeros(ins.N_STATE)
        self._applied(held_rad)
        self._ring[:] = held_rad
        if count:
            self.reinits += 1
        self._fade_from = held_rad
        self._hold_left = self.engage_hold_steps
        self._lead_pending = self.n_pred       # the reference restarts at rest at the next step
        self._fade_steps = self.recovery_steps if fade_steps is None else fade_steps
        self._fade_left = self._fade_steps
        self._event(f"{why}: estimator, observers and differentiators re-initialised from the "
                    f"measured state; elevator held at {math.degrees(held_rad):.2f} deg for "
                    f"{self.engage_hold_steps} steps, then fades to the law's over {self._fade_steps}")

    def _step(self, v: np.ndarray, time_usec: int):
        """One compiled control step at the state with wire fields ``v``. With a predicted
        horizon the reference leads by it as the state does: the command is read at its end,
        and the filter is stepped ahead (:func:`reference_lead`) once it has started."""
        h_override = math.nan if self.h_cmd_override is None else self.h_cmd_override
        if self.sensors:
            res = autopilot_sensor_step(
                self.kind, self.pc, self.s_ins, self.s_est, self.s_ctrl, v, time_usec * 1e-6 + self.delay_s,
                self.cmds, self.h0, h_override, self.u_fixed, self.cmap, self.period_s, self._buf, time_usec,
                self.seq, self._wire, self._ring, self._pos, self.n_pred)
        else:
            res = autopilot_step(
                self.kind, self.pc, self.s_est, self.s_ctrl, v, time_usec * 1e-6 + self.delay_s, self.cmds,
                self.h0, h_override, self.u_fixed, self.cmap, self.period_s, self._buf, time_usec, self.seq,
                self._wire, self._ring, self._pos, self.n_pred)
        if self._lead_pending and not res[2]:
            i_ref, i_cmd = REF_SLOTS[self.kind]
            reference_lead(self.pc[O_REFZ:O_REFZ + 6], self.s_ctrl, i_ref, i_cmd, self._lead_pending)
            self._lead_pending = 0
        return res

    def _sent(self, delta_rad: float) -> None:
        """Book the elevator the simulator will hold from this state on (predictor input)."""
        self._ring[self._pos % RING] = delta_rad
        self._pos += 1

    def _fly_gap(self, v: np.ndarray, m: int) -> None:
        """States lost (real time): step the estimator, observers, differentiators, reference
        and predictor through the m − 1 missing periods on the wire fields interpolated between
        the last state and this one, with the elevator the simulator held (nothing is sent), so
        every block advances over the real elapsed time in its own period and the law's
        output does not jump when states resume. A fault on the way re-initialises instead."""
        v0 = self._v_last
        held = self.delta_out_rad if self.delta_out_rad is not None else self.trim_delta_rad
        for j in range(1, m):
            vj = v0 + (v - v0) * (j / m)
            if self.sensors:     # an interpolated sample is no barometer reading
                vj[hil.IMU_FIELDS] = hil.UPDATED_ACCEL | hil.UPDATED_GYRO
            _, _, fault = self._step(vj, self.last_time_usec + j * self.period_us)
            if fault:
                self._reinit(held, f"fault {Fault(fault).name} while stepping over a gap of {m} periods")
                return
            self._applied(held)
            self._sent(held)
            self.gap_steps += 1

    def _cmd_controls(self, delta_rad: float) -> np.ndarray:
        cmd = np.array([delta_rad, self.u_fixed[0], self.u_fixed[1], self.u_fixed[2]])
        return hil.actuators_to_controls(cmd, self.cmap)

    def _fade(self, out: np.ndarray) -> np.ndarray:
        """Bumpless transfer: δ = δ_law + w (δ_held − δ_law), w = 1 while held, then
        n_left / n falling to 1/n."""
        if self._hold_left:
            self._hold_left -= 1
            w = 1.0
        else:
            w = self._fade_left / self._fade_steps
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
        lim = self.cmap[hil.CM_ELEVATOR_LIM]
        held = min(max(held, -lim), lim)
        prev = self.rows[-1] if self.rows else np.zeros(sig.N_OUT)
        out = np.where(np.isfinite(out), out, prev)   # telemetry: no NaN rows
        out[sig.DELTA1] = held
        self._reinit(held, f"fault {fault.name}", reset_ins=not np.all(np.isfinite(self.s_ins[:ins.N_X])))
        return out, self._cmd_controls(held)

    def snapshot(self, now: float | None = None) -> Snapshot:
        """The :class:`Snapshot` at ``now`` [s, the shell's clock; None: silence unknown].

        Cheap (a few µs, no frame decoded): it is taken per ground-station event and per
        stream tick, never per control step. The controls are those of the last reply
        (:meth:`_cmd_controls` of the elevator it carried), not a stale-stream trim frame."""
        t_us = int(self.last_time_usec)
        h_cmd = self.h_cmd_override if self.h_cmd_override is not None else \
            float(command_at(self.cmds, max(t_us, 0) * 1e-6, self.h0))
        silent = math.inf if now is None or self.last_rx_s is None else now - self.last_rx_s
        rejected = sum(self.rejected.values())
        cmap = self.cmap
        channels = tuple(int(cmap[c]) for c in (hil.CM_ELEVATOR, hil.CM_TAILERON, hil.CM_RUDDER, hil.CM_THROTTLE))
        if not self.rows or self._v_last is None:
            return Snapshot(-1, 0, None, None, _NO_CONTROLS, channels, h_cmd, None, silent, self.stale,
                            self.kind, rejected)
        state = self._ins_state_fields(t_us) if self.sensors else \
            (t_us, *self._v_last.tolist()[1:7], *[int(x) for x in self._v_last.tolist()[7:16]])
        row = self.rows[-1]
        err = None
        if self.kind == ControllerKind.ESO:
            s = self.s_ctrl
            err = (float(s[eso_backstepping.S_MU_PREV] - s[eso_backstepping.S_ESO_MU + XHAT]),
                   float(s[eso_backstepping.S_Q_PREV] - s[eso_backstepping.S_ESO_Q + XHAT]))
        return Snapshot(t_us, len(self.rows), state, tuple(row.tolist()),
                        tuple(self._cmd_controls(row[sig.DELTA1]).tolist()), channels, h_cmd, err, silent,
                        self.stale, self.kind, rejected)

    def _ins_state_fields(self, t_us: int) -> tuple:
        """Sensors mode: the INS estimate as the 16 HIL_STATE fields of :class:`Snapshot`
        (wings level; lat/lon of the last fix, 0 before one)."""
        m = ins.measurement(self.s_ins)
        g = self._gps_last
        lat, lon = (0.0, 0.0) if g is None else (g[hil.GPS_LAT_DEG], g[hil.GPS_LON_DEG])
        return hil.state_fields(t_us, 0.0, m[M_PITCH], self.s_ins[ins.S_PSI], 0.0, m[M_Q], 0.0, lat, lon,
                                m[M_H], m[M_VN], m[M_VE], m[M_VD], m[M_FX], 0.0, m[M_FZ])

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
            self._event(f"no new {self.stream_name} for {now - self.last_rx_s:.2f} s after "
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
                "trim_elevator_rad": self.trim_delta_rad, "gap_steps": self.gap_steps,
                "protocol": self.protocol.value, "ignored": dict(self.ignored), "gps_fixes": self.gps_fixes}

    def link_report(self) -> dict:
        """The loop delay flown with and what the link measured (:mod:`autopilot.link_monitor`)."""
        return {"delay_ms": self.delay_s * 1e3, "predicted_periods": self.n_pred,
                "configured_delay_ms": self.params.link.delay_ms,
                "delay_margin_ms": delay_margin_s(self.params) * 1e3,
                "beyond_delay_margin": self.beyond_delay_margin} | self.link.report()

    def history(self) -> np.ndarray:
        return np.array(self.rows) if self.rows else np.zeros((0, sig.N_OUT))
