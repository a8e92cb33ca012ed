"""``saucer-sitl relay``: the fault-injecting relay on its own, over UDP or between two ptys
(:mod:`sitl.flight.relay`, its link model :mod:`sitl.flight.link_model`)."""

from __future__ import annotations

import argparse
import json

from scripts.common import UsageError, add_link_model_arguments, link_model_kwargs
from sitl.flight.link_model import DOWN, UP, LinkFaults
from sitl.flight.relay import parse_hostport, run_pty_relay, run_relay


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--listen", metavar="HOST:PORT", help="where the client (simulator) sends")
    p.add_argument("--target", metavar="HOST:PORT", help="where to forward (autopilot)")
    p.add_argument("--upstream-port", type=int, default=0, metavar="PORT",
                   help="the port datagrams to the target are sent from (default: an ephemeral one)")
    p.add_argument("--pty", action="store_true",
                   help="relay between two pseudo-terminals instead (a serial line: give --baud); "
                        "prints their paths for sim --hil and autopilot --hil")
    p.add_argument("--pty-fds", metavar="A,B", help=argparse.SUPPRESS)   # the launcher's inherited masters
    p.add_argument("--replug-at", type=float, metavar="S",
                   help="--pty: unplug one end (--replug-end) S s after the autopilot's first byte (a USB replug: "
                        "the pty closed, --replug-link removed), plug a new one in --replug-down later")
    p.add_argument("--replug-down", type=float, default=1.0, metavar="S", help="--replug-at: how long unplugged [s]")
    p.add_argument("--replug-end", choices=("simulator", "autopilot"), default="simulator",
                   help="--replug-at: which end is unplugged: the simulator's (default) or the autopilot's "
                        "(a flight controller's USB)")
    p.add_argument("--replug-link", metavar="PATH",
                   help="--replug-at: the unplugged end's device, a symlink to its pty the relay keeps pointing at "
                        "the current one (give sim --hil PATH,BAUD, or autopilot --hil PATH,BAUD)")
    p.add_argument("--drop", type=float, default=0.0, help="loss probability per datagram, each direction")
    p.add_argument("--delay-ms", type=float, default=0.0, help="added delay per direction [ms]")
    p.add_argument("--jitter-ms", type=float, default=0.0,
                   help="extra delay per datagram on [0, J) [ms], drawn from --jitter-dist")
    p.add_argument("--baud", type=float, default=0.0,
                   help="serial line rate [bit/s]: bytes x 10 / baud per frame, FIFO (0: no serial line)")
    add_link_model_arguments(p)
    p.add_argument("--duplicate", type=float, default=0.0, help="duplicate probability per datagram")
    p.add_argument("--reorder", type=float, default=0.0, help="probability a datagram is held back")
    p.add_argument("--reorder-ms", type=float, default=2.0, help="how long a reordered datagram is held [ms]")
    p.add_argument("--direction", choices=("both", UP, DOWN), default="both",
                   help="which direction gets the faults (up: client to target)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, default=None, help="stop after this long [s] (default: on SIGTERM)")
    p.add_argument("--report", metavar="FILE", help="write the counts here as JSON on exit")
    p.add_argument("--json", action="store_true", help="print the report on stdout on exit")
    p.add_argument("--allow-remote", action="store_true",
                   help=("allow addresses off loopback (the relay binds the listen host; "
                         "docs/ground-stations-and-security.md)"))


def faults_from_args(args) -> tuple[LinkFaults, LinkFaults]:
    f = LinkFaults(drop=args.drop, delay_s=args.delay_ms * 1e-3, jitter_s=args.jitter_ms * 1e-3,
                   duplicate=args.duplicate, reorder=args.reorder, reorder_s=args.reorder_ms * 1e-3,
                   baud=args.baud, **link_model_kwargs(args))
    clean = LinkFaults()
    return (f if args.direction in ("both", UP) else clean, f if args.direction in ("both", DOWN) else clean)


def run_cli(args) -> int:
    if args.pty or args.pty_fds:
        if args.listen or args.target:
            raise UsageError("--pty relays between two pseudo-terminals: drop --listen and --target")
        try:
            up, down = faults_from_args(args)
            masters = tuple(int(x) for x in args.pty_fds.split(",")) if args.pty_fds else None
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        if args.replug_at is not None and not args.replug_link:
            raise UsageError("--replug-at needs --replug-link PATH (the unplugged end's stable device name)")
        replug = ((args.replug_at, args.replug_down, args.replug_link, args.replug_end)
                  if args.replug_at is not None else None)
        rep = run_pty_relay(up, down, args.seed, args.report, args.duration, masters, replug)
        if args.json:
            print(json.dumps(rep, sort_keys=True))
        return 0
    if not (args.listen and args.target):
        raise UsageError("relay needs --listen HOST:PORT and --target HOST:PORT (or --pty)")
    try:
        listen, target = parse_hostport(args.listen), parse_hostport(args.target)
        up, down = faults_from_args(args)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    rep = run_relay(listen, target, up, down, args.seed, args.report, args.duration, args.allow_remote,
                    args.upstream_port)
    if args.json:
        print(json.dumps(rep, sort_keys=True))
    return 0
