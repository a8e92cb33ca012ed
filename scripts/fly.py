"""``saucer-sitl fly``: fly a scenario, two processes over UDP (lockstep) by default, or in one process."""

from __future__ import annotations

import argparse
import os

from scripts.common import (
    EXIT_FAILED,
    EXIT_OK,
    UsageError,
    allow_remote_arg,
    controller_args,
    controller_params,
    emit,
    load_scenario,
    loop_delay_arg,
    loop_delay_us,
    positive,
    scenario_args,
    signing_args,
    signing_key,
    telemetry_args,
    telemetry_factory,
    wait_arg,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    scenario_args(p)
    controller_args(p)
    p.add_argument("--in-process", action="store_true", help="fly the same closed loop in one process")
    p.add_argument("--autopilot", choices=("ours", "px4"), default="ours",
                   help="flight controller: ours (default: the --controller law in our autopilot process) or px4: "
                        "a PX4 SITL build (--px4) flies our plant as its simulator (see docs/px4.md)")
    p.add_argument("--px4", metavar="DIR",
                   help="--autopilot px4: PX4 SITL directory with bin/px4 and etc/ (a build/px4_sitl_default "
                        "or a package; default $SAUCER_PX4_DIR, else ../shared/px4-sitl-v1.14.0 beside the repo)")
    p.add_argument("--px4-instance", type=int, metavar="N",
                   help="--autopilot px4: PX4 instance number (default: the first free one of 40-199)")
    p.add_argument("--px4-param", action="append", default=[], metavar="NAME=VALUE",
                   help="--autopilot px4: a PX4 parameter set after our airframe's (repeatable; e.g. "
                        "FW_T_ALT_TC=2; PWM_MAIN_FUNCn / CA_* reach the simulator's channel map too)")
    p.add_argument("--real-time", action="store_true", help="step the simulator on the wall clock")
    p.add_argument("--protocol", choices=("state", "sensors"), default="state",
                   help="HIL_STATE, or raw sensors (HIL_SENSOR + HIL_GPS) flown through the autopilot's INS")
    p.add_argument("--link", choices=("udp", "pty"), default="udp",
                   help="HIL link of the two processes: udp (default), or pty: a serial line over two "
                        "pseudo-terminals with the wire time of --baud emulated (try a baud rate before "
                        "buying the cable)")
    p.add_argument("--baud", type=positive(int), default=921600,
                   help="--link pty: line rate [bit/s] (default 921600; 460800, 115200, 57600 ...)")
    p.add_argument("--usb-frame-ms", type=float, default=0.0,
                   help="--link pty: deliver on USB frame boundaries of this period [ms] (USB CDC: 1)")
    p.add_argument("--speed", type=positive(float), default=1.0,
                   help="real-time speed factor (like PX4_SIM_SPEED_FACTOR)")
    loop_delay_arg(p, default=None)
    p.add_argument("--timeout", type=positive(float), default=10.0, help="lockstep stall timeout [s]")
    p.add_argument("--peer-timeout", type=positive(float), metavar="S",
                   help="real time: the simulator flies on held controls this long without the autopilot, "
                        "then ends the flight with status 1 [s; default 10, as PX4's COM_DL_LOSS_T]")
    p.add_argument("--restart-autopilot", type=_count, metavar="N",
                   help="start the autopilot again when it dies mid-flight, up to N times (same HIL port and "
                        "key; the simulator flies on held controls meanwhile); beyond N the simulator's peer "
                        "timeout ends the flight (default: an autopilot that dies stops the flight)")
    p.add_argument("--autopilot-standby", action="store_true",
                   help="with --restart-autopilot: keep the next autopilot warm (imported, kernels loaded, "
                        "warmed up) and let it fly when the last one dies: a gap of milliseconds instead of "
                        "a process start (seconds)")
    p.add_argument("--replug-serial-at", type=float, metavar="T",
                   help="--link pty, fault injection: a serial device (--replug-end) is unplugged at about T s "
                        "of the flight and plugged back --replug-down later (a USB replug; the relay does it)")
    p.add_argument("--replug-down", type=positive(float), default=1.0, metavar="S",
                   help="--replug-serial-at: how long the device is away [s] (default 1)")
    p.add_argument("--replug-end", choices=("simulator", "autopilot"), default="simulator",
                   help="--replug-serial-at: whose serial device is unplugged: the simulator's (default) or the "
                        "autopilot's (a flight controller's USB; it waits for its device and flies on)")
    p.add_argument("--kill-autopilot-at", type=float, metavar="T",
                   help="fault injection: the autopilot kills itself with SIGKILL at T s of simulated time "
                        "(autopilot --crash-at; a restarted one does not)")
    p.add_argument("--pin-cpu", type=_pin_cpu, default="auto", metavar="CPU|auto|none",
                   help="both processes on one CPU: auto (default) pins a lockstep run to the idlest "
                        "CPU (faster: measured by saucer-sitl bench) and leaves real time to the "
                        "scheduler; none never pins")
    wait_arg(p, launcher=True)
    p.add_argument("--nice", type=_nice, default="auto", metavar="N|auto|none",
                   help="niceness of both processes: auto (default) runs a real-time flight at -10, ahead "
                        "of other work on the machine (needs root or CAP_SYS_NICE; without, the headline "
                        "says so), and leaves lockstep alone; none never changes it")
    p.add_argument("--sched", choices=("auto", "fifo", "fifo-autopilot", "nice"), default="auto",
                   help="real time: auto (default) and fifo run the autopilot and the simulator SCHED_FIFO 10 once "
                        "warmed up when permitted (root or CAP_SYS_NICE; otherwise they keep --nice and say so), "
                        "as PX4 runs its tasks; fifo-autopilot: the autopilot only; nice: never. Lockstep is "
                        "never FIFO (fifo is refused there) (docs/real-time.md)")
    p.add_argument("--out", metavar="DIR", help="run directory to write (default: a temporary one)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--gcs", action="append", metavar="URL",
                   help="ground-station link of the autopilot (repeatable; default udpout 14550 and 14540)")
    p.add_argument("--no-gcs", action="store_true", help="no ground-station link")
    p.add_argument("--no-tlog", action="store_true",
                   help="with --out: no .tlog of the HIL link (the simulator's hil.tlog, 12 MB per "
                   "simulated minute at 1 kHz) nor of the ground-station links (gcs.tlog); the histories and "
                   "the journal are kept (docs/long-flights.md)")
    p.add_argument("--no-journal", action="store_true",
                   help="with --out: no replay journal (autopilot_journal.bin, 10 MB per simulated "
                   "minute at 1 kHz): saucer-sitl replay cannot re-run the flight (docs/long-flights.md)")
    p.add_argument("--no-hil-signing", action="store_true",
                   help="two processes: do not sign the HIL link (default: signed with a fresh key per flight "
                        "that the launcher hands each child through a pipe)")
    allow_remote_arg(p)
    signing_args(p)
    telemetry_args(p)


def _count(s: str) -> int:
    """``--restart-autopilot``: a count >= 0."""
    try:
        n = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{s!r}: expected a whole number of restarts") from None
    if n < 0:
        raise argparse.ArgumentTypeError(f"{n}: restarts are >= 0")
    return n


def gaps_line(m: dict) -> str:
    """The autopilot's silences the simulator flew through, and the error after each."""
    parts = [f"t = {g['start_s']:.3f}-{g['end_s']:.3f} s ({g['duration_s']:.3f} s, {g['held_steps']} held), "
             f"max |h - h_d| after {g['max_abs_error_after_m']:.4f} m" for g in m.get("peer_gaps", [])]
    parts += [f"t = {g['start_s']:.3f} s to the end, never back" for g in m.get("peer_gaps_open", [])]
    return "; ".join(parts)


def _sched_note(summary: dict) -> str:
    """Both processes' scheduling for the headline, where it is not plain niceness."""
    from sitl.link.wait import describe_sched

    parts = [f"{who} {describe_sched(s)}" for who, s in (("autopilot", summary.get("process_scheduling")),
                                                        ("simulator", summary.get("sim_scheduling")))
             if s and (s["policy"] == "fifo" or "note" in s)]
    return "".join(", " + p for p in parts)


def _nice(s: str):
    """``--nice``: an integer in [-20, 19], ``auto`` or ``none``."""
    if s in ("auto", "none"):
        return None if s == "none" else s
    try:
        n = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{s!r}: expected an integer niceness, auto or none") from None
    if not -20 <= n <= 19:
        raise argparse.ArgumentTypeError(f"{n}: niceness is between -20 and 19")
    return n


def _pin_cpu(s: str):
    if s in ("auto", "none"):
        return s
    try:
        cpu = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a CPU number, auto or none, got {s!r}") from None
    if cpu < 0:
        raise argparse.ArgumentTypeError(f"CPU number must be >= 0, got {cpu}")
    return cpu


def telemetry_passthrough(args) -> list[str]:
    """The telemetry flags to hand to both child processes."""
    if getattr(args, "rerun", "off") == "off":
        return []
    if not args.recording_id:      # one recording for both processes (telemetry.rerun_stream)
        import uuid

        args.recording_id = str(uuid.uuid4())
    return ["--rerun", args.rerun, "--recording-id", args.recording_id]


def latency_line(lat: dict, superseded: int | None = None) -> str:
    """``p50 … / p99 … / p99.9 … / max … ms`` of a latency summary (ms), and states superseded."""
    if not lat.get("n"):
        return "no state answered"
    tail = f" ({superseded} states superseded)" if superseded else ""
    return (f"p50 {lat['p50']:.3f} / p99 {lat['p99']:.3f} / p99.9 {lat['p99.9']:.3f} / max {lat['max']:.2f} ms"
            + tail)


def link_line(link: dict, sim_report: dict) -> str:
    """Loop delay predicted over, TIMESYNC round trip and the simulator's control age (ms)."""
    rtt = link.get("rtt_ms") or {}
    age = sim_report.get("control_age_ms") or {}
    parts = [f"delay {link['delay_ms']:.0f} ms predicted ({link['predicted_periods']} periods)"]
    if (q := sim_report.get("loop_delay")):
        parts[0] += f", held constant ({q['on_time']} controls on time, {q['late']} late, {q['superseded']} superseded)"
    if rtt:
        parts.append(f"RTT p50 {rtt['p50']:.3f} / p99 {rtt['p99']:.3f} ms, jitter {rtt['jitter']:.3f} ms")
    if age:
        parts.append(f"control age p50 {age['p50']:.0f} / p99 {age['p99']:.0f} ms")
    if link.get("beyond_delay_margin"):
        parts.append(f"BEYOND the {link['delay_margin_ms']:.0f} ms margin")
    return "; ".join(parts)


def metrics_table(m: dict) -> str:
    nan = float("nan")
    rows = [("max |h - h_d|", f"{m['max_abs_error_m']:.4f} m"),
            ("max |h - h_d|, t > 20 s", f"{m['max_abs_error_after_20s_m']:.4f} m"),
            ("RMS error", f"{m['rms_error_m']:.4f} m"),
            ("max |δ1LR|", f"{m['max_abs_elevator_deg']:.2f} deg"),
            ("δ1LR total variation 2-100 s", f"{m['elevator_total_variation_deg']:.1f} deg"),
            ("peak |q| after 2 s", f"{m['peak_abs_q_after_2s_deg_s']:.2f} deg/s"),
            ("α range", f"{m.get('alpha_min_deg', nan):.2f} .. {m.get('alpha_max_deg', nan):.2f} deg"),
            ("ESO d_μ error after 2 s (max / rms)",
             f"{m.get('eso_mu_max_abs_error_after_2s', nan):.3f} / "
             f"{m.get('eso_mu_rms_error_after_2s', nan):.3f} rad/s"),
            ("ESO d_q error after 2 s (max / rms)",
             f"{m.get('eso_q_max_abs_error_after_2s', nan):.3f} / {m.get('eso_q_rms_error_after_2s', nan):.3f} rad/s²"),
            ("survived t = 60 s pulse", str(m.get("survived_pulse"))),
            ("diverged", str(m["diverged"])),
            *([("autopilot reply latency", latency_line(lat, m.get("autopilot_superseded")))]
              if (lat := m.get("autopilot_reply_latency_ms")) else []),
            *([("link", link_line(m["autopilot_link"], m.get("sim_report", {})))]
              if m.get("mode") == "realtime" and m.get("autopilot_link") else []),
            *([("autopilot gaps flown through", gaps_line(m))]
              if m.get("peer_gaps") or m.get("peer_gaps_open") else []),
            *([("autopilot lives", ", ".join(f"{life['ended']}" + (" (restarted)" if life["restarted"] else "")
                                             for life in m["autopilot_lives"]))] if m.get("autopilot_lives") else []),
            *([("simulator ended", m["sim_error"])] if m.get("sim_error") else []),
            ("simulated / wall", f"{m['sim_seconds']:.1f} s / {m['wall_seconds']:.2f} s "
                                  f"(real-time factor {m['real_time_factor']:.1f})")]
    w = max(len(r[0]) for r in rows)
    return "\n".join(f"  {a:<{w}}  {b}" for a, b in rows)


def px4_lines(s: dict) -> str:
    """The PX4 flight's own lines: instance, alignment, arming, mode, EKF2 against the truth."""
    px = s.get("px4", {})
    ekf = px.get("ekf2", {})

    def fig(key, unit):
        v = ekf.get(key) or {}
        return f"{v['max_abs']:.3f} / {v['rms']:.3f} {unit}" if v.get("n") else "—"
    rows = [("PX4 instance / mode", f"{px.get('instance')} / {px.get('mode')}"),
            ("aligned / armed (PX4 time)", f"{px.get('aligned_after_s')} s / {px.get('armed_after_s')} s"),
            ("EKF2 altitude err max / rms", fig("altitude_m", "m")),
            ("EKF2 altitude err about its mean", fig("altitude_about_mean_m", "m")),
            ("EKF2 pitch err max / rms", fig("pitch_deg", "deg")),
            ("EKF2 v_down err max / rms", fig("vertical_speed_m_s", "m/s")),
            ("EKF2 airspeed err max / rms", fig("airspeed_m_s", "m/s")),
            ("ULog", str(px.get("ulog")))]
    return "\n".join(f"  {a:<36}  {b}" for a, b in rows)


def run_px4(args, sc) -> int:
    """``fly --autopilot px4`` (:mod:`sitl.flight.px4_flight`)."""
    from sitl.flight import px4_flight
    from sitl.px4 import instance as px4i

    for flag, bad in (("--in-process", args.in_process), ("--link pty", args.link != "udp"),
                      ("--rerun", getattr(args, "rerun", "off") != "off"),
                      ("--restart-autopilot", args.restart_autopilot is not None),
                      ("--kill-autopilot-at", args.kill_autopilot_at is not None)):
        if bad:
            raise UsageError(f"--autopilot px4: {flag} is not supported (PX4 is its own process)")
    try:
        px4i.resolve_px4_dir(args.px4)
    except px4i.Px4Error as exc:
        raise UsageError(str(exc)) from None
    try:
        params = px4i.parse_params(args.px4_param)
    except px4i.Px4Error as exc:
        raise UsageError(str(exc)) from None
    try:
        summary, out, status = px4_flight.fly_px4(sc, args.scenario, args.out, px4_dir=args.px4,
                                                  instance=args.px4_instance, realtime=args.real_time,
                                                  speed=args.speed, timeout_s=args.timeout, px4_params=params)
    except px4i.Px4Error as exc:
        emit({"stopped": str(exc), "completed": False, "diverged": False}, args.json, f"saucer-sitl fly: {exc}")
        return EXIT_FAILED
    if "stopped" in summary:
        emit(summary, args.json, f"saucer-sitl fly --autopilot px4: {summary['stopped']}; run dir {out}")
        return status
    human = (f"saucer-sitl fly: {sc.name}, PX4 SITL ({summary['mode']}), run dir {out}\n"
             + metrics_table(summary) + "\n" + px4_lines(summary))
    emit(summary, args.json, human)
    return status


def run_cli(args) -> int:
    from sitl.flight import in_process

    sc = load_scenario(args)
    if sc.failures and (args.protocol != "sensors" or args.autopilot == "px4"):
        raise UsageError("the scenario's [[failures]] act on our sensor models: fly with --protocol sensors "
                         "(and our autopilot)")
    if args.autopilot == "px4":
        if args.loop_delay_ms not in (None, "off"):
            raise UsageError("--autopilot px4: --loop-delay-ms is for our autopilot (PX4 does not predict over it)")
        return run_px4(args, sc)
    params = controller_params(args, sc)
    delay_us = loop_delay_us(args.loop_delay_ms, sc, realtime=args.real_time and not args.in_process,
                             baud=args.baud if args.link == "pty" else None, signed=not args.no_hil_signing,
                             usb_frame_ms=args.usb_frame_ms, speed=args.speed)
    delay_args = ["--loop-delay-ms", repr(delay_us * 1e-3)] if delay_us else []
    if args.in_process:
        if args.real_time:
            raise UsageError("--real-time needs the two-process run (drop --in-process)")
        if args.signing_key_file:
            raise UsageError("--signing-key-file needs the two-process run (no ground-station link in-process)")
        if args.link != "udp":
            raise UsageError("--link pty needs the two-process run (drop --in-process)")
        if args.restart_autopilot is not None or args.kill_autopilot_at is not None:
            raise UsageError("--restart-autopilot and --kill-autopilot-at need the two-process run (drop --in-process)")

        from telemetry.progress import Progress

        bar = None if args.quiet else Progress(sc.duration_s)

        def progress(k, n, err):
            bar.update(k * sc.period_us * 1e-6, err)

        res = in_process.fly(sc, params, progress=progress if bar else None,
                         sim_taps=telemetry_factory("sim", args), ap_taps=telemetry_factory("autopilot", args),
                         protocol=args.protocol)
        if bar:
            bar.close()
        summary = res.summary()
        if args.out:
            from telemetry import rundir

            rundir.write(args.out, res.sim, res.ap, summary, {"scenario": sc, "controller": params,
                                                               "scenario_file": args.scenario})
            if res.sensors is not None:
                rundir.write_sensors(args.out, res.sensors)
            if res.failures is not None:
                import json
                from pathlib import Path

                (Path(args.out) / "failures.json").write_text(json.dumps(res.failures, indent=2) + "\n")
        mode = "in-process (MAVLink frames in memory)"
    else:
        from sitl.flight import launcher
        from sitl.link import endpoints

        if args.replug_serial_at is not None and args.link != "pty":
            raise UsageError("--replug-serial-at needs --link pty (a serial line to unplug)")
        if args.autopilot_standby and not args.restart_autopilot:
            raise UsageError("--autopilot-standby needs --restart-autopilot N (N >= 1)")
        if args.peer_timeout is not None and not args.real_time:
            raise UsageError("--peer-timeout is for real time (--real-time); lockstep gives up after --timeout")
        if args.sched.startswith("fifo") and not args.real_time:
            raise UsageError(f"--sched {args.sched} is for real time (--real-time): a lockstep process may spin on "
                             "its socket (--wait), and at SCHED_FIFO it would own its CPU")

        if (isinstance(args.pin_cpu, int) and hasattr(os, "sched_getaffinity")
                and args.pin_cpu not in os.sched_getaffinity(0)):
            raise UsageError(f"--pin-cpu {args.pin_cpu}: not one of the CPUs this process may use "
                             f"{sorted(os.sched_getaffinity(0))}")
        for url in args.gcs or []:           # refuse before two processes start (exit 2, not 1)
            endpoints.check_endpoint("ground-station link", endpoints.parse(url), args.allow_remote)
        if args.rerun == "serve" and not args.allow_remote:
            telemetry_factory("autopilot", args)
        signing = signing_key(args)   # checked here (exit 2 before any child starts); the child reads it again
        ap_args = ["--no-gcs"] if args.no_gcs else [a for url in (args.gcs or []) for a in ("--gcs", url)]
        ap_args += ["--no-journal"] if args.no_journal else []
        if signing is not None and args.signing_key_file is not None:
            ap_args += ["--signing-key-file", os.path.abspath(args.signing_key_file)]   # a path, never the key
        if args.allow_remote:
            ap_args += ["--allow-remote"]
        protocol_args = ["--protocol", args.protocol] if args.protocol != "state" else []
        summary, out, status = launcher.fly_two_process(
            sc, params, args.scenario, args.out, realtime=args.real_time, speed=args.speed,
            timeout_s=args.timeout, pin_cpu=args.pin_cpu, nice=args.nice,
            child_args=telemetry_passthrough(args) + protocol_args + (["--no-tlog"] if args.no_tlog else [])
            + delay_args,
            autopilot_args=ap_args, progress=not args.quiet, hil_signing=not args.no_hil_signing,
            reraise=False, link=args.link, baud=args.baud, usb_frame_ms=args.usb_frame_ms,
            restart_autopilot=args.restart_autopilot, kill_autopilot_at_s=args.kill_autopilot_at,
            peer_timeout_s=args.peer_timeout, autopilot_standby=args.autopilot_standby,
            replug_serial=(None if args.replug_serial_at is None
                           else (args.replug_serial_at, args.replug_down, args.replug_end)),
            wait=args.wait, sched=args.sched)
        summary["run_dir"] = str(out)
        summary["loop_delay_ms"] = delay_us * 1e-3 if delay_us else None
        if "stopped" in summary:   # a signal or a child ending early: what was flown, no metrics
            emit(summary, args.json, f"saucer-sitl fly: {summary['stopped']}: flew {summary['sim_seconds']:.3f} s "
                                      f"of {sc.duration_s:g} s; run dir {out}")
            return status
        over = "UDP" if args.link == "udp" else f"a pty serial line at {args.baud} baud"
        waiting = "waiting: spin, " if summary["wait_policy"] == "spin" else ""
        mode = (f"two processes over {over} ({summary['mode']}, {waiting}{summary['cpu_pinning']}, "
                f"{summary['process_priority']}{_sched_note(summary)}), run dir {out}")
    human = (f"saucer-sitl fly: {sc.name}, controller {params.controller}, "
             f"{sc.rate_hz:g} Hz, {mode}\n" + metrics_table(summary))
    emit(summary, args.json, human)
    return EXIT_FAILED if summary["diverged"] else EXIT_OK
