"""Fly a scenario with a real PX4 SITL as the flight controller on our plant (``fly --autopilot px4``).

Three parties: our simulator process (``saucer-sitl sim``, PX4's simulator: a TCP server on
4560+N that PX4 connects to, sensors at 250 Hz, lockstep on ``time_usec``; it holds the plant in
steady trim flight until PX4's first armed controls and starts the scenario clock there), PX4
itself (:mod:`sitl.px4.instance`: its own instance, working directory ``RUN/px4`` and ports),
and the ground station (:class:`sitl.px4.gcs.GroundStation` on the run's own UDP port:
heartbeats, EKF2 alignment, Position mode, arming, the altitude schedule), which the simulator
runs in turns on the lockstep clock (:mod:`sitl.px4.gcs_turns`: ``sim --px4-gcs PORT``) so that
a rerun is bit-identical: a ground station on the wall clock lands its commands at whatever PX4
time PX4 has reached.

Child handling is the two-process launcher's (:mod:`sitl.flight.launcher`: process groups, death
signal, SIGINT / SIGTERM caught, ``stop_children``), with one order added: **PX4 stops first**
(``px4-shutdown``: PX4 spins on its simulator's socket if the simulator closes first), then the
simulator. Then the histories are merged: the simulator's truth, and in place of our
autopilot's history PX4's side of the flight on the same rows (``autopilot.parquet``: h_d of the
scenario's reference filter, the elevator flown, and EKF2's estimates of h, μ, θ, q from the
ULog in the estimate columns), so ``metrics.json`` has the usual figures and ``report`` draws it.

Run directory, besides the usual files: ``px4/`` (PX4's working directory: ``console.log``,
``log/…/*.ulg``, ``command.txt``), ``gcs_events.json`` (what the ground station saw and sent,
with PX4's and the scenario's time), ``gcs.tlog`` (every frame both ways), ``ekf2.json``
(EKF2 against the truth).
"""

from __future__ import annotations

import contextlib
import json
import math
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from autopilot import signals as sig
from sitl.flight.launcher import (
    STOP_GRACE_S,
    Interrupted,
    LaunchFailed,
    _catch_stop_signals,
    _die_with_parent,
    _ignore_stop_signals,
    _restore_signals,
    exit_reason,
    free_udp_port,
    stop_children,
)
from sitl.px4 import instance as px4i
from sitl.scenario import Scenario
from telemetry import history as hc
from telemetry import metrics as tm
from telemetry import rundir

#: Wall-clock limit for PX4 to align and arm after it connected [s] (lockstep runs at several
#: times real time: EKF2 aligns within ~2-5 s of simulated time).
STARTUP_TIMEOUT_S = 120.0
#: Wall-clock limit for the simulator to listen (first run compiles the numba kernels) [s].
LISTEN_TIMEOUT_S = 240.0
#: PX4's simulators send HIL_SENSOR at 250 Hz (``px4-rc.simulator``: ``IMU_INTEG_RATE 250``);
#: our plant steps once per HIL_SENSOR (``sim --px4-sitl --sensor-rate``).
SENSOR_RATE_HZ = 250.0


def reference_history(sc: Scenario, t: np.ndarray, h0: float) -> np.ndarray:
    """h_d at each simulator row: the scenario's command schedule through the paper's reference
    filter (:mod:`autopilot.reference`, exactly as our autopilot runs it: at rest at ``h0`` on
    the first row, then one period per row on the command held since the row before), so PX4's
    tracking error is measured against the same h_d as the paper law's."""
    from autopilot.reference import ReferenceParams, discretise, reference_step

    period = float(t[1] - t[0]) if t.size > 1 else sc.period_us * 1e-6
    pg = discretise(ReferenceParams(), period)
    cmds = sc.command_array()
    from sitl.scenario import command_at

    out = np.empty(t.size)
    s = np.array([h0, 0.0])
    for k in range(t.size):
        if k:
            s = reference_step(pg, s, command_at(cmds, float(t[k - 1]), sc.h0_m))
        out[k] = s[0]
    return out


