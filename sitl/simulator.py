"""The simulator core (sans-IO): owns simulation time, the plant and its ground truth.

Like PX4's simulator it is the clock master: each control period it emits ``HIL_STATE``
(time_usec = simulation time) and advances only when it has the actuator for that state.
With ``protocol=Protocol.SENSORS`` it emits what a real flight controller in HIL reads
instead: one ``HIL_SENSOR`` per step from the sensor models of :mod:`sitl.sensors` and,
when due, one ``HIL_GPS`` (sent before the step's HIL_SENSOR); the autopilot answers the
HIL_SENSOR. The plant, its truth history and the lockstep exchange are the same in both.
``SimulatorCore`` has the shape of aioquic's connection and of
:class:`autopilot.core.AutopilotCore`: :meth:`~SimulatorCore.receive` takes a datagram and
the shell's ``now``, :meth:`~SimulatorCore.datagrams_to_send` gives what to send,
:meth:`~SimulatorCore.get_timer` says when it wants to be woken and
:meth:`~SimulatorCore.handle_timer` is that wake-up (the lockstep re-send and the
real-time tick policy: :mod:`sitl.pacing`). It never touches a socket or a clock, so tests
fly it against the autopilot core in memory with literal times and the asyncio shell
(:mod:`sitl.process`) flies it over UDP, bit for bit the same.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
from numba import njit

from sitl import history as hc
from sitl import sensors
from sitl.aircraft import MU, P_V, THETA, TRACK, U_DELTA2, U_DELTA3, H, Q
from sitl.kernel_entry import entry_point
from sitl.link import hil, sign_kernel
from sitl.link.failure_command import decode_inject
from sitl.link.sign_kernel import seal_into
from sitl.loop_delay import ControlQueue, control_age_report
from sitl.pacing import Pacer, Pacing
from sitl.peer_gaps import PeerGaps
from sitl.plant import (
    H_MAX_S,
    TRUTH_D_MU,
    TRUTH_D_Q,
    TRUTH_DMU_EXT,
    TRUTH_DQ_EXT,
    TRUTH_FX,
    TRUTH_FZ,
    TRUTH_Q_G,
    TRUTH_U_G,
    TRUTH_W_G,
    advance,
    applied_elevator,
    exogenous,
    initial_state,
    truth,
    truth_at,
)
from sitl.scenario import Scenario
from sitl.sensor_failures import SensorFailures, sense_failing
from sitl.sensors import SensorParams, SensorSuite

#: A flight is declared diverged (and stopped) beyond these bounds.
DIVERGE_ERROR_M = 100.0
DIVERGE_ALPHA_RAD = math.pi / 2


@njit(cache=True, error_model="numpy")
def sim_sense(t_us: int, x: np.ndarray, u_prev: np.ndarray, p: np.ndarray, w: np.ndarray,
              pn: np.ndarray, geo: np.ndarray, e=None):
    """HIL_STATE field values at t (the accelerometer sees the actuator held so far); ``e``: exogenous(t)."""
    tr = truth_at(t_us * 1e-6, x, u_prev, p, w, pn, exogenous(t_us * 1e-6, p, w) if e is None else e)
    return sensors.state_to_wire(t_us, x, x[TRACK], p[P_V], tr[TRUTH_FX], tr[TRUTH_FZ], geo)


@njit(cache=True, error_model="numpy")
def sim_advance(t_us: int, x: np.ndarray, u: np.ndarray, p: np.ndarray, w: np.ndarray,
                pn: np.ndarray, period_us: int, h_max: float):
    """(history row at t, state at t + T) with ``u`` held over the period."""
    return sim_advance_at(t_us, x, u, p, w, pn, period_us, h_max, exogenous(t_us * 1e-6, p, w))[:2]


@njit(cache=True, error_model="numpy")
def sim_advance_at(t_us: int, x: np.ndarray, u: np.ndarray, p: np.ndarray, w: np.ndarray,
                   pn: np.ndarray, period_us: int, h_max: float, e):
    """:func:`sim_advance` from ``e`` = :func:`sitl.plant.exogenous` (t), then the plant's (t_end, e_end)."""
    t = t_us * 1e-6
    tr, x_next, t_end, e_end = advance(t, x, u, p, w, pn, period_us * 1e-6, h_max, e)
    row = np.empty(hc.N_SIM)
    row[hc.C_T] = t
    row[hc.C_H] = x[H]
    row[hc.C_MU] = x[MU]
    row[hc.C_THETA] = x[THETA]
    row[hc.C_Q] = x[Q]
    row[hc.C_ALPHA] = x[THETA] - x[MU]
    row[hc.C_D1] = applied_elevator(x_next, u, p)
    row[hc.C_D2] = u[U_DELTA2]
    row[hc.C_D3] = u[U_DELTA3]
    row[hc.C_DMU] = tr[TRUTH_D_MU]
    row[hc.C_DQ] = tr[TRUTH_D_Q]
    row[hc.C_DMU_EXT] = tr[TRUTH_DMU_EXT]
    row[hc.C_DQ_EXT] = tr[TRUTH_DQ_EXT]
    row[hc.C_U_G] = tr[TRUTH_U_G]
    row[hc.C_W_G] = tr[TRUTH_W_G]
    row[hc.C_Q_G] = tr[TRUTH_Q_G]
    return row, x_next, t_end, e_end


