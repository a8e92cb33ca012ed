"""The autopilot process's shell: :class:`AutopilotShell`, the asyncio run loop around
:class:`autopilot.core.AutopilotCore` and :class:`autopilot.ground_station.GroundStation`
(the package docstring says what it does). Its concerns are mixins, each in its module with
its own state: the HIL reader (:mod:`autopilot.process.hil_reader`), the ground-station turn
scheduler (:mod:`autopilot.process.gcs_turns`) and event application
(:mod:`autopilot.process.apply_events`); here are what they share and the run loop: the
signals, the sockets' set-up, the stale-stream timer of the core, the log lines, the end."""

from __future__ import annotations

import asyncio
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from autopilot import ground_station as gs
from autopilot.core import AutopilotCore
from autopilot.process.apply_events import EventApplication
from autopilot.process.gcs_turns import GcsTurns
from autopilot.process.hil_reader import HilReader
from sitl.link import endpoints
from sitl.link.endpoints import prepare_hil_guard
from sitl.link.hil_link import HilLinkGuard
from sitl.link.wait import Wait


class AutopilotShell(HilReader, GcsTurns, EventApplication):
    def __init__(self, core: AutopilotCore, ep: endpoints.Endpoint, idle_exit_s: float = 0.0,
                 taps=(), gcs: gs.GroundStation | None = None,
                 gcs_endpoints: Sequence[endpoints.Endpoint] = (), param_file: Path | None = None,
                 newest_only: bool = False, expected_states: int = 1 << 16,
                 guard: HilLinkGuard | None = None, wait: Wait = Wait.BLOCK) -> None:
        """``newest_only``: real time, drain the HIL socket and answer the newest state only
        (package docstring); ``expected_states``: room preallocated for reply latencies;
        ``guard``: peer binding and signing of the HIL link (default: unbound until the first
        state answered, unsigned); ``wait``: lockstep's waiting policy (:mod:`sitl.link.wait`;
        real time blocks)."""
        self._init_hil_reader(core, ep, newest_only, expected_states, guard, wait)
        self._init_gcs_turns(gcs, gcs_endpoints)
        self._init_event_application(param_file)
        self.taps = list(taps)   # telemetry observers: tap.on_step(core) after each reply; tap.close()
        self.idle_exit_s = idle_exit_s
        self.stop: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    # -- run -----------------------------------------------------------------------------------
    async def run(self) -> None:
        self.stop = asyncio.Event()
        loop = self._loop = asyncio.get_running_loop()
        for sig_ in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig_, self.stop.set)
        for tap in self.taps:       # rerun batches: a piece per event-loop turn, not all in a HIL callback
            if hasattr(tap, "defer"):
                tap.defer = self._schedule_taps
        prepare_hil_guard(self.guard, self.ep)   # signing's Unix clock; a serial device's one peer
        if self.hil_sock is None:     # a serial device is opened before the warm-up (fails fast)
            self.hil_sock = endpoints.open_link(self.ep)
        self._start_spinner()
        loop.add_reader(self.hil_sock.fileno(), self.on_hil_readable)
        local = self.hil_sock.getsockname()
        where, exposure = endpoints.describe(self.ep, self.hil_sock)
        g = self.guard
        print(f"autopilot: HIL link {self.ep} on {where} ({exposure}), "
              f"controller {self.core.params.controller}, period {self.core.period_us} µs; peer "
              f"{f'{g.peer[0]}:{g.peer[1]}' if g.peer else 'bound by the first state answered'}, "
              f"{f'signed (key {g.signing.fingerprint})' if g.signing else 'unsigned'}"
              f"{'' if self.newest_only else f', waiting: {self.wait.value}'}", file=sys.stderr, flush=True)
        warnings = [None if self.stream else endpoints.warning("autopilot", f"HIL link {self.ep}", local[0])]
        if self.gcs is not None:
            names = []
            if self.gcs.signing is not None:   # the core's clock is the loop's; signing needs Unix time
                self.gcs.signing.unix_offset_s = time.time() - loop.time()
            for ep in self.gcs_endpoints:
                self.gcs.add_link(str(ep), (ep.host, ep.port) if ep.mode == "out" else None)
                sock = endpoints.udp_socket(ep)
                self.gcs_socks.append(sock)
                host, lport = sock.getsockname()[:2]
                names.append(f"{ep} on {host}:{lport} ({endpoints.exposure(host)})")
                warnings.append(endpoints.warning("autopilot", f"ground-station link {ep}", host))
            self._resume_gcs()
            print("autopilot: ground-station links " + ", ".join(names), file=sys.stderr, flush=True)
            self.gcs_ready = True
            self._rearm()
        for line in filter(None, warnings):
            print(line, file=sys.stderr, flush=True)
        try:
            while not self.stop.is_set():
                try:
                    await asyncio.wait_for(self.stop.wait(), timeout=0.25)
                except asyncio.TimeoutError:
                    pass
                now = time.monotonic()
                trim = self.core.handle_timer(now)       # stale-stream failsafe (wall clock)
                if self.journal is not None:
                    self.journal.timer(now, trim)
                if trim is not None and self.hil_peer is not None and self.hil_sock is not None:   # not unplugged
                    self._send_hil(trim, self.hil_peer)
                for line in self.core.pop_events():
                    print(f"autopilot: {line}", file=sys.stderr, flush=True)
                for line in self.burst.flush(now) + self.tx_burst.flush(now):
                    self.hil_drop_line(line)
                if (self.idle_exit_s > 0 and self.last_state_wall > 0
                        and time.monotonic() - self.last_state_wall > self.idle_exit_s):
                    print(f"autopilot: no HIL_STATE for {self.idle_exit_s} s; stopping", file=sys.stderr)
                    break
        finally:
            if self._timer is not None:
                self._timer.cancel()
            if self._reopener is not None:
                self._reopener.cancel()
            if self.hil_sock is not None:      # None: the serial device went away and is not back
                loop.remove_reader(self.hil_sock.fileno())
                self.hil_sock.close()
            for sock in self.gcs_socks:
                if not self._gcs_paused:
                    loop.remove_reader(sock.fileno())
                sock.close()


__all__ = ["AutopilotShell"]
