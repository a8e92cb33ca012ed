"""Requests of the ground-station link for the autopilot core, and the link's configuration.

The shell applies the events between two control steps, never inside one
(:meth:`autopilot.ground_station.GroundStation.next_event`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from autopilot.controller import ControllerParams
from sitl.link import hil
from sitl.parameters import ParameterError
from sitl.scenario import Geodesy

if TYPE_CHECKING:
    from autopilot.core import Snapshot
    from autopilot.ground_station.link import GroundStation, Link


@dataclass(frozen=True, slots=True)
class Rx:
    """What a handler of :data:`autopilot.ground_station.link.HANDLERS` knows beside the
    message it handles, ``handler(rx, msg)``: the :class:`GroundStation`, the link it came on
    (index and :class:`Link`), the sender's address and (sysid, compid), and the core's
    :class:`autopilot.core.Snapshot` at its arrival."""

    gcs: GroundStation
    link_id: int
    link: Link
    addr: Any
    snap: Snapshot
    src: tuple[int, int]

    def reply(self, msg) -> None:
        """Queue ``msg`` for the sender: on its link, to its address."""
        self.gcs.send(self.link_id, msg, self.addr)


@dataclass(frozen=True)
class ParamsChanged:
    """Apply ``params`` from the next control step (``name`` = ``value`` changed)."""

    params: ControllerParams
    name: str
    value: float


@dataclass(frozen=True)
class AltitudeTarget:
    """New altitude command [m AMSL] for the reference filter."""

    alt_m: float
    source: str


@dataclass(frozen=True)
class StoreParams:
    """Write ``text`` (see :func:`autopilot.ground_station.format_param_file`) to the parameter file."""

    text: str


@dataclass(frozen=True)
class LoadParams:
    """Read the parameter file and hand its text to :meth:`GroundStation.load_param_text`."""


#: Altitude targets a ground station may set, by default [m AMSL] (``--gcs-alt-min/max``).
ALT_MIN_M, ALT_MAX_M = 0.0, 5000.0
_GEODESY = Geodesy()   # where the track starts: the scenario's default, defined there


@dataclass(frozen=True)
class GcsConfig:
    """Ground-station link configuration.

    The stale-stream failsafe the link reports is the core's (``AutopilotCore(stale_timeout_s=…)``,
    read from :attr:`autopilot.core.Snapshot.stale`): there is no second timeout here."""

    sysid: int = hil.AUTOPILOT_SYSID
    compid: int = hil.AUTOPILOT_COMPID
    alt_min_m: float = ALT_MIN_M      # altitude targets accepted from ground stations [m AMSL]
    alt_max_m: float = ALT_MAX_M
    link_timeout_s: float = 5.0       # a client silent this long is considered gone [s wall]
    home_alt_m: float = 0.0           # home altitude AMSL (relative altitudes are above it)
    lat0_deg: float = _GEODESY.lat0_deg   # home: the track's start (run_autopilot passes the scenario's)
    lon0_deg: float = _GEODESY.lon0_deg
    accept_radius_m: float = 2.0      # default mission acceptance radius
    storage: bool = False             # a parameter file is configured (PREFLIGHT_STORAGE)
    version: tuple[int, int, int] = (0, 1, 0)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.alt_min_m) and math.isfinite(self.alt_max_m) and self.alt_min_m < self.alt_max_m):
            raise ParameterError(f"ground-station altitude limits [{self.alt_min_m}, {self.alt_max_m}] are not a range")