@njit(cache=True, error_model="numpy")
def _fly_period(t_us: int, x: np.ndarray, u: np.ndarray, p: np.ndarray, w: np.ndarray,
                pn: np.ndarray, period_us: int, h_max: float, row: np.ndarray) -> bool:
    """:func:`sim_advance` with the history row and the new state written into ``row`` and
    ``x`` in place; True when the flight is lost (non-finite state or |α| > 90°)."""
    r, x_next = sim_advance(t_us, x, u, p, w, pn, period_us, h_max)
    row[:] = r
    x[:] = x_next
    bad = abs(x[THETA] - x[MU]) > DIVERGE_ALPHA_RAD
    for i in range(x.size):
        bad = bad or not math.isfinite(x[i])
    return bad


@njit(cache=True, error_model="numpy")
def sim_period(t_us: int, x: np.ndarray, u: np.ndarray, p: np.ndarray, w: np.ndarray,
               pn: np.ndarray, geo: np.ndarray, period_us: int, h_max: float, row: np.ndarray,
               buf: np.ndarray, ids: np.ndarray):
    """One period flown and the next HIL_STATE framed, in one compiled call (the hot path).

    :func:`sim_advance` from (t, x) with ``u`` held, then :func:`sim_sense` at t + T framed
    with sequence number k + 1 (``ids`` = [t / T, sysid, compid, incompat] and the signing
    words :func:`sitl.link.sign_kernel.seal_into` signs it with) into ``buf``. The history
    row, the new state and the frame are written into ``row``, ``x`` and ``buf`` in place:
    output arguments, against the house style, because boxing fresh arrays per step costs
    more than the plant itself here (measured, sitl/flight/bench.py). Returns (frame length,
    flight lost: non-finite state or |α| > 90°).
    """
    bad = _fly_period(t_us, x, u, p, w, pn, period_us, h_max, row)
    fields = sim_sense(t_us + period_us, x, u, p, w, pn, geo)
    n = hil.state_frame_into(buf, fields, ids[0] + 1, ids[1], ids[2], ids[3])
    if ids[3] & hil.IFLAG_SIGNED:
        seal_into(buf, n, ids)       # signed here if the link gave the core its key (sign_kernel)
    return n, bad


@njit(cache=True, error_model="numpy")
def sim_take_and_fly(x: np.ndarray, u: np.ndarray, c: np.ndarray, cmap: np.ndarray,
                     p: np.ndarray, w: np.ndarray, pn: np.ndarray, geo: np.ndarray,
                     period_us: int, h_max: float, row: np.ndarray, buf: np.ndarray, ids: np.ndarray):
    """Lockstep: the 16 controls of the reply become ``u`` (in place) and the period from
    t = ids[0] T is flown (:func:`sim_period`), one compiled call per step."""
    u[:] = hil.controls_to_actuators(c, cmap)
    return sim_period(ids[0] * period_us, x, u, p, w, pn, geo, period_us, h_max, row, buf, ids)


