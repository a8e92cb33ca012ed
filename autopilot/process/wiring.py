"""The autopilot process's wiring and report: :func:`run_autopilot` checks the endpoints,
builds the core, the ground station, the HIL link guard, the shell and its writers, warms up,
runs the shell, and writes the run directory (``autopilot.parquet``, ``gcs_events.json``,
``autopilot_report.json``)."""

from __future__ import annotations

import asyncio
import gc
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from autopilot import ground_station as gs
from autopilot.controller import ControllerParams
from autopilot.core import AutopilotCore
from autopilot.process.durations import GcWatch
from autopilot.process.numba_census import numba_overloads
from autopilot.process.shell import AutopilotShell
from autopilot.process.warmup import warm_up
from sitl import numba_cache
from sitl.link import endpoints, hil
from sitl.link import signing as sgn
from sitl.link import wait as wait_mod
from sitl.link.hil_link import HilLinkGuard
from sitl.link.wait import Wait, pin_to_cpu, set_fifo
from sitl.scenario import Scenario
from telemetry import rundir

#: PX4's defaults: QGroundControl listens on 14550, MAVSDK / API clients on 14540.
DEFAULT_GCS = ("udpout:127.0.0.1:14550", "udpout:127.0.0.1:14540")
_clock = time.perf_counter
#: A first run's compile of one flight's autopilot kernels on 2 cores, roughly [s] (measured: docs/first-run.md).
COLD_COMPILE_S = "20-40"


