"""PX4's own estimates from its ULog (pyulog), on PX4's clock, for the EKF2-as-oracle comparison.

PX4 logs every uORB topic it publishes at full rate (``SDLOG_PROFILE`` 131 includes the
estimator topics); timestamps are PX4's hrt [µs], which in lockstep is the simulator's
``HIL_SENSOR.time_usec`` (PX4 ``src/modules/simulation/simulator_mavlink/SimulatorMavlink.cpp``:
``handle_message_hil_sensor`` sets the lockstep clock to ``time_usec``), so a row of ours and a
row of PX4's at the same ``time_usec`` describe the same instant.

Topics read (PX4 ``msg/*.msg``): ``vehicle_global_position.alt`` [m AMSL];
``vehicle_attitude.q`` (Hamilton, body FRD to NED) → pitch θ; ``vehicle_local_position.vz``
[m/s, down] and ``vx, vy`` → flight-path angle μ = atan2(−vz, |v_xy|);
``vehicle_angular_velocity.xyz[1]`` → q [rad/s]; ``airspeed_validated.true_airspeed_m_s``
[m/s]; ``estimator_status_flags`` not needed (alignment comes from the ground station's record).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: Columns of :func:`read_estimates`: PX4 time [µs] per series, and its values (SI).
SERIES = ("alt_m", "theta_rad", "vz_m_s", "mu_rad", "q_rad_s", "tas_m_s")


def _topic(ulog, name: str):
    for d in ulog.data_list:
        if d.name == name and d.multi_id == 0:
            return d.data
    return None


def pitch_from_quaternion(q0, q1, q2, q3) -> np.ndarray:
    """Pitch θ [rad] of PX4's attitude quaternion (ZYX Euler angles, as
    ``matrix::Eulerf(Quatf)``): θ = asin(2 (q0 q2 − q3 q1)), clipped."""
    return np.arcsin(np.clip(2.0 * (q0 * q2 - q3 * q1), -1.0, 1.0))


def read_estimates(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{series: (time_us int64, values float64)} of :data:`SERIES` from one ULog file;
    a series PX4 did not log is absent."""
    from pyulog import ULog

    topics = ["vehicle_global_position", "vehicle_attitude", "vehicle_local_position",
              "vehicle_angular_velocity", "airspeed_validated"]
    ulog = ULog(str(path), topics, disable_str_exceptions=True)
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    d = _topic(ulog, "vehicle_global_position")
    if d is not None:
        out["alt_m"] = (d["timestamp"].astype(np.int64), d["alt"].astype(np.float64))
    d = _topic(ulog, "vehicle_attitude")
    if d is not None:
        out["theta_rad"] = (d["timestamp"].astype(np.int64),
                            pitch_from_quaternion(*(d[f"q[{i}]"].astype(np.float64) for i in range(4))))
    d = _topic(ulog, "vehicle_local_position")
    if d is not None:
        t = d["timestamp"].astype(np.int64)
        vz = d["vz"].astype(np.float64)
        vxy = np.hypot(d["vx"].astype(np.float64), d["vy"].astype(np.float64))
        out["vz_m_s"] = (t, vz)
        out["mu_rad"] = (t, np.arctan2(-vz, vxy))
    d = _topic(ulog, "vehicle_angular_velocity")
    if d is not None:
        out["q_rad_s"] = (d["timestamp"].astype(np.int64), d["xyz[1]"].astype(np.float64))
    d = _topic(ulog, "airspeed_validated")
    if d is not None:
        out["tas_m_s"] = (d["timestamp"].astype(np.int64), d["true_airspeed_m_s"].astype(np.float64))
    return out


def sample(series: tuple[np.ndarray, np.ndarray], time_us: np.ndarray) -> np.ndarray:
    """The newest value of a series at or before each of ``time_us`` (what PX4 had published
    then: no interpolation into the future); NaN before its first sample."""
    t, v = series
    i = np.searchsorted(t, time_us, side="right") - 1
    out = np.where(i >= 0, v[np.clip(i, 0, None)], np.nan)
    return out.astype(np.float64)
