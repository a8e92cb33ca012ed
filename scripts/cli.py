"""``saucer-sitl``: the one console entry point (command-line contract of DEVELOPERS.md).

Exit status: 0 success, 1 a flight diverged or a check failed (or one of ``fly``'s processes
ended early), 2 bad usage or bad input, 130 / 143 ``fly`` or ``campaign`` stopped by SIGINT / SIGTERM.
With ``--json`` one JSON object goes to stdout; human text always goes to stderr.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2

CONTRACT_KEYS = ("max_abs_error_m", "max_abs_error_after_20s_m", "rms_error_m",
                 "max_abs_elevator_deg", "elevator_total_variation_deg",
                 "peak_abs_q_after_2s_deg_s", "diverged", "sim_seconds", "wall_seconds",
                 "real_time_factor")


class UsageError(Exception):
    pass


def _positive(kind):
    def conv(s: str):
        try:
            v = kind(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{s!r} is not a number") from None
        if not (math.isfinite(v) and v > 0):
            raise argparse.ArgumentTypeError(f"{s!r} must be > 0")
        return v
    return conv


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


def _scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", metavar="FILE", help="scenario TOML (default: the paper's Section 5)")
    p.add_argument("--rate", type=_positive(float), metavar="HZ", help="control rate (default: scenario's, 1000)")
    p.add_argument("--duration", type=_positive(float), metavar="S", help="override the scenario duration")


def _controller_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--controller", default="eso", choices=("eso", "acfb", "pid"),
                   help="eso: proposed ESO backstepping; acfb: adaptive command-filtered backstepping; "
                        "pid: cascaded PID")


def _telemetry_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rerun", default="off", choices=("off", "save", "spawn", "serve"),
                   help="live telemetry to rerun: save an .rrd (headless), spawn a viewer, or serve gRPC "
                        "(on every interface: needs --allow-remote)")
    p.add_argument("--rrd", metavar="FILE", help="where --rerun save writes (default: RUN_DIR/<side>.rrd)")
    p.add_argument("--recording-id", metavar="ID", help="rerun recording id shared by both processes")
    p.add_argument("--viewer", dest="rerun", action="store_const", const="spawn",
                   help="same as --rerun spawn: stream to a local rerun viewer")


def _allow_remote_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--allow-remote", action="store_true",
                   help="allow sockets off loopback: udpin:0.0.0.0:PORT (every interface), a LAN address, "
                        "udpout to another host, --rerun serve (default: refuse, exit 2)")


def _signing_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--signing-key-file", metavar="FILE",
                   help="MAVLink 2 signing on every ground-station link: FILE holds one line, the 32-byte key "
                        "as 64 hex digits or a passphrase (key = SHA-256 of it, as MAVProxy's 'signing key'); "
                        "or set $SAUCER_SITL_SIGNING_KEY. Unsigned or wrongly signed messages are dropped")


def _board_args(p: argparse.ArgumentParser) -> None:
    """``sim --board``: drive a real flight controller in HITL (sitl/board.py)."""
    p.add_argument("--protocol", choices=("state", "sensors"), default="state",
                   help="what the HIL link carries: HIL_STATE, or raw sensors (HIL_SENSOR + HIL_GPS)")
    p.add_argument("--board", choices=("px4",), default=None,
                   help="drive a flight controller on --hil DEVICE,BAUD as jMAVSim/Gazebo do a PX4 board in "
                        "HITL: heartbeats, sensors, its HIL_ACTUATOR_CONTROLS applied (real time)")
    p.add_argument("--gcs-forward", metavar="ENDPOINT",
                   help="--board: the board's other traffic to this ground station and back (udpout:HOST:PORT)")
    p.add_argument("--channel-map", metavar="NAME=CH,...",
                   help="--board: controls[] index of each effector (default PX4's fixed-wing AERT order: "
                        "ch_taileron=0,ch_elevator=1,ch_rudder=2,ch_throttle=3)")
    p.add_argument("--sensor-rate", type=_positive(float), default=250.0, metavar="HZ",
                   help="--board: HIL_SENSOR rate [Hz]")
    p.add_argument("--gps-rate", type=_positive(float), default=10.0, metavar="HZ", help="--board: HIL_GPS rate [Hz]")


def _host_port(s: str) -> tuple[str, int]:
    host, sep, port = s.rpartition(":")
    try:
        n = int(port)
    except ValueError:
        n = -1
    if not sep or not host or not 0 < n < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {s!r}")
    return host, n


def _hil_link_args(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--hil-peer", type=_host_port, metavar="HOST:PORT",
                   help=f"take {what} from this address only (default: "
                        + ("the udpout target; udpin: the first heartbeat's sender" if what == "actuators"
                           else "the first simulator whose state is answered") + "); others: dropped, wrong_peer")
    p.add_argument("--hil-signing-key-file", metavar="FILE",
                   help="MAVLink 2 signing on the HIL link: FILE holds the key as --signing-key-file does; "
                        "unsigned, forged and replayed frames are dropped and counted")
    p.add_argument("--hil-key-fd", type=int, metavar="FD", help=argparse.SUPPRESS)   # the launcher's pipe


def hil_key(args) -> bytes | None:
    """The HIL link's key: ``--hil-signing-key-file`` or the launcher's pipe (``--hil-key-fd``)."""
    from autopilot.process import read_key_fd, read_key_file
    from autopilot.signing import SigningKeyError

    if args.hil_signing_key_file and args.hil_key_fd is not None:
        raise UsageError("--hil-signing-key-file and --hil-key-fd: give one of them")
    try:
        if args.hil_key_fd is not None:
            return read_key_fd(args.hil_key_fd)
        if args.hil_signing_key_file:
            return read_key_file(args.hil_signing_key_file, "--hil-signing-key-file")
    except SigningKeyError as exc:
        raise UsageError(str(exc)) from None
    return None


def telemetry_factory(side: str, args):
    """taps_factory for a process, or None when telemetry is off."""
    if getattr(args, "rerun", "off") == "off":
        return None
    from telemetry import rerun_stream

    try:
        return rerun_stream.taps_factory(side, args)
    except ValueError as exc:        # e.g. --rerun spawn without a viewer executable
        raise UsageError(str(exc)) from None


def telemetry_passthrough(args) -> list[str]:
    """The telemetry flags to hand to both child processes."""
    if getattr(args, "rerun", "off") == "off":
        return []
    if not args.recording_id:      # one recording for both processes (telemetry.rerun_stream)
        import uuid

        args.recording_id = str(uuid.uuid4())
    return ["--rerun", args.rerun, "--recording-id", args.recording_id]


def load_scenario(args):
    from sitl import scenario as scn

    sc = scn.load(args.scenario)
    if args.rate is not None:
        sc = sc.with_rate(args.rate)
    if getattr(args, "duration", None) is not None:
        sc = dataclasses.replace(sc, duration_s=float(args.duration))
    return sc


def controller_params(args):
    from autopilot.controller import ControllerKind, ControllerParams

    return ControllerParams(kind=ControllerKind.parse(args.controller))


def _emit(result: dict, as_json: bool, human: str) -> None:
    print(human, file=sys.stderr)
    if as_json:
        print(json.dumps(result, sort_keys=True, default=str))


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
            ("simulated / wall", f"{m['sim_seconds']:.1f} s / {m['wall_seconds']:.2f} s "
                                  f"(real-time factor {m['real_time_factor']:.1f})")]
    w = max(len(r[0]) for r in rows)
    return "\n".join(f"  {a:<{w}}  {b}" for a, b in rows)


def cmd_fly(args) -> int:
    from scripts import flight

    sc = load_scenario(args)
    params = controller_params(args)
    if args.in_process:
        if args.real_time:
            raise UsageError("--real-time needs the two-process run (drop --in-process)")
        if args.signing_key_file:
            raise UsageError("--signing-key-file needs the two-process run (no ground-station link in-process)")
        if args.link != "udp":
            raise UsageError("--link pty needs the two-process run (drop --in-process)")

        from telemetry.progress import Progress

        bar = None if args.quiet else Progress(sc.duration_s)

        def progress(k, n, err):
            bar.update(k * sc.period_us * 1e-6, err)

        res = flight.fly(sc, params, progress=progress if bar else None,
                         sim_taps=telemetry_factory("sim", args), ap_taps=telemetry_factory("autopilot", args))
        if bar:
            bar.close()
        summary = res.summary()
        if args.out:
            from telemetry import rundir

            rundir.write(args.out, res.sim, res.ap, summary, {"scenario": sc, "controller": params,
                                                               "scenario_file": args.scenario})
        mode = "in-process (MAVLink frames in memory)"
    else:
        from scripts import launcher
        from sitl import endpoints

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
        if signing is not None and args.signing_key_file is not None:
            ap_args += ["--signing-key-file", os.path.abspath(args.signing_key_file)]   # a path, never the key
        if args.allow_remote:
            ap_args += ["--allow-remote"]
        summary, out, status = launcher.fly_two_process(
            sc, params, args.scenario, args.out, realtime=args.real_time, speed=args.speed,
            timeout_s=args.timeout, pin_cpu=args.pin_cpu, nice=args.nice, child_args=telemetry_passthrough(args),
            autopilot_args=ap_args, progress=not args.quiet, hil_signing=not args.no_hil_signing,
            reraise=False, link=args.link, baud=args.baud, usb_frame_ms=args.usb_frame_ms)
        summary["run_dir"] = str(out)
        if "stopped" in summary:   # a signal or a child ending early: what was flown, no metrics
            _emit(summary, args.json, f"saucer-sitl fly: {summary['stopped']}: flew {summary['sim_seconds']:.3f} s "
                                      f"of {sc.duration_s:g} s; run dir {out}")
            return status
        over = "UDP" if args.link == "udp" else f"a pty serial line at {args.baud} baud"
        mode = (f"two processes over {over} ({summary['mode']}, {summary['cpu_pinning']}, "
                f"{summary['process_priority']}), run dir {out}")
    human = (f"saucer-sitl fly: {sc.name}, controller {params.kind.name.lower()}, "
             f"{sc.rate_hz:g} Hz, {mode}\n" + metrics_table(summary))
    _emit(summary, args.json, human)
    return EXIT_FAILED if summary["diverged"] else EXIT_OK


def cmd_sim(args) -> int:
    from sitl.process import run_simulator

    sc = load_scenario(args)
    return run_simulator(sc, args.hil, realtime=args.real_time, speed=args.speed,
                         timeout_s=args.timeout, startup_timeout_s=args.startup_timeout,
                         max_catchup_s=args.max_catchup,
                         out_dir=args.out, sysid=args.sysid,
                         autopilot_sysid=args.autopilot_sysid, taps_factory=telemetry_factory("sim", args),
                         allow_remote=args.allow_remote, hil_peer=args.hil_peer, hil_key=hil_key(args),
                         local_port=args.hil_local_port, **board_options(args))


def board_options(args) -> dict:
    """``sim --board``: the HITL board link's options (sitl/board.py), checked here."""
    if args.board is None:
        if args.gcs_forward or args.channel_map:
            raise UsageError("--gcs-forward and --channel-map are for a HITL board (--board px4)")
        if args.protocol == "sensors":   # until SimulatorCore(protocol="sensors") is on this branch
            raise UsageError("--protocol sensors is for a HITL board (--board px4) until the sensor models land")
        return {}
    from sitl.board import BoardRates, parse_channel_map

    if args.protocol != "sensors":
        raise UsageError("a HITL board reads raw sensors: --board needs --protocol sensors")
    if args.speed != 1.0:
        raise UsageError("a HITL board runs on its own clock: --board flies at --speed 1 only")
    return {"board": args.board, "gcs_forward": args.gcs_forward,
            "channel_map": parse_channel_map(args.channel_map or ""),
            "board_rates": BoardRates(sensor_hz=args.sensor_rate, gps_hz=args.gps_rate)}


