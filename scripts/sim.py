"""``saucer-sitl sim``: the plant-simulator process on its own (:func:`sitl.process.run_simulator`)."""

from __future__ import annotations

import argparse

from scripts.common import (
    allow_remote_arg,
    hil_key,
    hil_link_args,
    load_scenario,
    positive,
    scenario_args,
    telemetry_args,
    telemetry_factory,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    scenario_args(p)
    p.add_argument("--hil", default="udpout:127.0.0.1:14560", help="HIL link (pymavlink connection string)")
    p.add_argument("--real-time", action="store_true")
    p.add_argument("--speed", type=positive(float), default=1.0)
    p.add_argument("--timeout", type=positive(float), default=10.0, help="give up after this long without a reply [s]")
    p.add_argument("--startup-timeout", type=positive(float), default=120.0,
                   help="how long to wait for the first reply (the autopilot may still be compiling) [s]")
    p.add_argument("--max-catchup", type=positive(float), default=0.02, metavar="S",
                   help="real time: fly ticks missed in a stall up to this long back to back to keep "
                        "sim time on the wall clock; a longer stall re-bases the clock (a counted slip) [s]")
    p.add_argument("--sysid", type=int, default=1)
    p.add_argument("--autopilot-sysid", type=int, default=1)
    p.add_argument("--out", metavar="DIR")
    p.add_argument("--hil-local-port", type=int, default=0, metavar="PORT",
                   help="udpout: send from this local port (default: an ephemeral one), so that the "
                        "autopilot can be told to accept this simulator only (--hil-peer)")
    hil_link_args(p, "actuators")
    allow_remote_arg(p)
    telemetry_args(p)


def run_cli(args) -> int:
    from sitl.process import run_simulator

    sc = load_scenario(args)
    return run_simulator(sc, args.hil, realtime=args.real_time, speed=args.speed,
                         timeout_s=args.timeout, startup_timeout_s=args.startup_timeout,
                         max_catchup_s=args.max_catchup,
                         out_dir=args.out, sysid=args.sysid,
                         autopilot_sysid=args.autopilot_sysid, taps_factory=telemetry_factory("sim", args),
                         allow_remote=args.allow_remote, hil_peer=args.hil_peer, hil_key=hil_key(args),
                         local_port=args.hil_local_port)