def px4_side_history(sc: Scenario, simh: np.ndarray, t0_us: int | None, ulog: Path | None) -> tuple[np.ndarray, dict]:
    """PX4's rows (module docstring) paired with the simulator's, and EKF2's agreement figures."""
    n = len(simh)
    ap = np.full((n, sig.N_OUT), np.nan)
    t = simh[:, hc.C_T]
    ap[:, sig.H_D] = reference_history(sc, t, float(simh[0, hc.C_H]) if n else sc.h0_m)
    ap[:, sig.DELTA1] = simh[:, hc.C_D1]
    ap[:, sig.DELTA2] = simh[:, hc.C_D2]
    ap[:, sig.DELTA3] = simh[:, hc.C_D3]
    ekf: dict = {}
    if ulog is not None and t0_us is not None and n:
        from sitl.px4 import ulog as ul

        est = ul.read_estimates(ulog)
        time_us = t0_us + np.round(t * 1e6).astype(np.int64)
        cols = {"alt_m": sig.H_EST, "mu_rad": sig.MU_EST, "theta_rad": sig.THETA_EST, "q_rad_s": sig.Q_EST}
        for name, col in cols.items():
            if name in est:
                ap[:, col] = ul.sample(est[name], time_us)
        truth = {"alt_m": simh[:, hc.C_H], "theta_rad": simh[:, hc.C_THETA], "mu_rad": simh[:, hc.C_MU],
                 "q_rad_s": simh[:, hc.C_Q]}
        ekf = ekf2_agreement(truth, {k: ul.sample(v, time_us) for k, v in est.items()}, sc.aircraft.V_m_s)
    return ap, ekf


def _stats(e: np.ndarray) -> dict:
    e = e[np.isfinite(e)]
    if not e.size:
        return {"n": 0}
    return {"n": int(e.size), "max_abs": float(np.max(np.abs(e))), "rms": float(np.sqrt(np.mean(e ** 2))),
            "mean": float(np.mean(e)), "std": float(np.std(e))}


def ekf2_agreement(truth: dict, est: dict, v_true: float) -> dict:
    """EKF2 − truth on the simulator's rows (the scenario clock, from arming on; EKF2 aligned
    before): altitude [m] (AMSL both: HIL_GPS and the barometer describe h), pitch, flight-path
    angle [deg], pitch rate [deg/s], vertical speed [m/s] and true airspeed [m/s] (the plant's V
    is constant). Each: n, max_abs, rms, mean, std."""
    out: dict = {}
    if "alt_m" in est:
        e = est["alt_m"] - truth["alt_m"]
        out["altitude_m"] = _stats(e)
        # EKF2's AMSL altitude is its origin's (one GPS fix at initialisation, with the GPS's
        # vertical noise) plus its baro-referenced height: the offset is the first, the rest the second
        ok = np.isfinite(e)
        out["altitude_about_mean_m"] = _stats(e - (np.mean(e[ok]) if np.any(ok) else 0.0))
    if "theta_rad" in est:
        out["pitch_deg"] = _stats(np.degrees(est["theta_rad"] - truth["theta_rad"]))
    if "mu_rad" in est:
        out["flight_path_deg"] = _stats(np.degrees(est["mu_rad"] - truth["mu_rad"]))
    if "q_rad_s" in est:
        out["pitch_rate_deg_s"] = _stats(np.degrees(est["q_rad_s"] - truth["q_rad_s"]))
    if "vz_m_s" in est:
        # truth: ḣ = V sin μ (Eq. 1), so v_down = −V sin μ
        out["vertical_speed_m_s"] = _stats(est["vz_m_s"] - (-v_true * np.sin(truth["mu_rad"])))
    if "tas_m_s" in est:
        out["airspeed_m_s"] = _stats(est["tas_m_s"] - v_true)
    return out


