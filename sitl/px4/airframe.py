"""PX4's output layout read from its airframe files and parameters: which HIL_ACTUATOR_CONTROLS
channel is which surface of ours, with what sign, not guessed.

What PX4 v1.14 SITL puts in ``controls[i]`` (sources at v1.14.0):

* ``controls[i]`` = ``actuator_outputs_sim.output[i]`` (``src/modules/simulation/
  simulator_mavlink/SimulatorMavlink.cpp``, ``actuator_controls_from_outputs``; 0 for every
  channel while disarmed).
* Output i is produced by ``pwm_out_sim`` whose parameter prefix in SITL is ``PWM_MAIN``
  (``src/modules/simulation/pwm_out_sim/module_sim.yaml``; the HITL build's is ``HIL_ACT``,
  ``module_hil.yaml``): ``PWM_MAIN_FUNC{i+1}`` is output i's function
  (``src/lib/mixer_module/output_functions.yaml``: Motor1..12 = 101..112, Servo1..8 =
  201..208), and ``PWM_MAIN_REV`` bit i reverses it (``MixingOutput``: value → min + max − value,
  i.e. the sign flips in [−1, 1]).
* ``PWMSim::updateOutputs`` (``PWMSim.cpp``) scales a non-reversible motor to [0, 1] and
  everything else to [−1, 1].
* Servo n is control surface n − 1 of the fixed-wing allocation (``CA_SV_CS{n-1}_*``,
  ``src/modules/control_allocator/module.yaml``): ``CA_SV_CSk_TYPE`` (1 left aileron,
  2 right aileron, 3 elevator, 4 rudder, 9 left flap, 10 right flap, …) and its torque
  scaling ``CA_SV_CSk_TRQ_R/P/Y``, used as given (``ActuatorEffectivenessControlSurfaces::
  updateParams``; flaps have their torque zeroed): a positive output makes a positive
  torque about an axis whose ``TRQ`` is positive. For the elevator, ``TRQ_P`` > 0 means a
  positive output pitches the nose up (FRD: positive pitch torque).

Our effectors (``sitl.hil.ChannelMap``, normalised to [−1, 1] against their limits):

* δ1LR elevator: positive is trailing edge down, nose **down** (C_mδe = −0.18 /deg, Table 2).
  So δ1/δ1max = −sign(TRQ_P) × rev × controls[elevator] (rev −1 when the output is reversed:
  the allocator's value is the wire value reversed back). The normalised PX4 output maps on
  our ±25° (PX4 SITL has no surface angle: its outputs are normalised).
* throttle: the first motor (``CA_ROTOR0``), [0, 1] as PX4 sends it.
* δ2LR outboard tailerons and δ3 split drag rudders are symmetric surfaces (pitch and drag
  effectors of the saucer); airframe 1030 has none: its ailerons and rudder are roll and yaw
  effectors, which our longitudinal plant does not have. They are not driven by PX4: they
  keep the scenario's fixed values (``[effectors]``), as with our own law. The map still
  names PX4's aileron, rudder and flap channels (``report``) so that a flight record says
  what was left unflown.

Airframe 1030 (``1030_gazebo-classic_plane``) with ``rc.fw_defaults``: PWM_MAIN_FUNC3..9 =
204, 205, 101, 201, 202, 203, 206 and CA_SV_CS0..5 types 1, 2, 3, 4, 9, 10 give controls[2]
rudder, [3] left flap, [4] throttle, [5] left aileron, [6] right aileron, [7] elevator
(TRQ_P = +1: + nose up), [8] right flap (PWM_MAIN_REV = 256: reversed).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sitl.link import hil

MOTOR1, MOTOR_MAX = 101, 112
SERVO1, SERVO_MAX = 201, 208
#: ``CA_SV_CSk_TYPE`` values (control_allocator/module.yaml).
SURFACE_TYPES = {1: "left_aileron", 2: "right_aileron", 3: "elevator", 4: "rudder", 5: "left_elevon",
                 6: "right_elevon", 7: "left_vtail", 8: "right_vtail", 9: "left_flap", 10: "right_flap",
                 11: "airbrake", 12: "custom", 13: "left_atail", 14: "right_atail",
                 15: "single_channel_aileron", 16: "steering_wheel", 17: "left_spoiler", 18: "right_spoiler"}
#: Outputs of ``actuator_outputs`` (``NUM_ACTUATOR_OUTPUTS``) and the prefix of SITL's outputs.
N_OUTPUTS = 16
PREFIX = "PWM_MAIN"

_SET_DEFAULT = re.compile(r"^\s*param\s+set-default\s+(\w+)\s+(\S+)")
_SOURCE = re.compile(r"^\s*\.\s+\$\{R\}(\S+)")


class AirframeError(ValueError):
    """An airframe that gives no usable elevator (exit status 2)."""


def read_params(path: Path, etc_root: Path, params: dict | None = None) -> dict[str, float]:
    """The ``param set-default NAME VALUE`` lines of a PX4 startup script, the scripts it
    sources with ``. ${R}etc/...`` first (in the order the shell runs them: a later line
    wins), as numbers. ``etc_root``: the directory ``${R}`` stands for (the one holding ``etc``)."""
    params = {} if params is None else params
    for line in Path(path).read_text().splitlines():
        if (m := _SOURCE.match(line)):
            read_params(etc_root / m[1], etc_root, params)
        elif (m := _SET_DEFAULT.match(line)):
            try:
                params[m[1]] = float(m[2])
            except ValueError:
                continue        # a shell expression, not a number: not one we read
    return params


def airframe_file(etc: Path, autostart: int) -> Path:
    """``etc/init.d-posix/airframes/<autostart>_*`` (rcS's own lookup; no dotted files)."""
    hits = [p for p in sorted((Path(etc) / "init.d-posix" / "airframes").glob(f"{autostart}_*"))
            if "." not in p.name]
    if not hits:
        raise AirframeError(f"no airframe {autostart} in {etc}/init.d-posix/airframes")
    return hits[0]


def airframe_params(etc: Path, autostart: int = 1030, overrides: dict | None = None) -> dict[str, float]:
    """The parameters an airframe sets by default (with what it sources), then ``overrides``
    (a parameter file's values: they win, as ``param set`` after ``set-default``)."""
    etc = Path(etc)
    params = read_params(airframe_file(etc, autostart), etc.parent)
    params.update({k: float(v) for k, v in (overrides or {}).items()})
    return params


@dataclass(frozen=True)
class Output:
    """One PX4 output channel: index in controls[], function code, what it drives, sign."""

    index: int
    function: int
    role: str              # "motor1", "elevator", "left_aileron", …
    reversed: bool
    torque: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Px4ChannelMap:
    """PX4's HIL_ACTUATOR_CONTROLS channels → our effectors (see the module docstring).

    ``elevator``: controls[] index of the elevator; ``elevator_sign``: δ1/δ1max per unit
    of it (−1 for a non-reversed elevator with TRQ_P > 0); ``throttle``: index of the first
    motor (or None). ``outputs``: every output the airframe assigns."""

    elevator: int
    elevator_sign: float
    throttle: int | None
    outputs: tuple[Output, ...] = field(default=())
    limits: hil.ChannelMap = field(default_factory=hil.ChannelMap)

    def to_ours(self, controls: np.ndarray, sc) -> np.ndarray:
        """PX4's 16 controls → 16 controls in our default layout (:class:`sitl.hil.ChannelMap`,
        normalised): δ1 from the elevator, throttle from the motor, δ2 and δ3 the scenario's."""
        lim = self.limits
        c = np.zeros(16)
        e = float(controls[self.elevator])
        c[int(lim.ch_elevator)] = self.elevator_sign * (e if math.isfinite(e) else 0.0)
        c[int(lim.ch_taileron)] = sc.delta2_rad / lim.taileron_limit_rad
        c[int(lim.ch_rudder)] = sc.delta3_rad / lim.rudder_limit_rad
        if self.throttle is not None:
            c[int(lim.ch_throttle)] = float(controls[self.throttle])
        else:
            c[int(lim.ch_throttle)] = sc.throttle
        return c

    def elevator_rad(self, controls: np.ndarray) -> float:
        """The δ1 [rad] these PX4 controls command (clamped to ±limit, as the plant takes it)."""
        v = self.elevator_sign * float(controls[self.elevator])
        return max(-1.0, min(1.0, v)) * self.limits.elevator_limit_rad

    def report(self) -> dict:
        return {"elevator": self.elevator, "elevator_sign": self.elevator_sign, "throttle": self.throttle,
                "not_flown": {o.role: o.index for o in self.outputs if o.index not in (self.elevator, self.throttle)},
                "outputs": [{"index": o.index, "function": o.function, "role": o.role, "reversed": o.reversed}
                            for o in self.outputs]}


def channel_map(params: dict[str, float], prefix: str = PREFIX) -> Px4ChannelMap:
    """Our channel map from PX4 parameters (``airframe_params``): ``{prefix}_FUNCn``,
    ``{prefix}_REV``, ``CA_SV_CS_COUNT``, ``CA_SV_CSk_TYPE`` and ``_TRQ_R/P/Y``."""
    rev = int(params.get(f"{prefix}_REV", 0))
    n_cs = int(params.get("CA_SV_CS_COUNT", 0))
    outputs = []
    for i in range(N_OUTPUTS):
        fn = int(params.get(f"{prefix}_FUNC{i + 1}", 0))
        if MOTOR1 <= fn <= MOTOR_MAX:
            role, trq = f"motor{fn - MOTOR1 + 1}", (0.0, 0.0, 0.0)
        elif SERVO1 <= fn <= SERVO_MAX:
            k = fn - SERVO1
            if k >= n_cs:
                role, trq = f"servo{k + 1}_unallocated", (0.0, 0.0, 0.0)
            else:
                role = SURFACE_TYPES.get(int(params.get(f"CA_SV_CS{k}_TYPE", 0)), f"surface{k}")
                trq = tuple(params.get(f"CA_SV_CS{k}_TRQ_{a}", 0.0) for a in "RPY")
        else:
            continue
        outputs.append(Output(i, fn, role, bool(rev >> i & 1), trq))
    elevators = [o for o in outputs if o.role == "elevator"]
    if len(elevators) != 1:
        raise AirframeError(f"the airframe's outputs ({prefix}_FUNCn) have {len(elevators)} elevators, "
                            f"need exactly one: {[(o.index, o.role) for o in outputs]}")
    el = elevators[0]
    if el.torque[1] == 0.0:
        raise AirframeError(f"elevator on controls[{el.index}] has CA_SV_CS pitch torque 0: it pitches nothing")
    sign = -math.copysign(1.0, el.torque[1]) * (-1.0 if el.reversed else 1.0)
    motors = [o for o in outputs if o.role == "motor1"]
    return Px4ChannelMap(elevator=el.index, elevator_sign=sign,
                         throttle=motors[0].index if motors else None, outputs=tuple(outputs))


def px4_channel_map(px4_dir: Path, autostart: int = 1030, overrides: dict | None = None) -> Px4ChannelMap:
    """The channel map of airframe ``autostart`` in the PX4 package ``px4_dir`` (its ``etc``),
    with ``overrides`` (NAME → value, e.g. a parameter file's) applied."""
    return channel_map(airframe_params(Path(px4_dir) / "etc", autostart, overrides))


__all__ = ["Px4ChannelMap", "Output", "channel_map", "px4_channel_map", "airframe_params", "read_params",
           "airframe_file", "AirframeError"]
