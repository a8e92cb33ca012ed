"""Column names of the time histories both sides record (one row per control step).

The tables live beside the cores that fill them (:mod:`sitl.history`, :mod:`autopilot.signals`);
this module names both for telemetry and pairs their rows.
"""

import numpy as np

from autopilot.signals import NAMES as AUTOPILOT_COLUMNS
from autopilot.signals import UNITS as AUTOPILOT_UNITS
from sitl.history import (  # noqa: F401  (the simulator core's table, named here for telemetry)
    C_ALPHA,
    C_D1,
    C_D2,
    C_D3,
    C_DMU,
    C_DMU_EXT,
    C_DQ,
    C_DQ_EXT,
    C_H,
    C_MU,
    C_Q,
    C_T,
    C_THETA,
    N_SIM,
    SIM_COLUMNS,
    SIM_TABLE,
    SIM_UNITS,
)

__all__ = ["SIM_COLUMNS", "SIM_UNITS", "AUTOPILOT_COLUMNS", "AUTOPILOT_UNITS", "N_SIM", "pair_rows"]


def pair_rows(n_sim: int, n_ap: int, ap_time_us: np.ndarray | None,
              period_us: int) -> tuple[np.ndarray, np.ndarray]:
    """(sim row indices, autopilot row indices) of the steps both sides recorded.

    Sim row k is the step that starts at k·period; the autopilot records one row per state it
    answered, stamped with the state's time_usec. In lockstep that is every step in order;
    in real time a lost state has no autopilot row, so the rows are matched on time, not on
    index (a repeated time pairs its first row only). Without times (an older run) they are
    paired by index up to the shorter history.
    """
    if ap_time_us is None or len(ap_time_us) != n_ap:
        n = min(n_sim, n_ap)
        return np.arange(n), np.arange(n)
    t = np.asarray(ap_time_us, dtype=np.int64)
    k = t // period_us
    keep = np.flatnonzero((t % period_us == 0) & (k >= 0) & (k < n_sim))
    if keep.size:
        first = np.concatenate(([True], np.diff(k[keep]) > 0))
        keep = keep[first]
    return k[keep], keep