#: PX4's simulators send HIL_SENSOR at 250 Hz (``px4-rc.simulator``: ``IMU_INTEG_RATE 250``);
#: our plant steps once per HIL_SENSOR (``sim --px4-sitl --sensor-rate``).


def _gcs_record(out: Path) -> dict:
    """The ground station's record the simulator wrote (``gcs_events.json``; empty if none)."""
    try:
        return json.loads((out / "gcs_events.json").read_text())
    except (OSError, ValueError):
        return {"events": [], "statustext": []}


def _first(gs: dict, name: str) -> float | None:
    """PX4's time of the ground station's first event ``name`` [s]."""
    return next((e["px4_time_s"] for e in gs["events"] if e["event"] == name), None)


def _last_mode(gs: dict) -> str:
    return next((e["mode"] for e in reversed(gs["events"]) if e["event"] == "mode"), "")


#: The simulator's line when the scenario has been flown and it waits for PX4 to close the link
#: (:mod:`sitl.px4.sim_process`): the launcher then stops PX4 first.
FLOWN_MARK = b"flight flown ("


def sim_command(sc: Scenario, scenario_file: str | None, out: Path, instance: int, romfs: Path, *,
                realtime: bool, speed: float, timeout_s: float, startup_timeout_s: float,
                px4_params: dict[str, float] | None = None, extra: list[str] | None = None) -> list[str]:
    """The simulator child's command line: PX4's simulator (``sim --px4-sitl``) for instance
    ``instance``, its channel map read from our airframe in the run's overlay (``romfs/etc``: the
    file PX4 itself runs, so both read one source)."""
    cmd = [sys.executable, "-m", "scripts.cli", "sim", "--px4-sitl", "--px4-instance", str(instance),
           "--px4-dir", str(romfs), "--px4-autostart", str(px4i.SAUCER_AIRFRAME),
           "--sensor-rate", repr(SENSOR_RATE_HZ), "--duration", repr(sc.duration_s), "--out", str(out),
           "--timeout", repr(timeout_s), "--startup-timeout", repr(startup_timeout_s), "--linger", "30"]
    if scenario_file:
        cmd += ["--scenario", scenario_file]
    if realtime:
        cmd += ["--real-time", "--speed", repr(speed)]
    for name, value in (px4_params or {}).items():     # the channel map sees what PX4 is given
        cmd += ["--px4-param", f"{name}={float(value)!r}"]
    return cmd + (extra or [])


def _flown(log: Path) -> bool:
    try:
        return FLOWN_MARK in log.read_bytes()
    except OSError:
        return False


