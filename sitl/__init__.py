"""The saucer UAV plant and its simulator process (the side that owns simulation time),
and the base layer both processes import.

Layering (dependencies point one way; tests/test_layering.py checks it)::

    scripts/    the command line: imports the harness, shells, cores and telemetry
       |
    harness     sitl.flight (in-process loop, launcher, relay, replay), sitl.campaign
       |
    shells      sitl.process, autopilot.process (asyncio, sockets); sitl.shell holds what both
       |        share, sitl.endpoints / sitl.serial_link the links; neither imports the other
    cores       sitl.simulator, plant, aircraft, ...; autopilot.core, estimator, controllers,
       |        ground_station (sans-IO: messages and `now` in, messages and deadlines out)
    contracts   sitl.hil (HIL wire contract), sitl.framing (MAVLink framing), sitl.signing,
                sitl.parameters (ParamBlock), sitl.history / autopilot.signals (history columns)

    telemetry   observes cores and shells (histories, run directories, tlogs, rerun);
                imported by the harness, shells (its writers) and scripts, never by a core

sitl is the base: it imports nothing of autopilot; autopilot imports sitl's contracts.
"""

import warnings as _warnings

from numba.core.errors import NumbaWarning as _NumbaWarning

from sitl import numba_cache as _numba_cache  # noqa: F401  (before numba is imported)

# plant_step passes the model to the generic RK4 as a first-class function, which numba
# cannot cache; it and its callers are compiled once per process (~4 s) instead.
_warnings.filterwarnings("ignore", message="Cannot cache compiled function", category=_NumbaWarning)
