"""Where the simulated aircraft is on the Earth: the start and heading of its straight,
wings-level track, and the latitude, longitude and NED velocity of a point on it (flat earth
over a sphere). The plant's sensing (:mod:`sitl.sensors`) reads it; the link carries the
result in wire units (:mod:`sitl.link.units`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from sitl.parameters import ParamBlock, param

EARTH_RADIUS_M = 6378137.0


@dataclass(frozen=True)
class Geodesy(ParamBlock):
    """Where the straight, wings-level track starts and which way it points."""

    lat0_deg: float = param(47.397742, -89.0, 89.0, "deg", "start latitude", "SIM_LAT0")
    lon0_deg: float = param(8.545594, -180.0, 180.0, "deg", "start longitude", "SIM_LON0")
    heading_rad: float = param(0.0, -math.pi, math.pi, "rad", "track heading (0 = north)", "SIM_HDG")


@njit(cache=True, error_model="numpy")
def velocity_ned(v_m_s: float, mu: float, hdg: float) -> tuple[float, float, float]:
    """Velocity [m/s NED] of airspeed ``v_m_s`` at flight-path angle ``mu`` along heading
    ``hdg`` [rad] (no wind, wings level)."""
    vh = v_m_s * math.cos(mu)
    return vh * math.cos(hdg), vh * math.sin(hdg), -v_m_s * math.sin(mu)


@njit(cache=True, error_model="numpy")
def lat_lon_deg(north_m: float, east_m: float, geo: np.ndarray) -> tuple[float, float]:
    """Latitude, longitude [deg] of a point ``north_m``, ``east_m`` from the start (flat
    earth, sphere of EARTH_RADIUS_M; ``geo`` = :meth:`Geodesy.to_array`)."""
    lat0 = geo[0] * math.pi / 180.0
    lat = geo[0] + (north_m / EARTH_RADIUS_M) * 180.0 / math.pi
    lon = geo[1] + (east_m / (EARTH_RADIUS_M * math.cos(lat0))) * 180.0 / math.pi
    return lat, lon
