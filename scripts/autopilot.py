"""``saucer-sitl autopilot``: the autopilot process on its own (:func:`autopilot.process.run_autopilot`)."""

from __future__ import annotations

import argparse
import dataclasses

from scripts.common import (
    UsageError,
    allow_remote_arg,
    controller_args,
    controller_params,
    cpu_arg,
    hil_key,
    hil_link_args,
    load_scenario,
    loop_delay_arg,
    loop_delay_us,
    positive,
    scenario_args,
    serial_baud,
    signing_args,
    signing_key,
    telemetry_args,
    telemetry_factory,
    wait_arg,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    scenario_args(p)
    controller_args(p)
    p.add_argument("--hil", default="udpin:127.0.0.1:14560", help="HIL link (pymavlink connection string)")
    p.add_argument("--idle-exit", type=float, default=0.0, help="exit after this long without HIL_STATE (0: never)")
    p.add_argument("--sysid", type=int, default=1)
    p.add_argument("--sim-sysid", type=int, default=1)
    p.add_argument("--protocol", choices=("state", "sensors"), default="state",
                   help="what the HIL link carries: HIL_STATE, or HIL_SENSOR + HIL_GPS flown through the INS")
    p.add_argument("--no-lockstep-flag", action="store_true", help="clear flags bit 0 (real-time simulators)")
    p.add_argument("--out", metavar="DIR")
    p.add_argument("--no-tlog", action="store_true", help="with --out: no gcs.tlog of the ground-station links")
    p.add_argument("--no-journal", action="store_true",
                   help="with --out: no replay journal (autopilot_journal.bin, 10 MB per simulated "
                   "minute at 1 kHz): saucer-sitl replay cannot re-run the flight (docs/long-flights.md)")
    p.add_argument("--gcs", action="append", metavar="URL",
                   help="ground-station link, repeatable, one UDP port per client: udpout:HOST:PORT sends to a "
                        "client (QGC, MAVProxy --master=udpin, MAVSDK udpin://), udpin:HOST:PORT waits for one "
                        "(default: udpout:127.0.0.1:14550 and udpout:127.0.0.1:14540, as PX4)")
    p.add_argument("--no-gcs", action="store_true", help="no ground-station link")
    p.add_argument("--gcs-alt-min", type=float, default=0.0, metavar="M",
                   help="lowest altitude target a ground station may command [m AMSL]")
    p.add_argument("--gcs-alt-max", type=float, default=5000.0, metavar="M",
                   help="highest altitude target a ground station may command [m AMSL]")
    p.add_argument("--gcs-link-timeout", type=positive(float), default=5.0, metavar="S",
                   help="forget a udpin client silent this long [s, wall clock]")
    p.add_argument("--crash-at", type=float, metavar="T",
                   help="fault injection: the process kills itself with SIGKILL on the first state at or after "
                        "T s of simulated time, as a crash or the OOM killer would (nothing written after it)")
    p.add_argument("--standby-fd", type=int, metavar="FD",
                   help="a warm spare started by fly --autopilot-standby: warm up, then wait for one byte on "
                        "this inherited pipe before opening the HIL link (end of file: exit 0)")
    p.add_argument("--param-file", metavar="FILE",
                   help="parameter file (NAME VALUE lines): loaded at start if it exists, written on "
                        "MAV_CMD_PREFLIGHT_STORAGE (without it: written to OUT/params.parm, never loaded)")
    hil_link_args(p, "states")
    loop_delay_arg(p)
    wait_arg(p)
    cpu_arg(p)
    p.add_argument("--fifo", type=int, metavar="PRIO",
                   help="real time (--no-lockstep-flag) only: run SCHED_FIFO at PRIO (1-99) once warmed up, when "
                        "permitted (root or CAP_SYS_NICE; otherwise its niceness stays, and it says so); "
                        "saucer-sitl fly --sched sets it")
    allow_remote_arg(p)
    signing_args(p)
    telemetry_args(p)


def run_cli(args) -> int:
    from autopilot.process import run_autopilot

    if args.fifo is not None and not args.no_lockstep_flag:
        raise UsageError("--fifo is for real time (--no-lockstep-flag) only: a lockstep process may spin on its "
                         "socket (--wait), and at SCHED_FIFO it would own its CPU")
    if args.fifo is not None and not 1 <= args.fifo <= 99:
        raise UsageError(f"--fifo {args.fifo}: a SCHED_FIFO priority is 1 to 99")

    key = signing_key(args)
    hkey = hil_key(args)
    sc = load_scenario(args)
    params = controller_params(args, sc)
    delay_us = loop_delay_us(args.loop_delay_ms, sc, realtime=args.no_lockstep_flag, baud=serial_baud(args.hil),
                             signed=hkey is not None)
    if delay_us:      # the simulator flies each control at this age: predict over exactly it
        params = dataclasses.replace(params, link=params.link.replace(delay_ms=delay_us * 1e-3))
    return run_autopilot(params, sc, args.hil, out_dir=args.out,
                         idle_exit_s=args.idle_exit, sysid=args.sysid, sim_sysid=args.sim_sysid,
                         lockstep=not args.no_lockstep_flag, taps_factory=telemetry_factory("autopilot", args),
                         signing_key=key, hil_peer=args.hil_peer, hil_key=hkey, protocol=args.protocol,
                         tlog=not args.no_tlog, journal=not args.no_journal, crash_at_s=args.crash_at,
                         standby_fd=args.standby_fd, wait=args.wait, cpu=args.cpu, fifo=args.fifo,
                         **gcs_options(args))


def gcs_options(args) -> dict:
    """run_autopilot keyword arguments of the ground-station flags."""
    from autopilot.process import DEFAULT_GCS

    links = [] if args.no_gcs else (args.gcs or list(DEFAULT_GCS))
    return {"gcs": links, "gcs_alt_min_m": args.gcs_alt_min, "gcs_alt_max_m": args.gcs_alt_max,
            "gcs_link_timeout_s": args.gcs_link_timeout, "param_file": args.param_file,
            "allow_remote": args.allow_remote}
