"""The autopilot process (a package, one module per concern): an asyncio shell around
:class:`autopilot.core.AutopilotCore` and :class:`autopilot.ground_station.GroundStation`.

HIL link: each HIL_STATE is answered with one HIL_ACTUATOR_CONTROLS from the socket's
reader callback (no task switch on the hot path; the callback only also keeps a reference
to the state frame for the ground stations). Lockstep: one datagram per callback (one is in
flight at a time). Real time (``newest_only``): each wake-up drains the socket (at most
HIL_DRAIN_MAX datagrams) and answers only the newest sound HIL_STATE (largest time_usec);
the older ones are counted as ``superseded`` and never answered, so a backlog after a stall
is not answered late, state by state. Datagrams that are not sound states still go through
``core.receive``, in arrival order, so they are counted and logged as in lockstep. Each
answered state is timed from the wake-up to the reply's ``sendto`` (``reply_latency_ms``).

Ground-station links (default: send to 127.0.0.1:14550 for ground stations and
127.0.0.1:14540 for API clients, as PX4 does; one socket per link, read with
``loop.add_reader`` like the HIL socket): their datagrams are queued (at most GCS_BACKLOG:
then the sockets are not read until the queue drains, so a flood waits in the kernel) and
a wall-clock timer (``loop.call_at`` at
``gcs.get_timer()``) runs ``gcs.handle_timer``; the work itself (handling a datagram,
applying what it asks of the autopilot, framing and sending replies, the tlog) is done in
turns of at most GCS_TURN_BUDGET_S plus one unit of work, each a ``loop.call_soon``
callback, so the loop polls the HIL socket between two turns and no ground-station event
holds a HIL reply back for longer than one turn (the report's ``gcs.turn_ms``,
``gcs.turn_cpu_ms`` and the costliest unit of each kind, ``gcs.unit_cpu_max_ms``). What a
ground station asks of the core (parameters, altitude targets) is applied between two
control steps. Telemetry taps (rerun) send a due batch the same way, a few entities per
turn (``tap.defer``). In lockstep the event loop still polls every socket and runs due callbacks
between two HIL datagrams, so heartbeats and streams keep their wall-clock rates however
fast the loop runs.

Before it opens its HIL socket the process compiles or loads every compiled function it can
reach (:mod:`autopilot.process.warmup`), and freezes what was allocated so far out of the garbage
collector's reach (``gc.freeze``: a full collection of the ~120 000 objects numba, scipy and
pymavlink leave behind took 40 ms); ``compiled_after_ready`` and ``gc`` in the report say
whether a compile or a collection happened in flight anyway.

With a signing key (:func:`sitl.signing.load_signing_key`: ``--signing-key-file`` or
``$SAUCER_SITL_SIGNING_KEY``) the core signs and verifies every ground-station frame; the
shell gives it the offset from the loop's clock to Unix time once, and prints its log
lines (rejected frames, once per burst). The key is never printed, only its fingerprint.

It stops on SIGTERM/SIGINT or after ``idle_exit_s`` without a state once flying, and writes
its time history to ``out_dir/autopilot.parquet``, the ground-station changes with the sim time
after which each applied to ``out_dir/gcs_events.json``, and counters to
``out_dir/autopilot_report.json``.

Modules: :mod:`~autopilot.process.durations` (duration and GC logs),
:mod:`~autopilot.process.hil_reader` (the HIL reader), :mod:`~autopilot.process.gcs_turns`
(the ground-station turn scheduler), :mod:`~autopilot.process.apply_events` (event
application), :mod:`~autopilot.process.shell` (the shell and its run loop),
:mod:`~autopilot.process.warmup`, :mod:`~autopilot.process.numba_census` and
:mod:`~autopilot.process.wiring` (:func:`run_autopilot` and the report). The key files are
read by :mod:`sitl.signing`.
"""

from autopilot.process.durations import DurationLog, GcWatch
from autopilot.process.gcs_turns import GCS_BACKLOG, GCS_RECV_SIZE, GCS_SEND_CHUNK, GCS_TURN_BUDGET_S
from autopilot.process.hil_reader import HIL_DRAIN_MAX
from autopilot.process.numba_census import numba_overloads
from autopilot.process.shell import AutopilotShell
from autopilot.process.warmup import warm_up
from autopilot.process.wiring import DEFAULT_GCS, run_autopilot

__all__ = ["DEFAULT_GCS", "GCS_BACKLOG", "GCS_RECV_SIZE", "GCS_SEND_CHUNK", "GCS_TURN_BUDGET_S", "HIL_DRAIN_MAX",
           "AutopilotShell", "DurationLog", "GcWatch", "numba_overloads", "run_autopilot", "warm_up"]