def cmd_autopilot(args) -> int:
    from autopilot.process import run_autopilot

    key = signing_key(args)
    hkey = hil_key(args)
    sc = load_scenario(args)
    return run_autopilot(controller_params(args), sc, args.hil, out_dir=args.out,
                         idle_exit_s=args.idle_exit, sysid=args.sysid, sim_sysid=args.sim_sysid,
                         lockstep=not args.no_lockstep_flag, taps_factory=telemetry_factory("autopilot", args),
                         signing_key=key, hil_peer=args.hil_peer, hil_key=hkey, **gcs_options(args))


def signing_key(args):
    """(key, source) of ``--signing-key-file`` or the environment, None without; bad ones: UsageError."""
    from autopilot.process import load_signing_key
    from autopilot.signing import SigningKeyError

    try:
        return load_signing_key(args.signing_key_file, os.environ)
    except SigningKeyError as exc:
        raise UsageError(str(exc)) from None


def gcs_options(args) -> dict:
    """run_autopilot keyword arguments of the ground-station flags."""
    from autopilot.process import DEFAULT_GCS

    links = [] if args.no_gcs else (args.gcs or list(DEFAULT_GCS))
    return {"gcs": links, "gcs_alt_min_m": args.gcs_alt_min, "gcs_alt_max_m": args.gcs_alt_max,
            "gcs_link_timeout_s": args.gcs_link_timeout, "param_file": args.param_file,
            "allow_remote": args.allow_remote}


