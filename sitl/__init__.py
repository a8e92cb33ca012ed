"""The saucer UAV plant and its simulator process (the side that owns simulation time),
and the MAVLink link both processes import.

Layering (dependencies point one way; tests/test_layering.py checks it)::

    scripts/    the command line: imports the harness, shells, cores and telemetry
       |
    harness     sitl.flight (in-process loop, launcher, relay, replay), sitl.campaign, sitl.px4
       |
    shells      sitl.process (the simulator), sitl.board_process (the simulator driving a
       |        flight-controller board), autopilot.process, sitl.boards.px4_standin (asyncio,
       |        sockets, serial lines); sitl.shell holds what the simulator shells share, the
       |        link's endpoints (sitl.link.endpoints, sitl.link.serial_link) the I/O; no shell
       |        imports another
    cores       sitl.simulator, board, plant, aircraft, sensors, ...; autopilot.core, estimator,
       |        controllers, ground_station (sans-IO: messages and `now` in, messages and
       |        deadlines out)
    link        sitl.link: the HIL wire contract (hil: contract, units, codec, receive,
                validate), MAVLink framing, the stream parser, signing, the peer guard, rate
                limiting; sitl.parameters (ParamBlock), sitl.history / autopilot.signals
                (history columns)

    telemetry   observes cores and shells (histories, run directories, tlogs, rerun);
                imported by the harness, shells (its writers) and scripts, never by a core

sitl is the base: it imports nothing of autopilot. The autopilot imports from sitl only the
link, the parameter blocks, the aircraft's nominal model and the scenario's schedule.
"""

import warnings as _warnings

from numba.core.errors import NumbaWarning as _NumbaWarning

from sitl import numba_cache as _numba_cache  # noqa: F401  (before numba is imported)

# plant_step passes the model to the generic RK4 as a first-class function, which numba
# cannot cache; it and its callers are compiled once per process (~4 s) instead.
_warnings.filterwarnings("ignore", message="Cannot cache compiled function", category=_NumbaWarning)
