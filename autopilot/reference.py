"""Reference filter of Section 5: h_d = 0.02/(s² + 0.3 s + 0.02) · h_cmd.

Discretised exactly for a command held over each control period (zero-order hold), so the
result does not depend on the control rate beyond the command's own timing. State
[h_d, ḣ_d]; the filter starts at rest at the initial altitude.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.linalg import expm

from sitl.parameters import ParamBlock, param
from sitl.scenario import command_at


@dataclass(frozen=True)
class ReferenceParams(ParamBlock):
    """ω_n² / (s² + 2ζω_n s + ω_n²) with the paper's ω_n² = 0.02, 2ζω_n = 0.3."""

    wn2: float = param(0.02, 1e-4, 100.0, "rad^2/s^2", "ω_n² of the command filter", "REF_WN2")
    two_zeta_wn: float = param(0.3, 1e-4, 100.0, "rad/s", "2ζω_n of the command filter", "REF_2ZW")


def discretise(p: ReferenceParams, period_s: float) -> np.ndarray:
    """ZOH transition [Φ (2×2), Γ (2)] flattened to 6 floats for :func:`reference_step`."""
    a = np.array([[0.0, 1.0], [-p.wn2, -p.two_zeta_wn]])
    b = np.array([[0.0], [p.wn2]])
    m = np.zeros((3, 3))
    m[:2, :2] = a * period_s
    m[:2, 2:] = b * period_s
    e = expm(m)
    return np.concatenate([e[:2, :2].ravel(), e[:2, 2]])


@njit(cache=True, error_model="numpy", inline="always")
def reference_step(phi_gamma: np.ndarray, s: np.ndarray, h_cmd: float) -> np.ndarray:
    """[h_d, ḣ_d] one period later with ``h_cmd`` held."""
    out = np.empty(2)
    out[0] = phi_gamma[0] * s[0] + phi_gamma[1] * s[1] + phi_gamma[4] * h_cmd
    out[1] = phi_gamma[2] * s[0] + phi_gamma[3] * s[1] + phi_gamma[5] * h_cmd
    return out


@njit(cache=True, error_model="numpy", inline="always")
def reference_advance(phi_gamma: np.ndarray, s: np.ndarray, h_cmd_prev: float, h_m: float,
                      first: bool) -> np.ndarray:
    """[h_d, ḣ_d] of this control step: at rest at the measured altitude ``h_m`` on the first
    step, else one period of the filter on the command held since the last step."""
    if first:
        out = np.empty(2)
        out[0] = h_m
        out[1] = 0.0
        return out
    return reference_step(phi_gamma, s, h_cmd_prev)


@njit(cache=True, error_model="numpy")
def scheduled_reference(phi_gamma: np.ndarray, cmds: np.ndarray, h_start: float, h0: float, period_us: int,
                        steps: int) -> np.ndarray:
    """The scenario's reference, steps × [h_d, ḣ_d, command held since the last step]: the
    filter at rest at ``h_start`` at t = 0, stepped once a period on the scheduled command
    (``cmds`` as :func:`sitl.scenario.command_at` reads them). The tracking error's h_d
    (:func:`sitl.flight.tracking.ideal_reference`) and where a rejoining autopilot finds the
    reference it had been flying (:class:`autopilot.core.AutopilotCore`)."""
    out = np.empty((steps, 3))
    s = np.array([h_start, 0.0])
    cmd_prev = h0
    for k in range(steps):
        if k:
            s = reference_step(phi_gamma, s, cmd_prev)
        out[k, 0] = s[0]
        out[k, 1] = s[1]
        out[k, 2] = cmd_prev
        cmd_prev = command_at(cmds, k * period_us * 1e-6, h0)
    return out
