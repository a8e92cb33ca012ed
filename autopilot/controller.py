"""The autopilot's one typed parameter set.

``ControllerParams`` groups every block's parameters (law, both ESOs, the FTCD, reference
filter, estimator, both comparators, the nominal model the law believes, and the gains of
a law loaded with ``--controller package.module:Name``) and selects the law with one
parameter (``kind``: ESO backstepping, adaptive command-filtered backstepping, cascaded PID,
or the loaded law). ``flatten`` lays them out in one float64 array for the kernels: the
autopilot's blocks first (offsets derived from the blocks, below), then the flying law's
own (:meth:`autopilot.law.Law.arrays`); ``parameter_table`` gives (MAVLink name, value,
bounds, unit, doc) rows in index order for the ground-station parameter protocol.

    h_cmd ─► reference filter ─► h_d, ḣ_d, ḧ_d ─┐
    HIL_STATE ─► estimator ─► h, μ, θ, q ───────┼─► law (autopilot.law) ─► δ1LR ─► HIL_ACTUATOR_CONTROLS
    (or HIL_SENSOR + HIL_GPS ─► INS ─► estimator: :mod:`autopilot.ins`)
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from autopilot.backstepping import LawParams
from autopilot.differentiator import FTCDParams
from autopilot.eso import ESO_MU_SECTION5, ESO_Q_SECTION5, ESOParams
from autopilot.estimator import EstimatorParams, estimator_step
from autopilot.ins import INSParams
from autopilot.law import Law, LawError
from autopilot.laws import acfb, eso, pid
from autopilot.laws.acfb import ACFBParams
from autopilot.laws.pid import PIDParams
from autopilot.predictor import LinkParams
from autopilot.reference import ReferenceParams
from autopilot.reference import discretise as ref_discretise
from sitl.aircraft import P_V, AircraftParams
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
            raise ParameterError(f"unknown controller {name!r}; use one of eso, acfb, pid or "
                                 f"package.module:Name") from None


#: CTRL_KIND (and the HEARTBEAT custom mode) of a loaded law (ControllerParams.custom).
CUSTOM_KIND = 3


#: The built-in laws by kind (a table, not a dispatch: each is an autopilot.law.Law).
BUILTIN = {ControllerKind.ESO: eso.LAW, ControllerKind.ACFB: acfb.LAW, ControllerKind.PID: pid.LAW}

#: (attribute, MAVLink prefix) of the tunable blocks, in parameter-index order.
BLOCKS = (("law", ""), ("eso_mu", "EMU_"), ("eso_q", "EQ_"), ("ftcd", ""), ("reference", ""),
          ("estimator", ""), ("acfb", ""), ("pid", ""), ("link", ""), ("ins", ""))

# Flat layout of the autopilot's own blocks (offsets derived from the blocks; the flying
# law's parameters follow from O_LAW): the reference filter's ZOH transition (6) and its
# continuous (ω_n², 2ζω_n) (2), the estimator, the nominal aircraft, the link, the INS.
_SIZES = (6, len(ReferenceParams.table()), len(EstimatorParams.table()), len(AircraftParams.table()),
          len(LinkParams.table()), len(INSParams.table()))
O_REFZ, O_REFC, O_EST, O_NOM, O_LINK, O_INS, O_LAW = (int(o) for o in np.concatenate([[0], np.cumsum(_SIZES)]))


@dataclass(frozen=True)
class ControllerParams:
    """Everything the autopilot is configured with; every field bounded (ParamBlock).
    ``custom``: the ``package.module:Name`` of a loaded law (:func:`autopilot.law.load`) and
    ``gains`` its parameters; it flies instead of ``kind`` while ``fly_custom`` (CTRL_KIND 3)."""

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
    custom: str = ""
    gains: ParamBlock | None = None
    fly_custom: bool = False

    def __post_init__(self) -> None:
        if self.fly_custom and not self.custom:
            raise ParameterError("CTRL_KIND 3 flies a loaded law: start with --controller package.module:Name")

    @classmethod
    def for_controller(cls, name: str) -> ControllerParams:
        """Defaults flying ``name``: eso, acfb, pid or package.module:Name (loaded and checked:
        :class:`autopilot.law.LawError` says what to fix)."""
        if ":" not in name:
            return cls(kind=ControllerKind.parse(name))
        from autopilot.law import load

        law = load(name)
        return cls(custom=law.name, gains=law.params, fly_custom=True)

    @property
    def kind_value(self) -> int:
        """CTRL_KIND: the ControllerKind flying, or CUSTOM_KIND for the loaded law."""
        return CUSTOM_KIND if self.fly_custom else int(self.kind)

    @property
    def controller(self) -> str:
        """The flying law's name: eso, acfb, pid or package.module:Name."""
        return self.custom if self.fly_custom else self.kind.name.lower()

    def flying_law(self) -> Law:
        """The :class:`autopilot.law.Law` that flies."""
        if self.fly_custom:
            from autopilot.law import load

            return load(self.custom)
        return BUILTIN[self.kind]

    def defaults(self) -> ControllerParams:
        """The defaults of the same law (a loaded one's gains at their defaults)."""
        if not self.custom:
            return ControllerParams(kind=self.kind)
        from autopilot.law import load

        return ControllerParams(kind=self.kind, custom=self.custom, gains=load(self.custom).params,
                                fly_custom=self.fly_custom)

    def flatten(self, period_s: float) -> np.ndarray:
        """The kernel array for control period ``period_s`` (filters discretised for it)."""
        ref = self.reference
        parts = [ref_discretise(ref, period_s), ref.to_array(), self.estimator.to_array(),
                 self.nominal.to_array(), self.link.to_array(), self.ins.to_array()]
        head = np.concatenate(parts)
        assert head.size == O_LAW
        return np.concatenate([head, self.flying_law().arrays(self, period_s)])

    def _blocks(self):
        """(block, prefix) of every tunable block, in parameter-index order."""
        out = [(getattr(self, attr), prefix) for attr, prefix in BLOCKS]
        if self.gains is not None:
            out.append((self.gains, ""))
        return out

    def parameter_table(self) -> list[tuple[str, float, float, float, str, str]]:
        """(MAVLink name, value, min, max, unit, description) in index order."""
        hi = 3.0 if self.custom else 2.0
        rows = [("CTRL_KIND", float(self.kind_value), 0.0, hi, "-",
                 "0 ESO, 1 ACFB, 2 PID" + (f", 3 {self.custom}" if self.custom else ""))]
        for block, prefix in self._blocks():
            for f in dataclasses.fields(block):
                info = f.metadata["info"]
                rows.append((prefix + info.mav_name, getattr(block, f.name), info.lo, info.hi,
                             info.unit, info.doc))
        return rows

    def with_parameter(self, mav_name: str, value: float) -> ControllerParams:
        """A copy with one parameter (by MAVLink name) set; raises ParameterError if invalid."""
        if mav_name == "CTRL_KIND":
            allowed = (0.0, 1.0, 2.0, 3.0) if self.custom else (0.0, 1.0, 2.0)
            if value not in allowed:
                raise ParameterError("CTRL_KIND must be 0 (ESO), 1 (ACFB) or 2 (PID)"
                                     + (f" or 3 ({self.custom})" if self.custom else ""))
            if value == CUSTOM_KIND:
                return dataclasses.replace(self, fly_custom=True)
            return dataclasses.replace(self, kind=ControllerKind(int(value)), fly_custom=False)
        for attr, prefix in BLOCKS:
            block: ParamBlock = getattr(self, attr)
            for f in dataclasses.fields(block):
                if prefix + f.metadata["info"].mav_name == mav_name:
                    return dataclasses.replace(self, **{attr: block.replace(**{f.name: value})})
        if self.gains is not None:
            for f in dataclasses.fields(self.gains):
                if f.metadata["info"].mav_name == mav_name:
                    return dataclasses.replace(self, gains=self.gains.replace(**{f.name: value}))
        raise ParameterError(f"no parameter named {mav_name!r}")


def state_size(params: ControllerParams) -> int:
    """Length of the controller state: the flying law's, then the autopilot's reference slots."""
    from autopilot.law import N_REF

    return params.flying_law().n_state + N_REF


@njit(cache=True, error_model="numpy", inline="always")
def estimate(pc: np.ndarray, s_est: np.ndarray, meas: np.ndarray, period_s: float):
    """Estimator step with the configured gains and the nominal airspeed."""
    return estimator_step(pc[O_EST:O_NOM], s_est, meas, pc[O_NOM + P_V], period_s)


__all__ = ["BLOCKS", "BUILTIN", "CUSTOM_KIND", "O_EST", "O_INS", "O_LAW", "O_LINK", "O_NOM", "O_REFC", "O_REFZ",
           "ControllerKind", "ControllerParams", "LawError", "estimate", "state_size"]