def cmd_compare(args) -> int:
    from scripts import compare

    sc = load_scenario(args)
    result: dict = {"scenario": sc.name, "rate_hz": sc.rate_hz}
    rows = compare.controllers(sc, args.workers)
    for r in rows:
        r["signs_label"] = r["controller"]
    result["controllers"] = rows
    human = [f"saucer-sitl compare: {sc.name} at {sc.rate_hz:g} Hz (wire-quantised, compiled loop)",
             compare.table([dict(r, label=r["controller"]) for r in rows], "label")]
    failed = rows[0]["diverged"]
    if args.corners:
        crow = compare.corners(sc, workers=args.workers)
        for r in crow:
            r["label"] = "".join("+" if s > 0 else "-" for s in r["signs"])
        w = compare.worst(crow)
        result["corners"] = crow
        result["corners_worst"] = w
        human += ["", f"proposed controller on the 64 sign corners of ±{sc.uncertainty:.0%} "
                      f"(order {', '.join(__import__('sitl.aircraft', fromlist=['x']).COEFFICIENTS)}); worst first:",
                  compare.table(sorted(crow, key=lambda r: -r["max_abs_error_m"])[: args.top], "label"),
                  f"worst corner {w['label']}: max|e| {w['max_abs_error_m']:.4f} m, after 20 s "
                  f"{w['max_abs_error_after_20s_m']:.4f} m, diverged in {sum(r['diverged'] for r in crow)} of 64"]
        failed = failed or any(r["diverged"] for r in crow)
    if args.smoothness:
        sm = compare.smoothness(sc)
        result["smoothness"] = sm
        human += ["", f"smoothness vs 10 µs reference: TV(δ) {sm['wire']['elevator_total_variation_deg']:.1f} "
                      f"vs {sm['reference_10us']['elevator_total_variation_deg']:.1f} deg "
                      f"(ratio {sm['tv_ratio']:.3f}; reference sampled on the wire grid "
                      f"{sm['reference_tv_on_wire_grid_deg']:.1f} deg, ratio {sm['tv_ratio_on_wire_grid']:.3f}); "
                      f"peak|q|>2s {sm['wire']['peak_abs_q_after_2s_deg_s']:.2f} vs "
                      f"{sm['reference_10us']['peak_abs_q_after_2s_deg_s']:.2f} deg/s (ratio {sm['peak_q_ratio']:.3f})"]
    _emit(result, args.json, "\n".join(human))
    return EXIT_FAILED if failed else EXIT_OK


