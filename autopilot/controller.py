"""The autopilot's one typed parameter set and the compiled per-step entry point.

``ControllerParams`` groups every block's parameters (law, both ESOs, the FTCD, reference
filter, estimator, both comparators, the nominal model the law believes) and selects the
controller with one parameter (``kind``: ESO backstepping, adaptive command-filtered
backstepping, cascaded PID). ``flatten`` lays them out in one float64 array for the
kernels; ``parameter_table`` gives (MAVLink name, value, bounds, unit, doc) rows in index
order for the ground-station parameter protocol.

    h_cmd ─► reference filter ─► h_d, ḣ_d ─┐
    HIL_STATE ─► estimator ─► h, μ, θ, q ──┼─► controller (kind) ─► δ1LR ─► HIL_ACTUATOR_CONTROLS
    (or HIL_SENSOR + HIL_GPS ─► INS ─► estimator: :mod:`autopilot.ins`)
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from autopilot import acfb, eso_backstepping, pid
from autopilot import signals as sig
from autopilot.acfb import ACFBParams
from autopilot.backstepping import LawParams
from autopilot.command_filter import discretise as cf_discretise
from autopilot.differentiator import FTCDParams
from autopilot.eso import ESO_MU_SECTION5, ESO_Q_SECTION5, ESOParams
from autopilot.estimator import E_Q, E_THETA, EstimatorParams, estimator_step
from autopilot.ins import INSParams
from autopilot.pid import PIDParams
from autopilot.predictor import LinkParams
from autopilot.reference import ReferenceParams
from autopilot.reference import discretise as ref_discretise
from sitl.aircraft import AircraftParams
from sitl.parameters import ParamBlock, ParameterError


class ControllerKind(enum.IntEnum):
    """Which control law flies (also the HEARTBEAT custom mode)."""

    ESO = 0     # proposed: FTCD + ESO + backstepping (Figure 2)
    ACFB = 1    # adaptive command-filtered backstepping
    PID = 2     # cascaded PID

    @classmethod
    def parse(cls, name: str) -> ControllerKind:
        try:
            return cls[name.upper()]
        except KeyError:
            raise ParameterError(f"unknown controller {name!r}; use one of eso, acfb, pid") from None


# Flat layout (hard-coded so compiled caches never see a stale layout; checked below).
O_LAW, O_EMU, O_EQ, O_FTCD, O_REFZ, O_EST, O_ACFB, O_CFZ, O_PID, O_NOM, O_LINK, O_INS, N_FLAT = (
    0, 6, 11, 16, 21, 27, 34, 45, 51, 65, 89, 92, 109)
N_CTRL_STATE = max(eso_backstepping.N_STATE, acfb.N_STATE, pid.N_STATE)

#: (attribute, MAVLink prefix) of the tunable blocks, in parameter-index order.
BLOCKS = (("law", ""), ("eso_mu", "EMU_"), ("eso_q", "EQ_"), ("ftcd", ""), ("reference", ""),
          ("estimator", ""), ("acfb", ""), ("pid", ""), ("link", ""), ("ins", ""))


@dataclass(frozen=True)
class ControllerParams:
    """Everything the autopilot is configured with; every field bounded (ParamBlock)."""

    kind: ControllerKind = ControllerKind.ESO
    law: LawParams = field(default_factory=LawParams)
    eso_mu: ESOParams = ESO_MU_SECTION5
    eso_q: ESOParams = ESO_Q_SECTION5
    ftcd: FTCDParams = field(default_factory=FTCDParams)
    reference: ReferenceParams = field(default_factory=ReferenceParams)
    estimator: EstimatorParams = field(default_factory=EstimatorParams)
    acfb: ACFBParams = field(default_factory=ACFBParams)
    pid: PIDParams = field(default_factory=PIDParams)
    nominal: AircraftParams = field(default_factory=AircraftParams)
    link: LinkParams = field(default_factory=LinkParams)
    ins: INSParams = field(default_factory=INSParams)    # flown only from raw sensors

    def flatten(self, period_s: float) -> np.ndarray:
        """The kernel array for control period ``period_s`` (filters discretised for it)."""
        parts = [self.law.to_array(), self.eso_mu.to_array(), self.eso_q.to_array(),
                 self.ftcd.to_array(), ref_discretise(self.reference, period_s),
                 self.estimator.to_array(), self.acfb.to_array(),
                 cf_discretise(self.acfb.omega_rad_s, self.acfb.zeta, period_s),
                 self.pid.to_array(), self.nominal.to_array(), self.link.to_array(),
                 self.ins.to_array()]
        flat = np.concatenate(parts)
        assert flat.size == N_FLAT
        return flat

    def parameter_table(self) -> list[tuple[str, float, float, float, str, str]]:
        """(MAVLink name, value, min, max, unit, description) in index order."""
        rows = [("CTRL_KIND", float(self.kind), 0.0, 2.0, "-", "0 ESO, 1 ACFB, 2 PID")]
        for attr, prefix in BLOCKS:
            block: ParamBlock = getattr(self, attr)
            for f in dataclasses.fields(block):
                info = f.metadata["info"]
                rows.append((prefix + info.mav_name, getattr(block, f.name), info.lo, info.hi,
                             info.unit, info.doc))
        return rows

    def with_parameter(self, mav_name: str, value: float) -> ControllerParams:
        """A copy with one parameter (by MAVLink name) set; raises ParameterError if invalid."""
        if mav_name == "CTRL_KIND":
            if value not in (0.0, 1.0, 2.0):
                raise ParameterError("CTRL_KIND must be 0 (ESO), 1 (ACFB) or 2 (PID)")
            return dataclasses.replace(self, kind=ControllerKind(int(value)))
        for attr, prefix in BLOCKS:
            block: ParamBlock = getattr(self, attr)
            for f in dataclasses.fields(block):
                if prefix + f.metadata["info"].mav_name == mav_name:
                    return dataclasses.replace(self, **{attr: block.replace(**{f.name: value})})
        raise ParameterError(f"no parameter named {mav_name!r}")


def _check_layout() -> None:
    sizes = [len(dataclasses.fields(LawParams)), len(dataclasses.fields(ESOParams)),
             len(dataclasses.fields(ESOParams)), len(dataclasses.fields(FTCDParams)), 6,
             len(dataclasses.fields(EstimatorParams)), len(dataclasses.fields(ACFBParams)), 6,
             len(dataclasses.fields(PIDParams)), len(dataclasses.fields(AircraftParams)),
             len(dataclasses.fields(LinkParams)), len(dataclasses.fields(INSParams))]
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    expected = (O_LAW, O_EMU, O_EQ, O_FTCD, O_REFZ, O_EST, O_ACFB, O_CFZ, O_PID, O_NOM, O_LINK, O_INS, N_FLAT)
    if tuple(int(o) for o in offsets) != expected:
        raise RuntimeError(f"controller flat layout out of date: {offsets} != {expected}")


_check_layout()


@njit(cache=True)
def controller_step(kind: int, pc: np.ndarray, s: np.ndarray, est: np.ndarray, h_cmd: float,
                    period_s: float):
    """(new controller state, output vector) for the selected controller."""
    nominal = pc[O_NOM:O_LINK]
    ref_zoh = pc[O_REFZ:O_REFZ + 6]
    if kind == 0:
        ns, out = eso_backstepping.step(pc[O_LAW:O_EMU], pc[O_EMU:O_EQ], pc[O_EQ:O_FTCD],
                                        pc[O_FTCD:O_REFZ], ref_zoh, nominal,
                                        s[:eso_backstepping.N_STATE], est, h_cmd, period_s)
    elif kind == 1:
        ns, out = acfb.step(pc[O_ACFB:O_CFZ], pc[O_CFZ:O_PID], ref_zoh, nominal,
                            s[:acfb.N_STATE], est, h_cmd, period_s)
    else:
        ns, out = pid.step(pc[O_PID:O_NOM], ref_zoh, nominal, s[:pid.N_STATE], est, h_cmd,
                           period_s)
    full = s.copy()
    full[:ns.size] = ns
    out[sig.THETA_EST] = est[E_THETA]
    out[sig.Q_EST] = est[E_Q]
    return full, out


@njit(cache=True)
def estimate(pc: np.ndarray, s_est: np.ndarray, meas: np.ndarray, period_s: float):
    """Estimator step with the configured gains and the nominal airspeed."""
    return estimator_step(pc[O_EST:O_ACFB], s_est, meas, pc[O_NOM + 6], period_s)
