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

The compiled step is the flying law's :mod:`autopilot.kernels` (:func:`autopilot.law_kernels.kernels_for`;
its law-independent parts :mod:`autopilot.control_step`); the state is in named objects (:mod:`autopilot.core_state`):
``core.estimator``, ``core.law``, ``core.predictor``, ``core.link`` (the link monitor), ``core.failsafe`` and
(sensors mode) ``core.health`` (:mod:`autopilot.sensor_health`); older names are read-only views.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

from autopilot import ins, rejoin
from autopilot import signals as sig
from autopilot.control_step import Fault, effector_controls, reference_lead, trim_elevator_rad
from autopilot.controller import O_INS, O_LAW, O_REFZ, ControllerParams, state_size
from autopilot.core_state import EstimatorState, FailsafeState, LawState, PredictorState, Snapshot, VehicleState
from autopilot.estimator import N_STATE as N_EST_STATE
from autopilot.law_kernels import kernels_for
from autopilot.link_monitor import TIMESYNC_RATE_HZ, LinkMonitor
from autopilot.predictor import RING, delay_margin_s, delay_periods
from autopilot.sensor_health import SensorHealth
from sitl.kernel_entry import entry_point
from sitl.link import framing, hil, sign_kernel
from sitl.scenario import Scenario, command_at

#: Failsafe event lines kept for the shell between two :meth:`AutopilotCore.pop_events`.
MAX_PENDING_EVENTS = 100

_NO_CONTROLS = (0.0,) * 16


def _view(group: str, name: str) -> property:
    """Read access to ``core.<group>.<name>`` as ``core.<name>`` (its name before issue 23)."""
    return property(lambda self: getattr(getattr(self, group), name), doc=f"``{group}.{name}`` (read-only)")