def cmd_report(args) -> int:
    from pathlib import Path

    from telemetry import report

    out = args.out or str(Path(args.run_dirs[0]) / "report")
    labels = args.labels.split(",") if args.labels else None
    try:
        res = report.make_report(args.run_dirs, out, labels)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    result = {"figures": [str(p) for p in res["figures"]], "summary_md": str(res["summary_md"]),
              "summary_json": str(res["summary_json"])}
    _emit(result, args.json, f"saucer-sitl report: {len(res['figures'])} figures and a summary in {out}\n"
                             + Path(res["summary_md"]).read_text())
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="saucer-sitl", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)

    f = sub.add_parser("fly", help="fly a scenario (default: two processes over UDP, lockstep)")
    _scenario_args(f)
    _controller_args(f)
    f.add_argument("--in-process", action="store_true", help="fly the same closed loop in one process")
    f.add_argument("--real-time", action="store_true", help="step the simulator on the wall clock")
    f.add_argument("--link", choices=("udp", "pty"), default="udp",
                   help="HIL link of the two processes: udp (default), or pty: a serial line over two "
                        "pseudo-terminals with the wire time of --baud emulated (try a baud rate before "
                        "buying the cable)")
    f.add_argument("--baud", type=_positive(int), default=921600,
                   help="--link pty: line rate [bit/s] (default 921600; 460800, 115200, 57600 ...)")
    f.add_argument("--usb-frame-ms", type=float, default=0.0,
                   help="--link pty: deliver on USB frame boundaries of this period [ms] (USB CDC: 1)")
    f.add_argument("--speed", type=_positive(float), default=1.0,
                   help="real-time speed factor (like PX4_SIM_SPEED_FACTOR)")
    f.add_argument("--timeout", type=_positive(float), default=10.0, help="lockstep stall timeout [s]")
    f.add_argument("--pin-cpu", type=_pin_cpu, default="auto", metavar="CPU|auto|none",
                   help="both processes on one CPU: auto (default) pins a lockstep run to the idlest "
                        "CPU (faster: measured by saucer-sitl bench) and leaves real time to the "
                        "scheduler; none never pins")
    f.add_argument("--nice", type=_nice, default="auto", metavar="N|auto|none",
                   help="niceness of both processes: auto (default) runs a real-time flight at -10, ahead "
                        "of other work on the machine (needs root or CAP_SYS_NICE; without, the headline "
                        "says so), and leaves lockstep alone; none never changes it")
    f.add_argument("--out", metavar="DIR", help="run directory to write (default: a temporary one)")
    f.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    f.add_argument("--quiet", action="store_true", help="no progress lines")
    f.add_argument("--gcs", action="append", metavar="URL",
                   help="ground-station link of the autopilot (repeatable; default udpout 14550 and 14540)")
    f.add_argument("--no-gcs", action="store_true", help="no ground-station link")
    f.add_argument("--no-hil-signing", action="store_true",
                   help="two processes: do not sign the HIL link (default: signed with a fresh key per flight "
                        "that the launcher hands each child through a pipe)")
    _allow_remote_arg(f)
    _signing_args(f)
    _telemetry_args(f)
    f.set_defaults(func=cmd_fly)

    c = sub.add_parser("compare", help="tables: proposed vs comparators, 64 uncertainty corners, smoothness")
    _scenario_args(c)
    c.add_argument("--corners", action="store_true", help="also fly the proposed law on the 64 sign corners")
    c.add_argument("--smoothness", action="store_true", help="also compare with the 10 µs-step reference (slow)")
    c.add_argument("--top", type=int, default=8, help="corner rows to print (worst first)")
    c.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    c.add_argument("--json", action="store_true")
    c.set_defaults(func=cmd_compare)

    s = sub.add_parser("sim", help="the plant-simulator process on its own")
    _scenario_args(s)
    s.add_argument("--hil", default="udpout:127.0.0.1:14560", help="HIL link (pymavlink connection string)")
    s.add_argument("--real-time", action="store_true")
    s.add_argument("--speed", type=_positive(float), default=1.0)
    s.add_argument("--timeout", type=_positive(float), default=10.0, help="give up after this long without a reply [s]")
    s.add_argument("--startup-timeout", type=_positive(float), default=120.0,
                   help="how long to wait for the first reply (the autopilot may still be compiling) [s]")
    s.add_argument("--max-catchup", type=_positive(float), default=0.02, metavar="S",
                   help="real time: fly ticks missed in a stall up to this long back to back to keep "
                        "sim time on the wall clock; a longer stall re-bases the clock (a counted slip) [s]")
    s.add_argument("--sysid", type=int, default=1)
    s.add_argument("--autopilot-sysid", type=int, default=1)
    s.add_argument("--out", metavar="DIR")
    s.add_argument("--hil-local-port", type=int, default=0, metavar="PORT",
                   help="udpout: send from this local port (default: an ephemeral one), so that the "
                        "autopilot can be told to accept this simulator only (--hil-peer)")
    _hil_link_args(s, "actuators")
    _allow_remote_arg(s)
    _telemetry_args(s)
    _board_args(s)
    s.set_defaults(func=cmd_sim)

    a = sub.add_parser("autopilot", help="the autopilot process on its own")
    _scenario_args(a)
    _controller_args(a)
    a.add_argument("--hil", default="udpin:127.0.0.1:14560", help="HIL link (pymavlink connection string)")
    a.add_argument("--idle-exit", type=float, default=0.0, help="exit after this long without HIL_STATE (0: never)")
    a.add_argument("--sysid", type=int, default=1)
    a.add_argument("--sim-sysid", type=int, default=1)
    a.add_argument("--no-lockstep-flag", action="store_true", help="clear flags bit 0 (real-time simulators)")
    a.add_argument("--out", metavar="DIR")
    a.add_argument("--gcs", action="append", metavar="URL",
                   help="ground-station link, repeatable, one UDP port per client: udpout:HOST:PORT sends to a "
                        "client (QGC, MAVProxy --master=udpin, MAVSDK udpin://), udpin:HOST:PORT waits for one "
                        "(default: udpout:127.0.0.1:14550 and udpout:127.0.0.1:14540, as PX4)")
    a.add_argument("--no-gcs", action="store_true", help="no ground-station link")
    a.add_argument("--gcs-alt-min", type=float, default=0.0, metavar="M",
                   help="lowest altitude target a ground station may command [m AMSL]")
    a.add_argument("--gcs-alt-max", type=float, default=5000.0, metavar="M",
                   help="highest altitude target a ground station may command [m AMSL]")
    a.add_argument("--gcs-link-timeout", type=_positive(float), default=5.0, metavar="S",
                   help="forget a udpin client silent this long [s, wall clock]")
    a.add_argument("--param-file", metavar="FILE",
                   help="parameter file (NAME VALUE lines): loaded at start if it exists, written on "
                        "MAV_CMD_PREFLIGHT_STORAGE (without it: written to OUT/params.parm, never loaded)")
    _hil_link_args(a, "states")
    _allow_remote_arg(a)
    _signing_args(a)
    _telemetry_args(a)
    a.set_defaults(func=cmd_autopilot)

    r = sub.add_parser("report", help="PNG figures like the paper's Figures 3-9 and a metrics summary")
    r.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="one or more run directories (overlaid)")
    r.add_argument("--out", metavar="DIR", help="output directory (default: RUN_DIR/report)")
    r.add_argument("--labels", help="comma-separated labels, one per run")
    r.add_argument("--json", action="store_true")
    r.set_defaults(func=cmd_report)

    cp = sub.add_parser("campaign", help="Monte Carlo / sweep campaign of many flights (see scripts/campaign.py)")
    from scripts import campaign as _campaign

    _campaign.add_arguments(cp)
    cp.set_defaults(func=_campaign.run_cli)

    b = sub.add_parser("bench", help="benchmarks: real-time factors measured side by side in one run")
    from scripts import bench as _bench

    _bench.add_arguments(b)
    b.set_defaults(func=_bench.run_cli)

    fl = sub.add_parser("faults", help="table: tracking error vs link loss and delay (real time through a fault relay)")
    from scripts import faults as _faults

    _faults.add_arguments(fl)
    fl.set_defaults(func=_faults.run_cli)

    rp = sub.add_parser("replay", help="replay a recorded flight into a fresh autopilot core; check every frame "
                                       "bit for bit (exit 1 names the first difference)")
    from scripts import replay as _replay

    _replay.add_arguments(rp)
    rp.set_defaults(func=_replay.run_cli)

    ex = sub.add_parser("export", help="a run directory's histories as CSV files (--csv)")
    from scripts import export as _export

    _export.add_arguments(ex)
    ex.set_defaults(func=_export.run_cli)

    rl = sub.add_parser("relay", help="fault-injecting UDP relay: drop, delay, duplicate, reorder (seeded)")
    from scripts import relay as _relay

    _relay.add_arguments(rl)
    rl.set_defaults(func=_relay.run_cli)
    return ap