def fly_px4(sc: Scenario, scenario_file: str | None, out_dir: str | None, *, px4_dir=None,
            instance: int | None = None, realtime: bool = False, speed: float = 1.0,
            timeout_s: float = 10.0, startup_timeout_s: float = STARTUP_TIMEOUT_S,
            stop_grace_s: float = STOP_GRACE_S, sim_args: list[str] | None = None,
            px4_params: dict[str, float] | None = None, stop_event=None,
            reraise: bool = False) -> tuple[dict, Path, int]:
    """Fly ``sc`` with PX4 (module docstring); returns (summary, run dir, exit status).

    ``px4_dir``: the PX4 directory (default :func:`sitl.px4.instance.default_px4_dir`);
    ``instance``: its instance number (default: the first free of
    :data:`sitl.px4.instance.AUTO_INSTANCES`). ``px4_params``: PX4 parameters set after our
    airframe's (``fly --px4-param``; the simulator's channel map gets them too). Raises
    :class:`sitl.px4.instance.Px4Error` when PX4 is absent or no instance is free (before
    anything starts). SIGINT / SIGTERM stop the flight (PX4 first), status 128 + the signal; a
    party that fails: status 1.
    """
    d = px4i.resolve_px4_dir(px4_dir)
    out = Path(out_dir) if out_dir else Path(tempfile.mkdtemp(prefix="saucer-px4-run-"))
    out.mkdir(parents=True, exist_ok=True)
    if (out / "px4").exists():
        raise LaunchFailed(f"{out / 'px4'} exists: a PX4 flight needs a fresh run directory")
    claim = px4i.claim_instance(instance)
    sc = sc.with_rate(SENSOR_RATE_HZ)
    sim: subprocess.Popen | None = None
    px4: px4i.Px4Process | None = None
    px4_alive_unix: list[float | None] = [None, None]   # [started, stopped] on the wall clock
    status, interrupted, failure = 0, None, None
    stop_how = None
    t0 = time.perf_counter()
    handlers = _catch_stop_signals()
    try:
        wd = px4i.prepare(d, out / "px4", px4_params)
        gport = free_udp_port()
        sim_cmd = sim_command(sc, scenario_file, out, claim.number, wd.romfs, realtime=realtime, speed=speed,
                              timeout_s=timeout_s, startup_timeout_s=startup_timeout_s, px4_params=px4_params,
                              extra=["--px4-gcs", str(gport), *(sim_args or [])])
        with open(out / "sim_console.log", "wb") as log:
            sim = subprocess.Popen(sim_cmd, preexec_fn=_die_with_parent, process_group=0, stdout=log,
                                   stderr=subprocess.STDOUT)
        deadline = time.monotonic() + LISTEN_TIMEOUT_S
        while px4i.tcp_free(px4i.SIM_TCP_BASE + claim.number):
            if sim.poll() is not None:
                raise LaunchFailed(f"simulator ended before listening ({exit_reason(sim.returncode)}); "
                                   f"see {out / 'sim_console.log'}")
            if time.monotonic() > deadline:
                raise LaunchFailed(f"simulator not listening on TCP {px4i.SIM_TCP_BASE + claim.number} "
                                   f"after {LISTEN_TIMEOUT_S:g} s")
            if stop_event is not None and stop_event.is_set():
                raise Interrupted(signal.SIGTERM)
            time.sleep(0.02)
        px4 = px4i.start(d, wd, claim, gport, speed_factor=speed if realtime else None)
        px4_alive_unix[0] = time.time()
        while sim.poll() is None and not _flown(out / "sim_console.log"):
            if stop_event is not None and stop_event.is_set():
                raise Interrupted(signal.SIGTERM)
            if px4.proc.poll() is not None:
                failure = f"PX4 ended early ({exit_reason(px4.proc.returncode)}); see {px4.console_path}"
                break
            time.sleep(0.02)
        if failure is None and sim.poll() not in (0, None):
            failure = f"simulator ended ({exit_reason(sim.returncode)}); see {out / 'sim_console.log'}"
        if failure:
            status = 1
            print(f"px4 flight: {failure}", file=sys.stderr, flush=True)
    except KeyboardInterrupt as exc:
        signum = exc.signum if isinstance(exc, Interrupted) else signal.SIGINT
        interrupted = signal.Signals(signum).name
        print(f"px4 flight: {interrupted}: stopping PX4, then the simulator", file=sys.stderr, flush=True)
        status = 128 + signum
    finally:
        _ignore_stop_signals(handlers)
        try:
            if px4 is not None:
                stop_how = px4.stop()           # PX4 first, always
                px4_alive_unix[1] = time.time()
            else:
                claim.release()
            if sim is not None:       # after PX4 closed the link the simulator writes its run and ends
                if status == 0:
                    with contextlib.suppress(subprocess.TimeoutExpired):
                        sim.wait(timeout=60)
                stop_children([sim], stop_grace_s if status else 30.0)
        finally:
            _restore_signals(handlers)
    wall = time.perf_counter() - t0
    gs = _gcs_record(out)
    px4_facts = {"instance": claim.number, "px4_dir": str(d), "px4_stopped_by": stop_how,
                 "airframe": px4i.SAUCER_AIRFRAME, "px4_params": dict(px4_params or {}),
                 "aligned_after_s": _first(gs, "aligned"), "position_valid_after_s": _first(gs, "position_valid"),
                 "armed_after_s": _first(gs, "armed"), "mode": _last_mode(gs),
                 "ulog": str(px4.ulogs()[-1]) if px4 is not None and px4.ulogs() else None,
                 "gcs_events": str(out / "gcs_events.json"),
                 # PX4's process lifetime on the wall clock [Unix s]: started, and stopped by us
                 "alive_unix": px4_alive_unix}
    if interrupted or failure:
        summary = {"interrupted": interrupted, "stopped": interrupted or failure, "completed": False, "diverged": False,
                   "wall_seconds": wall, "run_dir": str(out), "autopilot": "px4", "px4": px4_facts,
                   "sim_seconds": 0.0}
        if interrupted and reraise:
            raise Interrupted(status - 128)
        return summary, out, status
    return _merge(sc, scenario_file, out, px4_facts, wall, realtime)