class AutopilotCore:
    """Estimator + selected controller behind the HIL wire contract, no I/O."""

    def __init__(self, params: ControllerParams, sc: Scenario, sysid: int = hil.AUTOPILOT_SYSID,
                 compid: int = hil.AUTOPILOT_COMPID, sim_sysid: int = hil.SIM_SYSID,
                 channel_map: hil.ChannelMap | None = None, lockstep: bool = True,
                 sim_compid: int = hil.SIM_COMPID, stale_timeout_s: float = 0.5,
                 reinit_gap_s: float = 0.25, recovery_s: float = 2.0, engage_hold_s: float = 0.02,
                 engage_fade_s: float = 0.1, timesync_rate_hz: float = TIMESYNC_RATE_HZ,
                 protocol: hil.Protocol | str = hil.Protocol.STATE, signed: bool = False) -> None:
        """``protocol``: what the link carries (:class:`sitl.hil.Protocol`; sensors: each
        HIL_SENSOR is answered through the INS, each HIL_GPS goes into it unanswered);
        ``signed``: the link is signed (frames taken and framed signed; its guard checks and fills the blocks);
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
                        "protocol": hil.Protocol(protocol).value, "signed": signed}
        self.protocol = hil.Protocol(protocol)
        self.sensors = self.protocol is hil.Protocol.SENSORS
        #: The sample message of the link, and the other protocol's (ignored and counted).
        self.stream_name = "HIL_SENSOR" if self.sensors else "HIL_STATE"
        self._foreign = ({hil.HIL_STATE.msgid: "HIL_STATE"} if self.sensors else
                         {hil.HIL_SENSOR.msgid: "HIL_SENSOR", hil.HIL_GPS.msgid: "HIL_GPS"})
        self.ignored: Counter = Counter()      # messages of the other protocol, by name
        self.health = SensorHealth() if self.sensors else None   # what the INS notices of failed sensors
        self.period_us = sc.period_us
        self.period_s = sc.period_us * 1e-6
        self.lockstep = lockstep
        # the wire: ids, flags, the reply buffer the compiled step frames into, counters
        self.cmap = (channel_map or hil.ChannelMap()).to_array()
        self.sysid, self.compid, self.sim_sysid, self.sim_compid = sysid, compid, sim_sysid, sim_compid
        self.flags, self.signed = hil.FLAG_LOCKSTEP if lockstep else 0, signed
        # the reply's framing, then the signing words its kernel signs it with once the HIL
        # link's guard has given them a key (signing_words; none: the guard fills the block)
        self._wire = np.concatenate([np.array([hil.MODE_ARMED_HIL, self.flags, sysid, compid,
                                               hil.IFLAG_SIGNED * signed], np.int64), sign_kernel.sig_words(None)])
        self._buf = np.empty(hil.FRAME_MAX, np.uint8)
        self._out: list[bytes] = []            # frames for the shell to send besides replies
        self.seq = 0
        self.last_time_usec = -1
        self.last_reply = b""
        # the history: rows not yet taken by the shell (:meth:`take_rows`) and their times
        self.rows: list[np.ndarray] = []
        self.times_us: list[int] = []
        self.rows_taken = 0        # rows handed to the shell (streamed to disk) before rows[0]
        self.rejected: Counter = Counter()
        self.last_drop: hil.Drop | None = None   # kind of the last datagram refused (for logging)
        # the state, in named objects (autopilot.core_state)
        self.link = LinkMonitor(timesync_rate_hz)
        self.estimator = EstimatorState()
        self.predictor = PredictorState()
        recovery_steps = int(round(recovery_s / self.period_s))
        self.failsafe = FailsafeState(
            stale_timeout_s=stale_timeout_s, reinit_gap_us=int(round(reinit_gap_s * 1e6)),
            recovery_steps=recovery_steps, fade_steps=recovery_steps,
            engage_hold_steps=0 if lockstep else int(round(engage_hold_s / self.period_s)),
            engage_fade_steps=int(round(engage_fade_s / self.period_s)), trim_delta_rad=trim_elevator_rad(sc))
        law = params.flying_law()
        self.law = LawState(params, params.kind_value, params.flatten(self.period_s), sc.command_array(), sc.h0_m,
                            np.array([sc.delta2_rad, sc.delta3_rad, sc.throttle]), law, kernels_for(law),
                            np.zeros(state_size(params)))
        # the hot kernels: through numba's dispatcher until their first call has typed them,
        # then their entry points (sitl.kernel_entry); the step's as (law kernels, entry point)
        self._decode_state, self._decode_sensor, self._hot = hil.decode_state, hil.decode_sensor_frame, None
        self._decode_bound = False
        # signed: the reply its step kernel framed and signed last, until the guard sent it
        # (sitl.link.hil_link.HilLinkGuard.is_fresh)
        self.kernel_frame: list = [None] if signed else None
        self._set_delay(self._configured_delay_s())

    # read views into the state objects, under the names the harness, the shell and the tests read
    params, kind, pc, s_ctrl, cmds, h0, u_fixed, h_cmd_override = (
        _view("law", n) for n in ("params", "kind", "pc", "s_ctrl", "cmds", "h0", "u_fixed", "h_cmd_override"))
    s_est, s_ins, gps_fixes = (_view("estimator", n) for n in ("s_est", "s_ins", "gps_fixes"))
    delay_s, n_pred, _ring = (_view("predictor", n) for n in ("delay_s", "n_pred", "ring"))
    stale, stale_events, stale_timeout_s, reinit_gap_us, last_rx_s, reinits, repeats, gap_steps, fault, faults = (
        _view("failsafe", n) for n in ("stale", "stale_events", "stale_timeout_s", "reinit_gap_us", "last_rx_s",
                                       "reinits", "repeats", "gap_steps", "fault", "faults"))

    def set_params(self, params: ControllerParams) -> None:
        """Take new parameters; they apply from the next control step."""
        self.law.params = params
        self.law.kind = params.kind_value
        self.law.pc = params.flatten(self.period_s)
        law = params.flying_law()
        if law is not self.law.law:       # another law: its own kernels and state, from the next estimate
            self.law.law, self.law.kernels = law, kernels_for(law)
            self.law.s_ctrl = np.zeros(state_size(params))
        self._set_delay(self._configured_delay_s())

    def _configured_delay_s(self) -> float:
        """Loop delay [s]: none in lockstep (each reply flies its own period); else
        LINK_DELAY_MS, or the measured one (-1, the default; 0 before the first TIMESYNC)."""
        if self.lockstep:
            return 0.0
        if self.law.params.link.delay_ms >= 0.0:
            return self.law.params.link.delay_ms * 1e-3
        measured = self.link.loop_delay_s(self.period_s)
        return self.predictor.delay_s if measured is None else measured

    def _set_delay(self, delay_s: float) -> None:
        """Predict over ``delay_s`` (:mod:`autopilot.predictor`; the law's gains are not
        retuned) and say so past the delay margin; the reference filter is stepped ahead by
        the periods the horizon grew."""
        n = delay_periods(delay_s, self.period_s)
        self.predictor.lead_pending = max(self.predictor.lead_pending + n - self.predictor.n_pred, 0)
        self.predictor.n_pred = n
        self.predictor.delay_s = self.predictor.n_pred * self.period_s
        margin = delay_margin_s(self.law.params)
        if self.predictor.delay_s >= margin and not self.predictor.beyond_delay_margin:
            self._event(f"loop delay {self.predictor.delay_s * 1e3:.0f} ms is beyond the predictor's margin "
                        f"{margin * 1e3:.0f} ms (1 / (PRED_UNCERT x fastest ESO bandwidth)): the law may not hold")
        self.predictor.beyond_delay_margin = self.predictor.delay_s >= margin

    def set_altitude_target(self, alt_m: float | None) -> None:
        """Fly to ``alt_m`` [m] from the next control step on, instead of the scenario's
        schedule (None: the schedule again); a ground station's altitude target."""
        self.law.h_cmd_override = alt_m

    def signing_words(self) -> np.ndarray:
        """The signing words (a view) the reply's kernel signs with: for
        :meth:`sitl.link.hil_link.HilLinkGuard.attach_core` (a signed core only)."""
        return self._wire[-sign_kernel.SIG_WORDS:]

    def supersedable_time(self, data: bytes) -> int | None:
        """The time_usec of ``data`` if it is a sample a newer one of the same wake-up may
        supersede (a sound HIL_STATE; sensors mode: a HIL_SENSOR without the reset bit), else
        None: it is to be received in arrival order. A query with the core's own decode: it
        changes nothing, so a replay need not make it (the real-time shell's drain)."""
        if self.sensors:
            code, msgid, t_us, v = hil.decode_sensor_frame(data, self.sim_sysid, self.sim_compid, self.signed)
            if code != hil.OK or msgid != hil.HIL_SENSOR.msgid or int(v[hil.IMU_FIELDS]) & hil.UPDATED_RESET:
                return None
            return t_us
        code, t_us, _ = hil.decode_state(data, self.sim_sysid, self.sim_compid, self.signed)
        return t_us if code == hil.OK else None

    def to_simulator(self, frame: bytes) -> None:   # a forwarded MAV_CMD_INJECT_FAILURE
        self._out.append(frame)

    def datagrams_to_send(self) -> list[bytes]:
        """Frames for the simulator other than the replies (TIMESYNC requests, forwarded commands); drains."""
        out, self._out = self._out, []
        return out

    def _on_timesync(self, v: np.ndarray, now: float | None) -> None:
        """A TIMESYNC answer: measure; in automatic mode change the horizon once the median
        of at least 5 answers has asked for the same one 3 answers in a row (one late answer,
        or the first ones of a process still starting, do not move it)."""
        if now is None or not self.link.on_answer(v[0], v[1], now):
            return
        if self.lockstep or self.law.params.link.delay_ms >= 0.0:
            return
        n = delay_periods(self._configured_delay_s(), self.period_s)
        seen = self.predictor.delay_candidate[1] + 1 if self.predictor.delay_candidate[0] == n else 1
        self.predictor.delay_candidate = (n, seen)
        if n != self.predictor.n_pred and seen >= 3 and len(self.link.rtt_s) >= 5:
            self._set_delay(n * self.period_s)
            self._event(f"loop delay {self.predictor.delay_s * 1e3:.0f} ms (TIMESYNC round trip "
                        f"{self.link.rtt_s[-1] * 1e3:.2f} ms): predicting {self.predictor.n_pred} periods ahead")

    def receive(self, data: bytes, now: float | None = None) -> bytes | None:
        """Take one datagram; return the HIL_ACTUATOR_CONTROLS reply to a new (or repeated) state.

        ``now`` [s, the shell's monotonic clock] arms the stale-stream failsafe. Checks, in
        order, each refusal counted under its Drop kind: framing, message (HIL_STATE; a
        heartbeat is ignored uncounted), source (system and component id), content
        (:func:`sitl.hil.check_state`), time (backwards: STALE_TIME). Never raises.
        """
        if self.sensors:
            return self._receive_sensors(data, now)
        args = (data, self.sim_sysid, self.sim_compid, self.signed)
        code, time_usec, v = self._decode_state(*args)
        if not self._decode_bound:
            self._decode_bound, self._decode_state = True, entry_point(hil.decode_state, args)
        if code:
            return self._not_a_sample(code, data, v, now)
        return self._on_sample(time_usec, v, now)

    def _receive_sensors(self, data: bytes, now: float | None) -> bytes | None:
        """Sensors mode: a HIL_SENSOR is a sample (answered, as a state is); a HIL_GPS goes
        into the INS unanswered; a reset bit after the first sample re-initialises."""
        args = (data, self.sim_sysid, self.sim_compid, self.signed)
        code, msgid, time_usec, v = self._decode_sensor(*args)
        if not self._decode_bound:
            self._decode_bound, self._decode_sensor = True, entry_point(hil.decode_sensor_frame, args)
        if code:
            return self._not_a_sample(code, data, v, now)
        if msgid == hil.HIL_GPS.msgid:
            self.last_drop = None
            self._on_gps(int(time_usec), v)
            return None
        reset = bool(int(v[hil.IMU_FIELDS]) & hil.UPDATED_RESET) and self.last_time_usec >= 0
        v = self.health.on_sample(int(time_usec), v, self.estimator.s_ins, self.law.pc[O_INS:O_LAW])
        return self._on_sample(time_usec, v, now, reset and time_usec != self.last_time_usec)

    def _not_a_sample(self, code: int, data: bytes, v: np.ndarray, now: float | None) -> None:
        """A heartbeat, a TIMESYNC, the other protocol's message (ignored and counted, as PX4
        ignores HIL_STATE in HITL) or a refusal."""
        if code in (hil.HEARTBEAT_CODE, hil.TIMESYNC_CODE, hil.ACTUATORS_CODE):
            self.last_drop = None
            if code == hil.TIMESYNC_CODE:
                self._on_timesync(v, now)
            elif code == hil.ACTUATORS_CODE:
                self.failsafe.flown = (int(v[4]), float(v[0]))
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
        if time_usec <= self.estimator.gps_time_usec or self.estimator.s_ins[ins.S_INIT] == 0.0:
            self.ignored["HIL_GPS"] += 1
            return
        self.estimator.gps_time_usec = time_usec
        self.estimator.gps_last = v
        if not self.health.on_gps(time_usec, v, self.estimator.s_ins, self.law.pc[O_INS:O_LAW], self.period_s):
            return                                  # not fused: stuck, or beyond the innovation gate
        self.estimator.s_ins = ins.ins_gps(self.law.pc[O_INS:O_LAW], self.estimator.s_ins, v, self.period_s)
        self.estimator.gps_fixes += 1

    def _on_sample(self, time_usec: int, v: np.ndarray, now: float | None, reset: bool = False) -> bytes | None:
        """A sound HIL_STATE (state mode) or HIL_SENSOR (sensors mode) at ``time_usec``: the
        time checks, failsafes and one control step (:meth:`receive`). ``reset``: the
        simulator re-initialised its sensors (taken even if time went back)."""
        self.last_drop = None
        if time_usec == self.last_time_usec:
            self.failsafe.repeats += 1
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
            if time_usec > self.failsafe.reinit_gap_us:     # joining a flight in progress: on the
                flown = self.failsafe.flown_rad(time_usec)  # elevator flown if the simulator says it
                ref = rejoin.scheduled(self.law, self.period_us, time_usec)
                self._reinit(self.failsafe.trim_delta_rad if flown is None else flown,
                             f"joined the flight at time_usec={time_usec}", ref=ref,
                             fade_steps=None if flown is None else self.failsafe.engage_fade_steps)
            elif not self.lockstep:                # engage: hold trim while the observers converge
                self._reinit(self.failsafe.trim_delta_rad, "engaging", count=False,
                             fade_steps=self.failsafe.engage_fade_steps)
        elif reset:
            held = self.failsafe.held_rad()
            self._reinit(held, f"sensors reset at time_usec={time_usec}")
        elif (was_stale and not self.lockstep) or gap_us > self.failsafe.reinit_gap_us:
            ref = rejoin.resumed(self.law, round(gap_us / self.period_us) - 1)
            why = f"states resumed at time_usec={time_usec} (gap {gap_us * 1e-6:.3f} s)"
            flown = self.failsafe.flown_rad(time_usec)     # not the trim sent into a dead link
            short = gap_us <= rejoin.BLEND_MAX_GAP_S * 1e6    # blended from the aircraft, the short fade
            self._reinit(self.failsafe.held_rad() if flown is None else flown, why, ref=ref, lead=False, blend=short,
                         fade_steps=round(rejoin.REJOIN_FADE_S / self.period_s) if short else None)
        elif gap_us > self.period_us:
            self._fly_gap(v, int(round(gap_us / self.period_us)))
        self.estimator.v_last = v
        out, n, fault = self._step(v, time_usec, self._fade_weight())
        if fault:
            out = self._on_fault(Fault(fault), out, time_usec)
        elif self.failsafe.fade_left or self.failsafe.hold_left:
            self._faded(out)
        if self.failsafe.fault:
            out[sig.FAULT] = float(self.failsafe.fault)
        self.failsafe.delta_out_rad = float(out[sig.DELTA1])
        self._sent(self.failsafe.delta_out_rad)
        self.rows.append(out)
        self.times_us.append(time_usec)
        reply = self._buf[:n].tobytes()   # framed once, by the compiled step (held and fading too)
        if self.kernel_frame is not None:
            self.kernel_frame[0] = reply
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
            self.failsafe.last_rx_s = now
        was = self.failsafe.stale
        if was:
            self.failsafe.stale = False
            self.failsafe.trim_sent_s = None
            self._event(f"{self.stream_name} stream back at time_usec={time_usec}")
        return was

    def _event(self, line: str) -> None:
        if len(self.failsafe.events) < MAX_PENDING_EVENTS:
            self.failsafe.events.append(line)

    def _reinit(self, held_rad: float, why: str, count: bool = True, fade_steps: int | None = None,
                reset_ins: bool = True, ref: np.ndarray | None = None, lead: bool = True, blend: bool = True) -> None:
        """Estimator, observers and differentiators (sensors mode: and the INS, unless
        ``reset_ins`` is False) restart from the next measurement, the reference from ``ref``
        (:mod:`autopilot.rejoin`, the law's blended from the aircraft unless ``blend`` is False; None: at
        rest at the estimate; ``lead``: still to lead by the predictor's horizon); the elevator is held at
        ``held_rad`` for ``engage_hold_steps`` (real time), then fades to the law's output. The
        predictor's record says ``held_rad`` has been held."""
        self.estimator.s_est = np.zeros(N_EST_STATE)
        self.law.s_ctrl = rejoin.fresh_state(self.law.s_ctrl.size, ref, self.failsafe.blend_rad_s * blend)
        if reset_ins:
            self.estimator.s_ins = np.zeros(ins.N_STATE)
        self._applied(held_rad)
        self.predictor.ring[:] = held_rad
        if count:
            self.failsafe.reinits += 1
        self.failsafe.fade_from = held_rad
        self.failsafe.hold_left = self.failsafe.engage_hold_steps
        self.predictor.lead_pending = self.predictor.n_pred if lead or ref is None else 0
        self.failsafe.fade_steps = self.failsafe.recovery_steps if fade_steps is None else fade_steps
        self.failsafe.fade_left = self.failsafe.fade_steps
        self._event(f"{why}: estimator, observers and differentiators re-initialised from the "
                    f"measured state; elevator held at {math.degrees(held_rad):.2f} deg for "
                    f"{self.failsafe.engage_hold_steps} steps, then fades to the law's over {self.failsafe.fade_steps}")

    def _step(self, v: np.ndarray, time_usec: int, fade_w: float = 0.0):
        """One compiled control step at the state with wire fields ``v``, its reply framed
        with what is sent (:func:`autopilot.control_step.sent_controls`: ``fade_w`` > 0 while
        held or fading; on a fault the held elevator). With a predicted horizon the reference
        leads by it as the state does: the command is read at its end, and the filter is
        stepped ahead (:func:`reference_lead`) once it has started."""
        law, est, pred, fs = self.law, self.estimator, self.predictor, self.failsafe
        h_override = math.nan if law.h_cmd_override is None else law.h_cmd_override
        held = self._fault_held_rad()
        hot, kernels = self._hot, law.kernels
        if hot is not None and hot[0] is kernels:
            step = hot[1]
        else:                    # the first step of these kernels: bound once it has run
            step = kernels.autopilot_sensor_step if self.sensors else kernels.autopilot_step
        if self.sensors:
            args = (law.pc, est.s_ins, est.s_est, law.s_ctrl, v, time_usec * 1e-6 + pred.delay_s,
                    law.cmds, law.h0, h_override, law.u_fixed, self.cmap, self.period_s, self._buf, time_usec,
                    self.seq, self._wire, pred.ring, pred.pos, pred.n_pred, fade_w, fs.fade_from, held)
        else:
            args = (law.pc, est.s_est, law.s_ctrl, v, time_usec * 1e-6 + pred.delay_s, law.cmds,
                    law.h0, h_override, law.u_fixed, self.cmap, self.period_s, self._buf, time_usec, self.seq,
                    self._wire, pred.ring, pred.pos, pred.n_pred, fade_w, fs.fade_from, held)
        res = step(*args)
        if hot is None or hot[0] is not kernels:
            self._hot = (kernels, entry_point(step, args))
        if pred.lead_pending and not res[2]:
            reference_lead(law.pc[O_REFZ:O_REFZ + 6], law.s_ctrl, pred.lead_pending)
            pred.lead_pending = 0
        return res

    def _sent(self, delta_rad: float) -> None:
        """Book the elevator the simulator will hold from this state on (predictor input)."""
        self.predictor.ring[self.predictor.pos % RING] = delta_rad
        self.predictor.pos += 1

    def _fly_gap(self, v: np.ndarray, m: int) -> None:
        """States lost (real time): step the estimator, observers, differentiators, reference
        and predictor through the m − 1 missing periods on the wire fields interpolated between
        the last state and this one, with the elevator the simulator held (nothing is sent), so
        every block advances over the real elapsed time in its own period and the law's
        output does not jump when states resume. A fault on the way re-initialises instead."""
        v0 = self.estimator.v_last
        held = self.failsafe.held_rad()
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
            self.failsafe.gap_steps += 1

    def _cmd_controls(self, delta_rad: float) -> np.ndarray:
        """The 16 controls of elevator ``delta_rad`` [rad] (the compiled step's own mapping)."""
        return effector_controls(delta_rad, self.law.u_fixed, self.cmap)

    def _fade_weight(self) -> float:
        """Bumpless transfer's weight w of this step, δ = δ_law + w (δ_held − δ_law): 1 while
        held, then n_left / n falling to 1/n; 0 when neither (the law's δ)."""
        fs = self.failsafe
        if fs.hold_left:
            return 1.0
        return fs.fade_left / fs.fade_steps if fs.fade_left else 0.0

    def _faded(self, out: np.ndarray) -> None:
        """A held or fading step was flown (``out`` carries the δ sent): count it down and
        book the applied elevator."""
        if self.failsafe.hold_left:
            self.failsafe.hold_left -= 1
        else:
            self.failsafe.fade_left -= 1
        self._applied(out[sig.DELTA1])

    def _fault_held_rad(self) -> float:
        """The elevator a fault holds [rad]: the last sound output within the effector limit."""
        lim = self.cmap[hil.CM_ELEVATOR_LIM]
        return min(max(self.failsafe.held_rad(), -lim), lim)

    def _applied(self, delta_rad: float) -> None:
        slot = self.law.law.applied_elevator_slot
        if slot is not None:
            self.law.s_ctrl[slot] = delta_rad

    def _on_fault(self, fault: Fault, out: np.ndarray, time_usec: int):
        """The guard fired: hold the last sound output, latch, re-initialise, fade back."""
        self.failsafe.faults[fault] += 1
        if not self.failsafe.fault:
            self.failsafe.fault = fault
            self._event(f"FAULT {fault.name} latched at time_usec={time_usec}: output held, "
                        f"states re-initialised")
        held = self._fault_held_rad()      # what the compiled step framed
        prev = self.rows[-1] if self.rows else np.zeros(sig.N_OUT)
        out = np.where(np.isfinite(out), out, prev)   # telemetry: no NaN rows
        out[sig.DELTA1] = held
        self._reinit(held, f"fault {fault.name}", reset_ins=not np.all(np.isfinite(self.estimator.s_ins[:ins.N_X])))
        return out

    def snapshot(self, now: float | None = None) -> Snapshot:
        """The :class:`Snapshot` at ``now`` [s, the shell's clock; None: silence unknown].

        Cheap (a few µs, no frame decoded): it is taken per ground-station event and per
        stream tick, never per control step. The controls are those of the last reply
        (:meth:`_cmd_controls` of the elevator it carried), not a stale-stream trim frame."""
        t_us = int(self.last_time_usec)
        h_cmd = self.law.h_cmd_override if self.law.h_cmd_override is not None else \
            float(command_at(self.law.cmds, max(t_us, 0) * 1e-6, self.law.h0))
        silent = math.inf if now is None or self.failsafe.last_rx_s is None else now - self.failsafe.last_rx_s
        rejected, health = sum(self.rejected.values()), (-1 if self.health is None else self.health.health_bits())
        cmap = self.cmap
        channels = tuple(int(cmap[c]) for c in (hil.CM_ELEVATOR, hil.CM_TAILERON, hil.CM_RUDDER, hil.CM_THROTTLE))
        if not self.rows or self.estimator.v_last is None:
            return Snapshot(-1, 0, None, None, _NO_CONTROLS, channels, h_cmd, None, silent, self.failsafe.stale,
                            self.law.kind, rejected, health)
        est = self.estimator
        state = VehicleState.estimated(t_us, est.s_ins, est.gps_last) if self.sensors else \
            VehicleState.received(t_us, est.v_last)
        row = self.rows[-1]
        observer_error = self.law.law.observer_error
        err = None if observer_error is None else observer_error(self.law.s_ctrl)
        return Snapshot(t_us, len(self.rows), state, tuple(row.tolist()),
                        tuple(self._cmd_controls(row[sig.DELTA1]).tolist()), channels, h_cmd, err, silent,
                        self.failsafe.stale, self.law.kind, rejected, health)

    # -- timer (stale-stream failsafe) -------------------------------------------------------
    def get_timer(self) -> float | None:
        """When :meth:`handle_timer` next has something to do [the shell's clock], or None."""
        if self.failsafe.last_rx_s is None:
            return None
        if not self.failsafe.stale:
            return self.failsafe.last_rx_s + self.failsafe.stale_timeout_s
        if self.flags & hil.FLAG_LOCKSTEP:
            return None
        since = self.failsafe.last_rx_s if self.failsafe.trim_sent_s is None else self.failsafe.trim_sent_s
        return since + self.failsafe.stale_timeout_s

    def handle_timer(self, now: float) -> bytes | None:
        """Declare the stream stale when it is; returns a trim frame to send to the simulator
        (real time only: on entering stale, then every ``stale_timeout_s`` while it lasts)."""
        if self.failsafe.last_rx_s is None:
            return None
        if not self.failsafe.stale:
            if now - self.failsafe.last_rx_s < self.failsafe.stale_timeout_s:
                return None
            self.failsafe.stale = True
            self.failsafe.stale_events += 1
            self._event(f"no new {self.stream_name} for {now - self.failsafe.last_rx_s:.2f} s after "
                        f"time_usec={self.last_time_usec}: stale, holding trim elevator "
                        f"{math.degrees(self.failsafe.trim_delta_rad):.2f} deg")
        elif self.failsafe.trim_sent_s is None or now - self.failsafe.trim_sent_s < self.failsafe.stale_timeout_s:
            return None
        if self.flags & hil.FLAG_LOCKSTEP:
            return None
        self.failsafe.trim_sent_s = now
        self.failsafe.delta_out_rad = self.failsafe.trim_delta_rad
        frame = hil.encode_hil_actuator_controls(
            self.last_time_usec + 1, self._cmd_controls(self.failsafe.trim_delta_rad),
            hil.MODE_ARMED_HIL, self.flags, self.seq, self.sysid, self.compid)
        self.seq = (self.seq + 1) & 0xFF
        return frame

    def pop_events(self) -> list[str]:
        """Failsafe events since the last call, one line each (the shell logs them)."""
        ev, self.failsafe.events = self.failsafe.events, []
        if self.health is not None:
            ev, self.health.pending = ev + self.health.pending, []
        return ev

    def failsafe_report(self) -> dict:
        """Counters for the process report."""
        fs = self.failsafe
        return {"repeats": fs.repeats, "stale": fs.stale, "stale_events": fs.stale_events,
                "reinits": fs.reinits, "fault": fs.fault.name.lower(),
                "faults": {k.name.lower(): v for k, v in fs.faults.items()},
                "trim_elevator_rad": fs.trim_delta_rad, "gap_steps": fs.gap_steps,
                "protocol": self.protocol.value, "ignored": dict(self.ignored), "gps_fixes": self.estimator.gps_fixes}

    def link_report(self) -> dict:
        """The loop delay flown with and what the link measured (:mod:`autopilot.link_monitor`)."""
        return {"delay_ms": self.predictor.delay_s * 1e3, "predicted_periods": self.predictor.n_pred,
                "configured_delay_ms": self.law.params.link.delay_ms,
                "delay_margin_ms": delay_margin_s(self.law.params) * 1e3,
                "beyond_delay_margin": self.predictor.beyond_delay_margin} | self.link.report()

    def history(self) -> np.ndarray:
        """The rows held (all of them unless the shell took some: :meth:`take_rows`)."""
        return np.array(self.rows) if self.rows else np.zeros((0, sig.N_OUT))

    @property
    def states_answered(self) -> int:
        """Control steps flown (rows recorded), those taken included."""
        return self.rows_taken + len(self.rows)

    def take_rows(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(rows, time_usec) of the ``n`` oldest rows held, removed from the core (the shell
        streams them to disk, so a long flight's memory stays flat). The newest row is never
        taken: the failsafe and the ground station read it."""
        n = max(0, min(n, len(self.rows) - 1))
        rows = np.array(self.rows[:n]) if n else np.zeros((0, sig.N_OUT))
        t = np.array(self.times_us[:n], dtype=np.int64)
        del self.rows[:n], self.times_us[:n]
        self.rows_taken += n
        return rows, t