@njit(cache=True, error_model="numpy")
def sim_sense_sensors(t_us: int, x: np.ndarray, u_prev: np.ndarray, p: np.ndarray, w: np.ndarray,
                      pn: np.ndarray, geo: np.ndarray, ps: np.ndarray, s: np.ndarray, ring: np.ndarray,
                      z: np.ndarray, zg: np.ndarray, k: int, gps_due: bool, latency_steps: int,
                      dt_s: float, buf: np.ndarray, buf_gps: np.ndarray, seq: int, sysid: int,
                      compid: int, fields: int, srow: np.ndarray, last_gps: np.ndarray, incompat: int = 0):
    """Step k's readings at t (:func:`sitl.sensors.sense_step`, new: ``fields``; the accelerometer
    sees the actuator held so far) framed: HIL_GPS (if due, number ``seq``) into ``buf_gps``, then
    HIL_SENSOR into ``buf``; row ``srow`` of the sensors history written. Updates ``s``, ``ring``,
    ``last_gps`` in place; returns (HIL_SENSOR length, HIL_GPS length or 0)."""
    tr = truth(t_us * 1e-6, x, u_prev, p, w, pn)
    imu, gps = sensors.sense_step(ps, s, ring, z, zg, k, gps_due, latency_steps, x, tr[TRUTH_FX],
                                  tr[TRUTH_FZ], p[P_V], geo, dt_s, fields)
    sensors.sensor_row_into(srow, t_us, imu, gps, gps_due, last_gps)
    n_gps = 0
    if gps_due:
        n_gps = hil.gps_frame_into(buf_gps, t_us, gps, 0, 0, seq, sysid, compid, incompat)
        seq += 1
    return hil.sensor_frame_into(buf, t_us, imu, 0, seq, sysid, compid, incompat), n_gps


@njit(cache=True, error_model="numpy")
def sim_period_sensors(t_us: int, x: np.ndarray, u: np.ndarray, p: np.ndarray, w: np.ndarray,
                       pn: np.ndarray, geo: np.ndarray, period_us: int, h_max: float, row: np.ndarray,
                       ps: np.ndarray, s: np.ndarray, ring: np.ndarray, z: np.ndarray, zg: np.ndarray,
                       gps_due: bool, latency_steps: int, buf: np.ndarray, buf_gps: np.ndarray,
                       ids: np.ndarray, seq: int, fields: int, srow: np.ndarray, last_gps: np.ndarray):
    """:func:`sim_period` in sensors mode, then step k + 1's readings framed (:func:`sim_sense_sensors`:
    ``ids`` = [k, sysid, compid]; ``z``, ``zg``, ``gps_due``, ``fields``, ``srow`` of step k + 1).
    Returns (HIL_SENSOR length, HIL_GPS length or 0, flight lost)."""
    bad = _fly_period(t_us, x, u, p, w, pn, period_us, h_max, row)
    n, n_gps = sim_sense_sensors(t_us + period_us, x, u, p, w, pn, geo, ps, s, ring, z, zg, ids[0] + 1,
                                 gps_due, latency_steps, period_us * 1e-6, buf, buf_gps, seq, ids[1], ids[2],
                                 fields, srow, last_gps, ids[3])
    return n, n_gps, bad


@njit(cache=True, error_model="numpy")
def sim_take_and_fly_sensors(x: np.ndarray, u: np.ndarray, c: np.ndarray, cmap: np.ndarray,
                             p: np.ndarray, w: np.ndarray, pn: np.ndarray, geo: np.ndarray,
                             period_us: int, h_max: float, row: np.ndarray, ps: np.ndarray,
                             s: np.ndarray, ring: np.ndarray, z: np.ndarray, zg: np.ndarray,
                             gps_due: bool, latency_steps: int, buf: np.ndarray, buf_gps: np.ndarray,
                             ids: np.ndarray, seq: int, fields: int, srow: np.ndarray, last_gps: np.ndarray):
    """Lockstep in sensors mode: as :func:`sim_take_and_fly` with :func:`sim_period_sensors`."""
    u[:] = hil.controls_to_actuators(c, cmap)
    return sim_period_sensors(ids[0] * period_us, x, u, p, w, pn, geo, period_us, h_max, row, ps, s, ring,
                              z, zg, gps_due, latency_steps, buf, buf_gps, ids, seq, fields, srow, last_gps)


@njit(cache=True, error_model="numpy")
def diverged(x: np.ndarray, h_d: float) -> bool:
    """Non-finite state, |h − h_d| > 100 m or |α| > 90°."""
    for i in range(x.size):
        if not math.isfinite(x[i]):
            return True
    return abs(x[H] - h_d) > DIVERGE_ERROR_M or abs(x[THETA] - x[MU]) > DIVERGE_ALPHA_RAD