def main(argv: list[str] | None = None) -> int:
    from autopilot.core import AutopilotCore  # noqa: F401  (import errors surface as crashes, not usage)
    from sitl.endpoints import EndpointError
    from sitl.parameters import ParameterError
    from sitl.scenario import ScenarioError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        status = args.func(args)
    except (UsageError, ScenarioError, ParameterError, EndpointError) as exc:
        print(f"saucer-sitl {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if argv is None and _quick_exit(args):
        # Every file is written and closed; the interpreter's teardown (numba's and LLVM's)
        # took 0.5-0.7 s more (measured), which a stopped flight cannot spend: its 1 s is for
        # ending the processes. Not with rerun, whose recording may still flush at exit.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
    return status


def _quick_exit(args) -> bool:
    """The process ends without the interpreter's teardown (sim, autopilot, two-process fly,
    campaign: its store is fsync'ed and closed, its workers joined, when it returns)."""
    if args.command == "campaign":
        return True
    if args.command not in ("sim", "autopilot", "fly") or getattr(args, "rerun", "off") != "off":
        return False
    return not getattr(args, "in_process", False)


if __name__ == "__main__":
    # `python -m scripts.cli` (the launcher, the tests): subcommands that import UsageError
    # from scripts.cli must get this module's class, not a second copy main() does not catch
    sys.modules.setdefault("scripts.cli", sys.modules[__name__])
    sys.exit(main())
