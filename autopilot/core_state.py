"""The state of :class:`autopilot.core.AutopilotCore`, in named objects (issue 23): what the
estimator has learnt, what the law flies with, the predictor's horizon and record, and the
failsafes' timers, fades and counters (the link monitor is
:class:`autopilot.link_monitor.LinkMonitor`); and :class:`Snapshot`, the read-only view a
ground station gets. Plain data: the core's methods change it."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from autopilot import ins
from autopilot.control_step import Fault
from autopilot.controller import ControllerParams
from autopilot.estimator import N_STATE as N_EST_STATE
from autopilot.ins import N_STATE as N_INS_STATE
from autopilot.law import Law
from autopilot.predictor import RING
from autopilot.rejoin import BLEND_RAD_S
from sitl.link import hil
from sitl.link.hil import M_FX, M_FZ, M_H, M_PITCH, M_Q, M_VD, M_VE, M_VN


@dataclass
class EstimatorState:
    """What the measurements have taught: the estimator's and (sensors mode) the INS's states."""

    s_est: np.ndarray = field(default_factory=lambda: np.zeros(N_EST_STATE))
    s_ins: np.ndarray = field(default_factory=lambda: np.zeros(N_INS_STATE))
    gps_fixes: int = 0                      # HIL_GPS fused
    gps_time_usec: int = -1                 # time_usec of the last fix fused
    gps_last: np.ndarray | None = None      # the last fix fused (decoded)
    v_last: np.ndarray | None = None        # wire fields of the last state answered


@dataclass
class LawState:
    """What the law flies with: its parameters (flattened), its kernels, its state, the command."""

    params: ControllerParams
    kind: int                               # ControllerKind value
    pc: np.ndarray                          # params.flatten(period)
    cmds: np.ndarray                        # the scenario's command schedule
    h0: float                               # the schedule's initial altitude [m]
    u_fixed: np.ndarray                     # [δ2LR, δ3, throttle]: the scenario's fixed effectors
    law: Law                                # params.flying_law()
    kernels: Any                            # its step functions (autopilot.law_kernels.kernels_for)
    s_ctrl: np.ndarray                      # the law's state, then the reference slots (autopilot.law)
    h_cmd_override: float | None = None     # a ground station's altitude target [m] (None: the schedule)


@dataclass
class PredictorState:
    """The loop delay predicted over and the elevators the simulator holds meanwhile."""

    delay_s: float = 0.0                    # loop delay predicted over [s of sim time]
    n_pred: int = 0                         # ... in periods
    lead_pending: int = 0                   # periods the reference filter is still to lead by
    beyond_delay_margin: bool = False
    delay_candidate: tuple[int, int] = (0, 0)   # (n, TIMESYNC answers in a row that asked for it)
    ring: np.ndarray = field(default_factory=lambda: np.zeros(RING))   # elevator sent per state [rad]
    pos: int = 0                            # states booked in ``ring``


@dataclass
class FailsafeState:
    """Stale stream, re-initialisation, bumpless fade and the numerical guard's latch."""

    stale_timeout_s: float                  # [s of the shell's clock]
    reinit_gap_us: int                      # a longer jump in time_usec re-initialises
    recovery_steps: int                     # fade length after a re-initialisation
    engage_hold_steps: int                  # trim (or the held output) kept before the fade
    engage_fade_steps: int                  # fade length at engagement
    trim_delta_rad: float                   # δ1LR of level flight (:func:`autopilot.control_step.trim_elevator_rad`)
    last_rx_s: float | None = None          # shell clock at the last state (None: not armed)
    stale: bool = False
    stale_events: int = 0
    reinits: int = 0
    repeats: int = 0                        # states repeated (answered again, not stepped)
    gap_steps: int = 0                      # states stepped through (interpolated) over gaps
    fault: Fault = Fault.NONE               # first fault, latched
    faults: Counter = field(default_factory=Counter)
    delta_out_rad: float | None = None      # elevator last sent [rad]
    events: list[str] = field(default_factory=list)   # event lines for the shell (bounded)
    trim_sent_s: float | None = None        # shell clock of the last stale-stream trim frame
    fade_from: float = 0.0                  # elevator held [rad], faded from
    fade_left: int = 0
    fade_steps: int = 0
    hold_left: int = 0
    flown: tuple[int, float] | None = None  # (time_usec, δ1LR [rad]) the simulator said it holds
    blend_rad_s: float = BLEND_RAD_S        # ω_b of a rejoin blend (:func:`autopilot.rejoin.blend`; 0: none)

    def held_rad(self) -> float:
        """The elevator to hold [rad]: the last one sent, trim before any."""
        return self.delta_out_rad if self.delta_out_rad is not None else self.trim_delta_rad

    def flown_rad(self, time_usec: int) -> float | None:
        """The elevator the simulator reported holding (ACTUATOR_OUTPUT_STATUS) within
        ``reinit_gap_us`` before ``time_usec`` [rad], else None."""
        if self.flown is None or not 0 <= time_usec - self.flown[0] <= self.reinit_gap_us:
            return None
        return self.flown[1]


