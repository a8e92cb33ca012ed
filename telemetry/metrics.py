"""Flight metrics from the two time histories (simulator truth, autopilot outputs)."""

from __future__ import annotations

import math

import numpy as np

from autopilot import signals as sig
from sitl.aircraft import R2D
from telemetry import history as hc


def _max_abs(a: np.ndarray) -> float:
    return float(np.max(np.abs(a))) if a.size else float("nan")


def compute(sim: np.ndarray, ap: np.ndarray, diverged: bool, duration_s: float,
            pulse_start_s: float = 60.0) -> dict:
    """Metrics of ``fly --json``'s contract (docs/results.md) plus the flight-core acceptance figures.

    Tracking error is true altitude minus the autopilot's h_d at the same step; elevator
    figures use the applied deflection; "after 2 s" windows exclude the ESO/FTCD start-up.
    """
    t = sim[:, hc.C_T]
    err = sim[:, hc.C_H] - ap[:, sig.H_D]
    after2 = t > 2.0
    after20 = t > 20.0
    d1 = sim[:, hc.C_D1]
    tv = float(np.sum(np.abs(np.diff(d1[t >= 2.0])))) * R2D if np.count_nonzero(t >= 2.0) > 1 else 0.0
    alpha = sim[:, hc.C_ALPHA]
    e_mu = sim[after2, hc.C_DMU] - ap[after2, sig.D_MU_HAT]
    e_q = sim[after2, hc.C_DQ] - ap[after2, sig.D_Q_HAT]
    post_pulse = t >= pulse_start_s
    m = {
        "max_abs_error_m": _max_abs(err),
        "max_abs_error_after_20s_m": _max_abs(err[after20]),
        "rms_error_m": float(np.sqrt(np.mean(err**2))) if err.size else float("nan"),
        "max_abs_elevator_deg": _max_abs(d1) * R2D,
        "elevator_total_variation_deg": tv,
        "peak_abs_q_after_2s_deg_s": _max_abs(sim[after2, hc.C_Q]) * R2D,
        "alpha_min_deg": float(np.min(alpha)) * R2D if alpha.size else float("nan"),
        "alpha_max_deg": float(np.max(alpha)) * R2D if alpha.size else float("nan"),
        "eso_mu_max_abs_error_after_2s": _max_abs(e_mu),
        "eso_mu_rms_error_after_2s": float(np.sqrt(np.mean(e_mu**2))) if e_mu.size else float("nan"),
        "eso_q_max_abs_error_after_2s": _max_abs(e_q),
        "eso_q_rms_error_after_2s": float(np.sqrt(np.mean(e_q**2))) if e_q.size else float("nan"),
        "d_mu_rms_after_2s": float(np.sqrt(np.mean(sim[after2, hc.C_DMU] ** 2))) if e_mu.size else float("nan"),
        "d_q_rms_after_2s": float(np.sqrt(np.mean(sim[after2, hc.C_DQ] ** 2))) if e_q.size else float("nan"),
        "max_abs_error_after_pulse_m": _max_abs(err[post_pulse]),
        "survived_pulse": bool((not diverged) and t.size > 1
                               and t[-1] + (t[1] - t[0]) >= min(duration_s, pulse_start_s + 1.0) - 1e-6),
        "diverged": bool(diverged),
        "sim_seconds": float(t[-1] + (t[1] - t[0])) if t.size > 1 else 0.0,
    }
    m.update(estimation_error(sim, ap))
    return m


#: (metric name part, autopilot column, simulator column, unit suffix) of the estimates the
#: law flies on (:mod:`autopilot.signals`), against the simulator's truth.
ESTIMATES = (("h", sig.H_EST, hc.C_H, "m"), ("mu", sig.MU_EST, hc.C_MU, "rad"),
             ("theta", sig.THETA_EST, hc.C_THETA, "rad"), ("q", sig.Q_EST, hc.C_Q, "rad_s"))


