"""Event application of the autopilot process: what a ground station asks of the autopilot
(:mod:`autopilot.ground_station.events`) handed to the core between two control steps,
recorded for ``gcs_events.json`` and, where it changes the core, in the journal
(:mod:`telemetry.journal`) so that a replay makes the same call.

A mixin of :class:`autopilot.process.shell.AutopilotShell`: its state is set by
:meth:`EventApplication._init_event_application`."""

from __future__ import annotations

import time
from pathlib import Path

from autopilot import ground_station as gs
from sitl.link.failure_command import FailureType, FailureUnit, encode_inject
from telemetry import rundir


class EventApplication:
    """Applies ground-station events to the core (a mixin of the shell)."""

    def _init_event_application(self, param_file: Path | None) -> None:
        self.param_file = param_file
        self.events: list[dict] = []     # applied ground-station changes (gcs_events.json)

    def _apply(self, ev) -> None:
        """Hand a ground-station request to the core (we are between two control steps)."""
        core = self.core
        entry = {"after_time_us": core.last_time_usec, "wall_s": round(time.monotonic(), 6)}
        if isinstance(ev, gs.ParamsChanged):
            core.set_params(ev.params)
            self.events.append(entry | {"event": "param", "name": ev.name, "value": ev.value})
            if self.journal is not None:
                self.journal.params(entry["wall_s"], rundir.jsonable(ev.params))
        elif isinstance(ev, gs.AltitudeTarget):
            core.set_altitude_target(ev.alt_m)
            if self.journal is not None:
                self.journal.altitude(entry["wall_s"], ev.alt_m)
            self.events.append(entry | {"event": "altitude", "alt_m": ev.alt_m, "source": ev.source})
        elif isinstance(ev, gs.InjectFailure):      # to the simulator, on the HIL link (signed if it is)
            core.to_simulator(encode_inject(ev.unit, ev.type, ev.instance, core.seq, core.sysid, core.compid,
                                            core.sim_sysid, core.sim_compid))
            for frame in core.datagrams_to_send() if self.hil_peer is not None else ():
                self._send_hil(frame, self.hil_peer)   # now: in lockstep nothing else drains it
                if self.journal is not None:
                    self.journal.sent(frame)
            self.events.append(entry | {"event": "inject_failure", "unit": FailureUnit(ev.unit).key,
                                        "type": FailureType(ev.type).key, "instance": ev.instance})
        elif isinstance(ev, gs.StoreParams):
            try:
                self.param_file.write_text(ev.text)
                self.gcs.notify(gs.mav.MAV_SEVERITY_INFO, f"params saved to {self.param_file.name}")
            except OSError as exc:
                self.gcs.notify(gs.mav.MAV_SEVERITY_ERROR, f"param save failed: {exc.strerror}")
        elif isinstance(ev, gs.LoadParams):
            try:
                text = self.param_file.read_text()
            except OSError as exc:
                self.gcs.notify(gs.mav.MAV_SEVERITY_ERROR, f"param load failed: {exc.strerror}")
            else:
                self.gcs.load_param_text(text)


__all__ = ["EventApplication"]