class VehicleState(NamedTuple):
    """The vehicle as the autopilot knows it at its last control step, in SI (:class:`Snapshot`'s
    ``state``): state mode the HIL_STATE answered (its wire quantisation is what the autopilot
    received, so it stays), sensors mode the INS estimate (wings level; the last fix's
    position), unquantised. MAVLink's units are the ground-station codec's business."""

    time_usec: int                 # sim time of the step [µs]
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    rollspeed_rad_s: float
    pitchspeed_rad_s: float
    yawspeed_rad_s: float
    lat_deg: float                 # 0 and 0: no position yet
    lon_deg: float
    alt_m: float                   # above mean sea level [m]
    v_n_m_s: float                 # velocity, north-east-down [m/s]
    v_e_m_s: float
    v_d_m_s: float
    f_x_m_s2: float                # body specific force [m/s²]
    f_y_m_s2: float
    f_z_m_s2: float

    @classmethod
    def received(cls, t_us: int, v: np.ndarray) -> VehicleState:
        """State mode: the HIL_STATE wire fields ``v`` answered, to SI (as the compiled step
        reads them: :func:`sitl.link.hil.wire_to_measurement`'s factors)."""
        v = v.tolist()
        g = hil.G0_M_S2 * 1e-3
        return cls(t_us, *v[1:7], v[7] * 1e-7, v[8] * 1e-7, v[9] * 1e-3, v[10] * 1e-2, v[11] * 1e-2,
                   v[12] * 1e-2, v[13] * g, v[14] * g, v[15] * g)

    @classmethod
    def estimated(cls, t_us: int, s_ins: np.ndarray, gps_last: np.ndarray | None) -> VehicleState:
        """Sensors mode: the INS estimate (wings level; lat/lon of the last fix, 0 before one), SI."""
        m = ins.measurement(s_ins)
        g = gps_last
        lat, lon = (0.0, 0.0) if g is None else (float(g[hil.GPS_LAT_DEG]), float(g[hil.GPS_LON_DEG]))
        return cls(t_us, 0.0, float(m[M_PITCH]), float(s_ins[ins.S_PSI]), 0.0, float(m[M_Q]), 0.0, lat, lon,
                   float(m[M_H]), float(m[M_VN]), float(m[M_VE]), float(m[M_VD]), float(m[M_FX]), 0.0, float(m[M_FZ]))


class Snapshot(NamedTuple):
    """What a ground station may see of an :class:`AutopilotCore` between two control steps
    (read-only, built by :meth:`AutopilotCore.snapshot` from the core's own state)."""

    time_usec: int                 # sim time of the last control step [µs]; -1 before the first
    steps: int                     # control steps taken
    state: VehicleState | None     # the last HIL_STATE answered (sensors mode: the INS estimate), SI
    out: tuple | None              # last controller output row (autopilot.signals order)
    controls: tuple                # the 16 normalised controls of the last reply (float32 values)
    channels: tuple                # controls[] index of (δ1LR, δ2LR, δ3, throttle)
    h_cmd_m: float                 # altitude command in force (schedule or ground station) [m]
    eso_err: tuple | None          # (μ − μ̂ [rad], q − q̂ [rad/s]) of the ESO law, else None
    hil_silent_s: float            # shell clock since the last HIL_STATE [s] (inf before, or no now)
    stale: bool                    # the stale-stream failsafe is in force (:meth:`AutopilotCore.handle_timer`)
    kind: int                      # ControllerKind flying
    hil_rejected: int              # HIL datagrams refused
    sensors_health: int = -1       # SYS_STATUS health bits of the sensor units (sensors mode), -1 state mode



__all__ = ["EstimatorState", "FailsafeState", "LawState", "PredictorState", "Snapshot", "VehicleState"]