class SimulatorCore:
    """Plant + clock + HIL_STATE (or HIL_SENSOR/HIL_GPS)/HIL_ACTUATOR_CONTROLS exchange, no I/O.

    ``protocol``: :class:`sitl.link.hil.Protocol`. STATE sends the HIL_STATE of each step. SENSORS sends the
    step's HIL_SENSOR (IMU new every step, the others at their own rates, ``fields_updated`` saying what is new:
    :class:`sitl.sensors.SensorSuite`) and, when due, a HIL_GPS before it (:meth:`frames`), recorded in
    ``sensor_rows`` (sensors.parquet); a step's readings are drawn once (seeded), so a re-sent step sends the
    same bytes. ``sensors``: the suite's parameters (default: the scenario's). Sequence numbers count frames sent.

    The shell's side (aioquic's): :meth:`start` when the link opens, :meth:`receive` for each datagram,
    :meth:`handle_timer` at :meth:`get_timer`, and after each of them :meth:`datagrams_to_send` drained onto the
    wire; ``now`` is the shell's clock [s] (``pacing``: :class:`sitl.pacing.Pacing`, the re-send period and the
    real-time clock's speed and catch-up). Lockstep: the reply for the current step (matched by time_usec) flies
    the period at once and the next step's state is due; an unanswered state is re-sent. Real time:
    :meth:`receive` takes the newest actuator (the first one starts the clock); the tick (:meth:`handle_timer`)
    flies one period with the last actuator, a held one when no new one came (:meth:`advance_holding`, the step
    itself, which a shell with its own clock, a HITL board's, calls directly). :meth:`state_frame` /
    :meth:`frames` read the current step's frames (in-memory loops feed them to an autopilot core directly).
    Every refused datagram is counted in ``rejected`` under its :class:`sitl.link.hil.Drop` kind; each actuator
    taken in ``replies``.

    TIMESYNC (MAVLink time synchronisation, as PX4's simulator answers it): a request (tc1 = 0) from the
    autopilot is answered at once with tc1 = the simulation clock [ns] and ts1 echoed (real time: tc1 on the
    tick clock's continuous line, :meth:`sitl.pacing.Pacer.sim_ns`); the answer waits in
    :meth:`datagrams_to_send`. Answers change nothing else: a flight is the same to the bit with or without
    requests.

    Control age: each period flown records ``t_k − time_usec`` of the actuator flown over it [µs] in
    ``control_age_us`` (a held actuator keeps ageing; lockstep: 0 by construction); :meth:`control_age_report`
    summarises it.
    """
    report_actuators = True  # real time: ACTUATOR_OUTPUT_STATUS while the autopilot is silent (off: a board, PX4)

    def __init__(self, sc: Scenario, h_max_s: float = H_MAX_S, sysid: int = hil.SIM_SYSID,
                 compid: int = hil.SIM_COMPID, autopilot_sysid: int = hil.AUTOPILOT_SYSID,
                 channel_map: hil.ChannelMap | None = None, lockstep: bool = True,
                 autopilot_compid: int = hil.AUTOPILOT_COMPID,
                 protocol: hil.Protocol = hil.Protocol.STATE, sensors: SensorParams | None = None,
                 pacing: Pacing | None = None, loop_delay_us: int = 0, signed: bool = False) -> None:
        self.scenario = sc
        # real time, a constant loop delay (sitl.loop_delay): each actuator flies at time_usec + D
        self.queue = ControlQueue(loop_delay_us) if loop_delay_us and not lockstep else None
        self.protocol = hil.Protocol(protocol)
        self.p = sc.aircraft.to_array()
        self.pn = sc.nominal.to_array()
        self.w = sc.plant_w()
        self.geo = sc.geodesy.to_array()
        self.cmap = (channel_map or hil.ChannelMap()).to_array()
        self.x = initial_state(sc.h0_m, sc.mu0_rad, sc.alpha0_rad, sc.q0_rad_s)
        self.period_us = sc.period_us
        self.steps = sc.steps
        self.h_max_s = h_max_s
        self.sysid, self.compid, self.autopilot_sysid = sysid, compid, autopilot_sysid
        self.autopilot_compid, self.signed, self.lockstep = autopilot_compid, signed, lockstep
        self.k = 0
        self.seq = 0
        # the hot kernels, through numba's dispatcher until their first call has typed them
        # (then their entry points: sitl.kernel_entry)
        self._decode, self._take_and_fly = hil.decode_controls, sim_take_and_fly
        self._decode_bound = self._fly_bound = False
        # signed, HIL_STATE: the state its step kernel framed and signed last, until the guard
        # sent it (sitl.link.hil_link.HilLinkGuard.is_fresh); sensors mode frames two a call
        self.kernel_frame: list | None = [None] if signed and self.protocol is not hil.Protocol.SENSORS else None
        self.u = np.array([0.0, sc.delta2_rad, sc.delta3_rad, sc.throttle])
        self.store = hc.RowStore(self.steps, hc.N_SIM)   # rows committed as written, given back once streamed
        self.history = self.store.rows
        self.rejected: Counter = Counter()   # refused datagrams per Drop kind (the autopilot core's shape)
        self.replies = 0
        self.held = 0            # real time: periods flown on a held (late/missing) actuator
        self.late = 0            # real time: replies taken after their own step had passed
        self.duplicates = 0      # replies for the step already taken (answers to a re-send)
        self.diverged = False
        self.last_drop: hil.Drop | None = None   # kind of the last datagram refused (for logging)
        self._fresh = False      # real time: a new actuator arrived since the last tick
        self._taken_us = -1      # time_usec of the last actuator taken
        self._frame: bytes | None = None    # HIL_STATE of the current step, once framed
        self._buf = np.empty(hil.FRAME_MAX, np.uint8)   # the compiled step frames into it
        # [k, sysid, compid, incompat flags: signed, framed with a zeroed signature block], then
        # the signing words the state's kernel signs it with once the HIL link's guard has given
        # them a key (signing_words; none: the guard fills the block)
        self._ids = np.concatenate([np.array([0, sysid, compid, hil.IFLAG_SIGNED if signed else 0], dtype=np.int64),
                                    sign_kernel.sig_words(None)])
        self.timesync_answered = 0   # TIMESYNC requests answered
        self._outbox: list[bytes] = []   # TIMESYNC answers the shell has not sent yet
        self._send_due = False           # the current step's frames are to be sent (drained)
        self.pacer = Pacer(self.period_us, pacing or Pacing(), lockstep)   # when to wake (sitl.pacing)
        self.gaps = PeerGaps(self.period_us)   # real time: silences of the autopilot flown through
        # age of the actuator flown each period [µs]: lockstep 0 by construction; real time NaN until one flies
        self.control_age_us = np.zeros(self.steps) if lockstep else np.full(self.steps, np.nan)
        self.suite: SensorSuite | None = None   # sensors mode: the sensor models, their state
        self.failures: SensorFailures | None = None
        if self.protocol is hil.Protocol.SENSORS:
            self.suite = SensorSuite(sensors if sensors is not None else sc.sensors, self.period_us,
                                     self.geo, self.x)
            self.failures = SensorFailures(sc.failures, self.suite.params.seed)   # a step with one: sensed in Python
            self.sensor_store = hc.RowStore(self.steps + 1, hc.N_SENSOR_COLUMNS)
            self.sensor_rows = self.sensor_store.rows
            self._buf_gps = np.empty(hil.FRAME_MAX, np.uint8)
            self._gps_frame: bytes | None = None   # the current step's HIL_GPS, if one was due
            self.frames_framed = 0                  # sequence number of the next frame
            self._sense_sensors()                   # the readings of step 0

    @property
    def t_us(self) -> int:
        return self.k * self.period_us

    @property
    def done(self) -> bool:
        return self.k >= self.steps or self.diverged

    def state_frame(self) -> bytes:
        """The HIL_STATE of the current step (same bytes when asked again); in sensors mode
        its HIL_SENSOR (the frame the reply answers)."""
        if self._frame is None:
            fields = sim_sense(self.t_us, self.x, self.u, self.p, self.w, self.pn, self.geo)
            self._frame = hil.encode_hil_state(fields, self.k, self.sysid, self.compid, self._ids[3])
        return self._frame

    def frames(self) -> list[bytes]:
        """What to send for the current step, in order: while the autopilot is silent (a gap, real
        time) the effectors held (ACTUATOR_OUTPUT_STATUS, what a restarted autopilot re-engages on);
        the HIL_STATE, or (sensors mode) the HIL_GPS if one is due, then the HIL_SENSOR. Same bytes when asked again."""
        out = [self.state_frame()] if self.suite is None else [f for f in (self._gps_frame, self._frame) if f]
        if not self.lockstep and self.report_actuators and self.gaps.silent(self.k):
            out.insert(0, hil.encode_actuator_output_status(self.t_us, self.u, self.k & 0xFF, self.sysid, self.compid))
        return out

    def _sense_sensors(self) -> None:
        """Sensors mode: the readings of the current step, framed (outside the step kernel:
        step 0)."""
        su = self.suite
        z, zg, due, fields = su.draws(self.t_us)
        if self.failures.engaged(self.t_us):
            return self._sensed(*sense_failing(self, self.t_us, self.k, z, zg, due, fields))
        n, n_gps = sim_sense_sensors(self.t_us, self.x, self.u, self.p, self.w, self.pn, self.geo, su.ps,
                                     su.state, su.ring, z, zg, self.k, due, su.latency_steps,
                                     self.period_us * 1e-6, self._buf, self._buf_gps, self.frames_framed,
                                     self.sysid, self.compid, fields, self.sensor_rows[self.k], su.last_gps,
                                     self._ids[3])
        self._sensed(n, n_gps)

    def _sensed(self, n: int, n_gps: int) -> None:
        self.suite.k = self.k + 1
        self._frame = self._buf[:n].tobytes()
        self._gps_frame = self._buf_gps[:n_gps].tobytes() if n_gps else None
        self.frames_framed += 2 if n_gps else 1

    # -- the shell's side: start, receive, timers, what to send ------------------------------
    def start(self, now: float) -> None:
        """The link is open at ``now`` [s of the shell's clock]: the first state is due, and
        re-sent until answered (:mod:`sitl.pacing`)."""
        self._send_due = True
        self.pacer.sent(now)

    def get_timer(self) -> float | None:
        """When :meth:`handle_timer` is to be called next [s of the shell's clock]: the
        re-send of an unanswered state (lockstep; real time before the clock starts), or the
        next tick (real time); None when the flight is over or nothing was sent yet."""
        if self.done:
            return None
        if not self.pacer.started:
            return self.pacer.resend_at
        return self.pacer.deadline(self.k)

    def handle_timer(self, now: float) -> None:
        """The shell's wake-up at ``now`` [s] (early or late; early does nothing): re-send the
        unanswered state when due, or (real time) fly the tick — its lateness booked, the
        clock re-based after a stall (:meth:`sitl.pacing.Pacer.tick`), one period flown on the
        newest actuator or a held one — and make the next step's frames due (a catch-up tick
        over a byte stream whose successor is due already sends none)."""
        p = self.pacer
        if self.done:
            return
        if not p.started:
            if p.resend_at is not None and now >= p.resend_at:
                self._send_due = True
                p.resends += 1
                p.sent(now)
            return
        deadline = p.deadline(self.k)
        if now < deadline:
            return
        p.tick(now, deadline)
        self.advance_holding()
        if self.done:
            return
        if p.pacing.skip_superseded and now >= p.deadline(self.k):
            p.states_skipped += 1
        else:
            self._send_due = True

    def signing_words(self) -> np.ndarray:
        """The signing words (a view) the state's kernel signs with: for
        :meth:`sitl.link.hil_link.HilLinkGuard.attach_core` (a signed core only)."""
        return self._ids[-sign_kernel.SIG_WORDS:]

    def datagrams_to_send(self) -> list[bytes]:
        """What the shell sends now, oldest first: TIMESYNC answers due, then the current
        step's frames (:meth:`frames`) when they are due (a step flown, a re-send, the start)."""
        out, self._outbox = self._outbox, []
        if self._send_due:
            self._send_due = False
            out.extend(self.frames())
        return out

    def receive(self, data: bytes, now: float | None = None) -> None:
        """Take one datagram at ``now`` [s of the shell's clock] (never raises); what it
        causes waits in :meth:`datagrams_to_send` (the next state in lockstep, the re-based
        state when real time's clock starts, a TIMESYNC answer). ``now`` None: no clock (an
        in-memory loop that steps the core itself): real time's clock does not start.

        TIMESYNC's tc1 is the simulation clock at arrival: lockstep t_k, the time of the
        current step (simulation time moves only with the steps); real time the tick
        clock's continuous line at ``now`` (t_k before the clock starts).
        """
        lockstep = self.lockstep
        now_sim_ns = None if lockstep or now is None else self.pacer.sim_ns(now)
        if not self._take(data, now_sim_ns):
            return
        if lockstep:
            self._send_due = not self.done
            if now is not None:
                self.pacer.sent(now)
        elif now is not None and not self.pacer.started:
            self.pacer.start(now, self.k)          # the clock starts with the first actuator:
            self._send_due = True                  # the then-current state goes again

    def _take(self, data: bytes, now_sim_ns: int | None = None) -> bool:
        """Take one datagram; True when it was taken as the actuator (never raises).

        ``now_sim_ns``: the simulation clock at arrival [ns], the tc1 of a TIMESYNC answer;
        None: t_k, the time of the current step.

        Checks, in order, each refusal counted under its :class:`sitl.link.hil.Drop` kind: framing
        (:func:`sitl.link.hil.decode`), message (HIL_ACTUATOR_CONTROLS; a heartbeat is ignored
        uncounted), source (system and component id), content (:func:`sitl.link.hil.check_controls`),
        time. Lockstep takes only the reply for the current step (time_usec = t). Real time
        takes the newest reply not from the future (last taken < time_usec ≤ t): under link
        delay the reply to an earlier state is still the freshest actuator; an older or
        replayed one is STALE_TIME, except another copy of the reply last taken (the answer to
        a re-sent state), which is counted in ``duplicates``.
        """
        args = (data, self.autopilot_sysid, self.autopilot_compid, self.signed)
        code, time_usec, controls = self._decode(*args)
        if not self._decode_bound:
            self._decode_bound, self._decode = True, entry_point(hil.decode_controls, args)
        if code:
            data = hil.without_signature(data) if self.signed else data   # the cold paths parse it unsigned
            if code == hil.C_UNKNOWN_MSG and self.failures is not None:
                cmd = decode_inject(data, self.autopilot_sysid, self.autopilot_compid)
                if cmd is not None:      # MAV_CMD_INJECT_FAILURE forwarded by the autopilot
                    self.failures.inject(*cmd)
                    self.last_drop = None
                    return False
            if code == hil.TIMESYNC_CODE:
                self._timesync(data, now_sim_ns)
            if code in (hil.HEARTBEAT_CODE, hil.TIMESYNC_CODE):
                self.last_drop = None
                return False
            return self._refuse(hil.DROP_OF_CODE[code])
        if time_usec == self._taken_us:          # the same reply again (a re-sent state, a
            self.duplicates += 1                 # duplicated datagram): benign, not refused
            self.last_drop = None
            return False
        if self.done or (time_usec != self.t_us if self.lockstep
                         else not self._taken_us < time_usec <= self.t_us):
            return self._refuse(hil.Drop.STALE_TIME)
        self.replies += 1
        self._taken_us = time_usec
        self.last_drop = None
        if self.lockstep and self.suite is not None:
            su = self.suite
            z, zg, due, fields = su.draws(self.t_us + self.period_us)
            if self.failures.engaged(self.t_us + self.period_us):
                self.u[:] = hil.controls_to_actuators(controls, self.cmap)
                return self._fly_failing(z, zg, due, fields)
            n, n_gps, bad = sim_take_and_fly_sensors(
                self.x, self.u, controls, self.cmap, self.p, self.w, self.pn, self.geo, self.period_us,
                self.h_max_s, self.history[self.k], su.ps, su.state, su.ring, z, zg, due, su.latency_steps,
                self._buf, self._buf_gps, self._ids, self.frames_framed, fields, self.sensor_rows[self.k + 1],
                su.last_gps)
            self._stepped_sensors(n, n_gps, bad)
        elif self.lockstep:
            args = (self.x, self.u, controls, self.cmap, self.p, self.w, self.pn, self.geo, self.period_us,
                    self.h_max_s, self.history[self.k], self._buf, self._ids)
            n, bad = self._take_and_fly(*args)
            if not self._fly_bound:
                self._fly_bound, self._take_and_fly = True, entry_point(sim_take_and_fly, args)
            self._stepped(n, bad)
        elif self.queue is not None and self.queue.flown_us >= 0:
            self.queue.push(time_usec, controls)   # flies at its slot (advance_holding)
            self.gaps.taken(self.k, self.held)
        else:                            # (with a loop delay: the first one flies at once)
            self.u = hil.controls_to_actuators(controls, self.cmap)
            if self.queue is not None:
                self.queue.flown_us = int(time_usec)
            if self.suite is None:
                self._frame = None       # the accelerometer sees the actuator held so far
            if time_usec < self.t_us:
                self.late += 1
            self._fresh = True
            self.gaps.taken(self.k, self.held)
        return True

    def apply_controls(self, controls: np.ndarray) -> None:
        """Real time: fly these 16 controls from the next tick on (a HITL board's, already
        judged by :class:`sitl.board.BoardLink`: its time_usec is the board's clock, not ours).
        Their age is counted from now, the step they arrived in."""
        self.u = hil.controls_to_actuators(np.asarray(controls, dtype=np.float64), self.cmap)
        if self.suite is None:
            self._frame = None           # the accelerometer sees the actuator held so far
        self._taken_us = self.t_us
        self.replies += 1
        self._fresh = True
        self.gaps.taken(self.k, self.held)

    def _timesync(self, data: bytes, now_sim_ns: int | None) -> None:
        """Answer a TIMESYNC request (tc1 = 0) from the autopilot; an answer (tc1 ≠ 0) is ignored.

        tc1 and ts1 are read again with the Python codec: the compiled path gives them as
        float64, which rounds nanosecond clocks past 2^53 ns (104 days), and ts1 must come back
        exactly (the requester matches it). The answer carries the current state's sequence
        number (a separate count would renumber the HIL_STATEs), and a clock of 0 goes out as
        1 ns, since tc1 = 0 marks a request."""
        tc1, ts1 = hil.decode(data).fields[:2]
        if tc1 != 0:
            return
        now = self.t_us * 1000 if now_sim_ns is None else int(now_sim_ns)
        self._outbox.append(hil.encode_timesync(max(now, 1), ts1, self.k, self.sysid, self.compid))
        self.timesync_answered += 1

    def _refuse(self, kind: hil.Drop) -> bool:
        self.rejected[kind] += 1
        self.last_drop = kind
        return False

    @property
    def fresh(self) -> bool:
        """Real time: an actuator arrived since the last tick."""
        return self._fresh

    def advance_holding(self) -> bool:
        """Real time: advance one period now; returns False if the actuator was held (with a loop
        delay: no control's slot came)."""
        if self.queue is not None and (c := self.queue.due(self.t_us)) is not None:
            self.u = hil.controls_to_actuators(c, self.cmap)
            self._fresh = True
        fresh = self._fresh
        if not fresh:
            self.held += 1
        self._fresh = False
        flown_us = self._taken_us if self.queue is None else self.queue.flown_us
        if flown_us >= 0:
            self.control_age_us[self.k] = self.t_us - flown_us
        self._advance()
        return fresh

    def _advance(self) -> None:
        if self.suite is not None:
            su = self.suite
            z, zg, due, fields = su.draws(self.t_us + self.period_us)
            if self.failures.engaged(self.t_us + self.period_us):
                self._fly_failing(z, zg, due, fields)
                return
            n, n_gps, bad = sim_period_sensors(
                self.t_us, self.x, self.u, self.p, self.w, self.pn, self.geo, self.period_us, self.h_max_s,
                self.history[self.k], su.ps, su.state, su.ring, z, zg, due, su.latency_steps, self._buf,
                self._buf_gps, self._ids, self.frames_framed, fields, self.sensor_rows[self.k + 1], su.last_gps)
            self._stepped_sensors(n, n_gps, bad)
            return
        n, bad = sim_period(self.t_us, self.x, self.u, self.p, self.w, self.pn, self.geo,
                            self.period_us, self.h_max_s, self.history[self.k], self._buf, self._ids)
        self._stepped(n, bad)

    def _stepped(self, n: int, bad: bool) -> None:
        """The period is flown; ``self._buf[:n]`` holds the next step's HIL_STATE."""
        self._frame = self._buf[:n].tobytes()
        if self.kernel_frame is not None:
            self.kernel_frame[0] = self._frame
        self.k += 1
        self._ids[0] = self.k
        self.seq += 1
        if bad:
            self.diverged = True

    def _fly_failing(self, z: np.ndarray, zg: np.ndarray, due: bool, fields: int) -> bool:
        """Sensors mode, a failure in force at the next step: the period flown by the same
        kernel, the readings made by :func:`sitl.sensor_failures.sense_failing`."""
        bad = _fly_period(self.t_us, self.x, self.u, self.p, self.w, self.pn, self.period_us, self.h_max_s,
                          self.history[self.k])
        self._stepped_sensors(*sense_failing(self, self.t_us + self.period_us, self.k + 1, z, zg, due, fields),
                              bad)
        return True

    def _stepped_sensors(self, n: int, n_gps: int, bad: bool) -> None:
        """Sensors mode: the period is flown and the next step's readings are framed."""
        self._stepped(n, bad)
        self._gps_frame = self._buf_gps[:n_gps].tobytes() if n_gps else None
        self.frames_framed += 2 if n_gps else 1
        self.suite.k = self.k + 1

    def flown(self) -> np.ndarray:
        """History rows flown so far (rows given back by :meth:`release` read as zeros)."""
        return self.history[: self.k]

    def release(self, upto: int) -> None:
        """History rows below ``upto`` are stored elsewhere (the shell streamed them to disk):
        give back their memory (:class:`sitl.history.RowStore`); the sensors rows too."""
        self.store.release(min(upto, self.k))
        if self.suite is not None:
            self.sensor_store.release(min(upto, self.k))

    def sensors_flown(self) -> np.ndarray | None:
        """Sensors mode: a row per HIL_SENSOR framed (steps 0 to k, after failures); else None."""
        return None if self.suite is None else self.sensor_rows[: self.k + 1]

    def control_age_report(self, bins: int = 8) -> dict:
        """Age of the actuator flown in each period so far (:func:`sitl.loop_delay.control_age_report`)."""
        return control_age_report(self.control_age_us[: self.k], self.period_us, bins)