def run_autopilot(params: ControllerParams, sc: Scenario, hil_spec: str, *, out_dir: str | None = None,
                  idle_exit_s: float = 0.0, sysid: int = hil.AUTOPILOT_SYSID,
                  sim_sysid: int = hil.SIM_SYSID, lockstep: bool = True, taps_factory=None,
                  gcs: Sequence[str] | None = DEFAULT_GCS, gcs_alt_min_m: float = gs.ALT_MIN_M,
                  gcs_alt_max_m: float = gs.ALT_MAX_M, gcs_link_timeout_s: float = 5.0,
                  param_file: str | None = None, allow_remote: bool = False,
                  signing_key: tuple[bytes, str] | None = None, hil_peer: tuple[str, int] | None = None,
                  hil_key: bytes | None = None, protocol: hil.Protocol | str = hil.Protocol.STATE,
                  tlog: bool = True, journal: bool = True, crash_at_s: float | None = None,
                  standby_fd: int | None = None, wait: Wait | str = Wait.BLOCK,
                  cpu: int | None = None, fifo: int | None = None) -> int:
    """Run the autopilot process until stopped; returns the exit status.

    ``protocol``: what the HIL link carries (sensors: HIL_SENSOR answered through the INS,
    HIL_GPS taken unanswered; :class:`autopilot.core.AutopilotCore`).
    ``taps_factory(core)`` returns telemetry taps (see :mod:`telemetry.rerun_stream`).
    ``gcs``: ground-station connection strings (udpout: send to a client, udpin: wait for
    one); empty or None for none. ``param_file``: loaded at start if it exists, written on
    MAV_CMD_PREFLIGHT_STORAGE (without it: written to ``out_dir/params.parm``, never loaded).
    ``allow_remote``: permit sockets that are not on loopback (:mod:`sitl.endpoints`).
    ``signing_key``: (key, where it came from) of :func:`sitl.signing.load_signing_key` to sign and require
    signatures on every ground-station link. ``hil_peer``: the only (host, port) states are
    taken from (None: the first whose state is answered); ``hil_key``: sign and require
    signatures on the HIL link (:mod:`sitl.hil_link`). ``tlog`` / ``journal`` False: no
    gcs.tlog / autopilot_journal.bin in ``out_dir`` (the history is written all the same).
    ``crash_at_s``: fault injection, SIGKILL itself on the first state at or after this
    simulated time (:meth:`autopilot.process.hil_reader.HilReader.progress_line`).
    ``standby_fd``: a warm spare (``fly --autopilot-standby``): imports, kernels and warm-up
    done, it waits for one byte on this inherited pipe before it opens any file or socket,
    then flies as a restarted autopilot; end of file instead (the launcher is done): exit 0.
    ``wait``: lockstep's waiting policy (:mod:`sitl.link.wait`; real time blocks). ``cpu``: pin
    the process there once warmed up (:func:`sitl.link.wait.pin_to_cpu`). ``fifo``: real time,
    run SCHED_FIFO at this priority once warmed up, when the kernel permits
    (:func:`sitl.link.wait.set_fifo`; what it got is the report's ``scheduling``).
    """
    if fifo is not None and lockstep:
        raise ValueError("SCHED_FIFO is for real time only: a lockstep process may spin (--wait) and would "
                         "own its CPU")
    ep = endpoints.parse(hil_spec)
    protocol = hil.Protocol(protocol)
    gcs_eps = [endpoints.parse(s) for s in (gcs or ())]
    endpoints.check_endpoint("autopilot: HIL link", ep, allow_remote)
    link = endpoints.open_link(ep) if ep.mode == "serial" else None   # a wrong device: exit 2 now
    for g in gcs_eps:
        endpoints.check_endpoint("autopilot: ground-station link", g, allow_remote)
    endpoints.install_event_loop_policy()
    defaults = params
    pfile = Path(param_file) if param_file else (Path(out_dir) / "params.parm" if out_dir else None)
    if pfile is not None and param_file and pfile.exists():
        params = gs.apply_param_file(params, pfile.read_text())
        print(f"autopilot: parameters from {pfile}", file=sys.stderr)
    station = None
    if gcs_eps:
        geo = sc.geodesy
        config = gs.GcsConfig(sysid=sysid, alt_min_m=gcs_alt_min_m, alt_max_m=gcs_alt_max_m,
                              link_timeout_s=gcs_link_timeout_s, lat0_deg=geo.lat0_deg, lon0_deg=geo.lon0_deg,
                              storage=pfile is not None)
        signing = sgn.Signing(signing_key[0]) if signing_key else None
        station = gs.GroundStation(params, config, defaults=defaults, signing=signing)
        if signing is not None:
            print(f"autopilot: MAVLink 2 signing required on every ground-station link "
                  f"(key {signing.fingerprint} from {signing_key[1]})", file=sys.stderr, flush=True)
    signed = hil_key is not None   # the core frames and takes signed frames; the guard signs and checks them
    core = AutopilotCore(params, sc, sysid=sysid, sim_sysid=sim_sysid, lockstep=lockstep, protocol=protocol,
                         signed=signed)
    taps = taps_factory(core) if taps_factory else []
    guard = HilLinkGuard(None if hil_peer is None else endpoints.resolve(*hil_peer),
                         sgn.Signing(hil_key) if signed else None, link_id=hil.AUTOPILOT_COMPID, signed_core=signed)
    guard.attach_core(core.signing_words(), core.kernel_frame)   # signed: the reply's kernel signs it
    shell = AutopilotShell(core, ep, idle_exit_s, taps, gcs=station, gcs_endpoints=gcs_eps, param_file=pfile,
                           newest_only=not lockstep, expected_states=sc.steps, guard=guard,
                           wait=Wait(wait))
    shell.hil_sock = link
    if crash_at_s is not None:
        shell.crash_at(crash_at_s)
    t_warm = _clock()
    warm = (sc, params, station.config if station is not None else None)
    signed_gcs = station is not None and station.signing is not None
    needs = {"lockstep": lockstep, "protocol": protocol, "serial": ep.mode == "serial",
             "say": lambda line: print(f"autopilot: {line}", file=sys.stderr, flush=True)}
    if numba_cache.is_cold():
        print(f"autopilot: first run of this code: compiling the kernels this flight needs ({protocol.value} "
              f"mode, {'lockstep' if lockstep else 'real time'}, {params.controller} law), about "
              f"{COLD_COMPILE_S} s on 2 cores, once: cached in {os.environ.get('NUMBA_CACHE_DIR')} "
              "(saucer-sitl warm compiles every choice ahead)", file=sys.stderr, flush=True)
    if standby_fd is not None:   # a warm spare: the slow part now, the files and sockets on the go
        warm_up(*warm, signing=signed_gcs, **needs)
        print(f"autopilot: standby, warmed up in {_clock() - t_warm:.2f} s; waiting for the launcher's go",
              file=sys.stderr, flush=True)
        if not _wait_for_go(standby_fd):
            return 0
        print("autopilot: standby: go (the flying autopilot is gone)", file=sys.stderr, flush=True)
        t_warm = _clock()   # the line below: from the go
    if out_dir and station is not None and tlog:
        from telemetry.tlog import TlogWriter

        Path(out_dir).mkdir(parents=True, exist_ok=True)
        # 64 KiB buffer: each flush (in a ground-station turn) is a short write
        shell.gcs_tlog = TlogWriter(Path(out_dir) / "gcs.tlog", buffering=1 << 16)
    if out_dir and journal:   # every call into the core, for saucer-sitl replay (telemetry.journal)
        from telemetry import journal as jn

        shell.journal = jn.JournalWriter(
            Path(out_dir) / jn.FILENAME, {"scenario": rundir.jsonable(sc), "params": rundir.jsonable(params),
                                               "core": rundir.jsonable(core.options), "clock": "time.monotonic"},
            buffering=1 << 16)   # 64 KiB: each flush (after a reply) is a short write
    if out_dir:   # the history goes to disk a chunk at a time (telemetry.history_stream)
        shell.hist = rundir.open_stream(out_dir, "autopilot")
        shell.hist_chunk_us = shell.hist_next_us = rundir.chunk_rows(sc.period_us) * sc.period_us
    if standby_fd is None:
        warm_up(*warm, signing=signed_gcs, **needs)
    pin_to_cpu(cpu)
    sched = set_fifo(fifo, "autopilot")
    ready = numba_overloads()
    gc_watch = GcWatch()
    gc.callbacks.append(gc_watch)
    print(f"autopilot: warmed up in {_clock() - t_warm:.2f} s ({sum(ready.values())} compiled signatures "
          f"loaded, {gc.get_freeze_count()} objects frozen)", file=sys.stderr, flush=True)
    try:
        asyncio.run(shell.run())
    finally:
        gc.callbacks.remove(gc_watch)
    late = sorted(k for k, n in numba_overloads().items() if n > ready.get(k, 0))
    if shell.gcs_tlog is not None:
        shell.gcs_tlog.close()
    if shell.journal is not None:
        shell.journal.close()
    for tap in taps:
        tap.close()
    if out_dir:
        d = Path(out_dir)
        d.mkdir(parents=True, exist_ok=True)
        shell.stream_history(final=True)
        shell.hist.close()      # complete: the report first, then the Parquet file (below)
        report = {"steps": core.states_answered,
                  "rejected": {k.value: v for k, v in core.rejected.items()} | shell.guard.counts(),
                  "hil_link": shell.guard.report(),
                  "errors": shell.errors,
                  "hil_send_errors": shell.hil_send_errors, "core_seconds": shell.core_s,
                  "superseded": shell.superseded, "reply_latency_ms": shell.reply_latency.summary(),
                  "compiled_after_ready": late, "gc": gc_watch.report(),
                  "failsafe": core.failsafe_report(), "link": core.link_report(), "wait": shell.wait_report()}
        if shell.newest_only:
            report["slow_replies"] = shell.slow_report()
            report["scheduling"] = sched | {"demoted": wait_mod.fifo_demoted}
        if shell.stream:
            report["serial"] = shell.serial_report()
        if shell.journal is not None:
            report["journal"] = {"file": shell.journal.path.name, "records": shell.journal.records}
        if taps:   # rerun taps: longest uninterrupted send (a piece of a batch) in max_batch_seconds
            report["taps"] = [tap.stats() for tap in taps if hasattr(tap, "stats")]
        if station is not None:
            report["gcs"] = station.report() | {"send_errors": shell.gcs_send_errors, "errors": shell.gcs_errors,
                                                "turn_ms": shell.gcs_turns.summary(),
                                                "turn_cpu_ms": shell.gcs_turns_cpu.summary(),
                                                "unit_cpu_max_ms": {k: round(v * 1e3, 4) for k, v in
                                                                    sorted(shell.gcs_unit_max.items())}}
            if shell.gcs_tlog is not None:
                report["gcs"]["tlog"] = shell.gcs_tlog.stats()
            (d / "gcs_events.json").write_text(json.dumps(shell.events, indent=2) + "\n")
        if core.health is not None:
            report["sensor_health"] = core.health.report()   # failures.json: what the INS detected
        (d / "autopilot_report.json").write_text(json.dumps(report, indent=2) + "\n")
        rundir.finish_stream(shell.hist)   # a long history may outlast a stop's grace: the stream stays
    lat = shell.reply_latency.summary()
    print(f"autopilot: answered {core.states_answered} states" + (
        f" ({shell.superseded} superseded), reply latency p50 {lat['p50']:.3f} / p99 {lat['p99']:.3f} / "
        f"p99.9 {lat['p99.9']:.3f} / max {lat['max']:.3f} ms" if lat["n"] else ""), file=sys.stderr, flush=True)
    if late:
        print(f"autopilot: warning: compiled after start-up: {', '.join(late)}", file=sys.stderr, flush=True)
    return 0


__all__ = ["DEFAULT_GCS", "run_autopilot"]


def _wait_for_go(fd: int) -> bool:
    """Block until the launcher writes a byte on ``fd`` (True) or closes it (False)."""
    import os

    try:
        return bool(os.read(fd, 1))
    except OSError:
        return False
    finally:
        os.close(fd)