def estimation_error(sim: np.ndarray, ap: np.ndarray) -> dict:
    """Estimate − truth after 2 s for h, μ, θ, q: ``est_<x>_max_abs_error_after_2s_<unit>`` and
    ``est_<x>_rms_error_after_2s_<unit>``. Rows are paired as in :func:`compute` (the same
    step; a two-process run pairs them on time_usec first, :func:`telemetry.history.pair_rows`).
    An autopilot history from before θ̂, q̂ were recorded gives NaN for those."""
    after2 = sim[:, hc.C_T] > 2.0
    out = {}
    for name, i_ap, i_sim, unit in ESTIMATES:
        if ap.shape[1] > i_ap and np.any(after2):
            e = ap[after2, i_ap] - sim[after2, i_sim]
            mx, rms = _max_abs(e), float(np.sqrt(np.mean(e ** 2)))
        else:
            mx = rms = float("nan")
        out[f"est_{name}_max_abs_error_after_2s_{unit}"] = mx
        out[f"est_{name}_rms_error_after_2s_{unit}"] = rms
    return out


#: Either side of the pitch-moment pulse, the windows :func:`pulse_response` compares [s] (the
#: paper's slow d_mu sine has a period of 21 s and keeps moving the error: a longer window
#: measures it, not the pulse).
PULSE_WINDOW_S = 10.0
#: The settling band is this multiple of the largest |e| in the window before the pulse: the
#: disturbances keep moving the error, so "back to what it was" needs a margin [-].
PULSE_SETTLE_FACTOR = 2.0
#: The smallest settling band [m]: 1 mm, below the paper law's own pre-pulse error (0.9 mm at
#: 1 kHz from HIL_STATE), so its settling is measured against that error, not a coarser floor.
PULSE_SETTLE_FLOOR_M = 0.001


def pulse_response(t: np.ndarray, err: np.ndarray, q: np.ndarray, pulse_start_s: float,
                   window_s: float = PULSE_WINDOW_S) -> dict:
    """How a flight took the pitch-moment pulse starting at ``pulse_start_s`` [s].

    ``before_max_abs_m`` / ``after_max_abs_m``: max |e| over [t_p − W, t_p) and [t_p, t_p + W)
    (W = ``window_s``); the settling band B = max(2 · ``before_max_abs_m``, 1 mm)
    (:data:`PULSE_SETTLE_FACTOR`, :data:`PULSE_SETTLE_FLOOR_M`: twice the error the flight
    already had before the pulse); ``settle_s``: the time from t_p to the first row after
    which |e| stays ≤ B up to t_p + W (0: it never left B; NaN: still outside B at the end of
    the window, or no rows there); ``q_peak_deg_s``: max |q| over [t_p, t_p + W)."""
    pre = (t >= pulse_start_s - window_s) & (t < pulse_start_s)
    post = (t >= pulse_start_s) & (t < pulse_start_s + window_s)
    if not np.any(pre) or not np.any(post):
        return {"before_max_abs_m": math.nan, "after_max_abs_m": math.nan, "settle_s": math.nan,
                "q_peak_deg_s": math.nan}
    band = max(PULSE_SETTLE_FACTOR * float(np.max(np.abs(err[pre]))), PULSE_SETTLE_FLOOR_M)
    tp, ep = t[post], np.abs(err[post])
    outside = np.nonzero(ep > band)[0]
    if outside.size == 0:
        settle = 0.0
    elif outside[-1] == ep.size - 1:
        settle = math.nan
    else:
        settle = float(tp[outside[-1] + 1] - pulse_start_s)
    return {"before_max_abs_m": float(np.max(np.abs(err[pre]))), "after_max_abs_m": float(np.max(ep)),
            "settle_s": settle, "q_peak_deg_s": float(np.degrees(np.max(np.abs(q[post]))))}


def pulse_metrics(sim: np.ndarray, ap: np.ndarray, pulse_start_s: float) -> dict:
    """:func:`pulse_response` of the tracking error h − h_d, keys prefixed ``pulse_``."""
    t, err = sim[:, hc.C_T], sim[:, hc.C_H] - ap[:, sig.H_D]
    return {f"pulse_{k}": v for k, v in pulse_response(t, err, sim[:, hc.C_Q], float(pulse_start_s)).items()}