def _merge(sc: Scenario, scenario_file: str | None, out: Path, px4_facts: dict, wall: float,
           realtime: bool) -> tuple[dict, Path, int]:
    try:
        _, simh = rundir.read_sim(out)
    except OSError as exc:
        raise LaunchFailed(f"the simulator wrote no history in {out}: {exc}") from None
    rep = json.loads((out / "sim_report.json").read_text()) if (out / "sim_report.json").exists() else {}
    link = rep.get("px4_link") or {}
    # flight step 0 went out at time_usec = started_after_s + one period (sitl/px4/sim_link.py:
    # wire time (n + 1) T), PX4's clock at that step
    t0_us = (None if link.get("started_after_s") is None
             else int(round(link["started_after_s"] * 1e6)) + int(link["period_us"]))
    ulog = Path(px4_facts["ulog"]) if px4_facts["ulog"] else None
    ap, ekf = px4_side_history(sc, simh, t0_us, ulog)
    metrics = tm.compute(simh, ap, False, sc.duration_s, sc.disturbances.pulse_start_s)
    metrics["diverged"] = bool(metrics["diverged"] or len(simh) < sc.steps)
    flight_wall = rep.get("flight_wall_seconds") or wall
    summary = dict(metrics, autopilot="px4", controller="px4", scenario=sc.name, rate_hz=sc.rate_hz,
                   mode="realtime" if realtime else "lockstep", processes=2, wall_seconds=flight_wall,
                   launcher_wall_seconds=wall,
                   real_time_factor=metrics["sim_seconds"] / flight_wall if flight_wall else math.inf,
                   sim_report=rep, px4=dict(px4_facts, ekf2=ekf), run_dir=str(out))
    (out / "ekf2.json").write_text(json.dumps(ekf, indent=1) + "\n")
    rundir.write(out, simh, ap, summary, {"scenario": sc, "controller": "px4", "scenario_file": scenario_file})
    status = 1 if summary["diverged"] else 0
    return summary, out, status


def comparison_row(run_dir: str | Path) -> dict:
    """One row of the paper-law-vs-PX4 table from a run directory (either autopilot): the fly
    metrics and :func:`telemetry.metrics.pulse_response` of the tracking error h − h_d."""
    r = rundir.read(run_dir)
    m, cfg = r["metrics"], r["config"]
    t, err = r["sim"][:, hc.C_T], r["sim"][:, hc.C_H] - r["ap"][:, sig.H_D]
    pulse = (cfg.get("scenario") or {}).get("disturbances", {}).get("pulse", {}).get("start_s", 60.0)
    row = {k: m.get(k) for k in ("max_abs_error_m", "max_abs_error_after_20s_m", "rms_error_m",
                                  "max_abs_elevator_deg", "elevator_total_variation_deg",
                                  "peak_abs_q_after_2s_deg_s", "diverged")}
    row["controller"] = m.get("controller")
    row.update({f"pulse_{k}": v for k, v in tm.pulse_response(t, err, r["sim"][:, hc.C_Q], float(pulse)).items()})
    return row
