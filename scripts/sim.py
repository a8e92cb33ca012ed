"""``saucer-sitl sim``: the plant-simulator process on its own (:func:`sitl.process.run_simulator`)."""

from __future__ import annotations

import argparse

from scripts.common import (
    UsageError,
    allow_remote_arg,
    cpu_arg,
    hil_key,
    hil_link_args,
    load_scenario,
    loop_delay_arg,
    loop_delay_us,
    positive,
    scenario_args,
    serial_baud,
    telemetry_args,
    telemetry_factory,
    wait_arg,
)

DEFAULT_HIL = "udpout:127.0.0.1:14560"


def add_arguments(p: argparse.ArgumentParser) -> None:
    scenario_args(p)
    p.add_argument("--hil", default=DEFAULT_HIL,
                   help=f"HIL link (pymavlink connection string; default {DEFAULT_HIL}; with --px4-sitl "
                        f"tcpin:127.0.0.1:4560+instance)")
    p.add_argument("--real-time", action="store_true")
    p.add_argument("--protocol", choices=("state", "sensors"), default="state",
                   help="state: HIL_STATE each step; sensors: HIL_SENSOR each step and HIL_GPS (sitl/sensors.py)")
    p.add_argument("--gps-rate", type=positive(float), metavar="HZ",
                   help="sensors: HIL_GPS rate (default: the scenario's [sensors.gps] rate_hz, 10 Hz)")
    p.add_argument("--speed", type=positive(float), default=1.0)
    p.add_argument("--timeout", type=positive(float), default=10.0, help="give up after this long without a reply [s]")
    p.add_argument("--startup-timeout", type=positive(float), default=120.0,
                   help="how long to wait for the first reply (the autopilot may still be compiling) [s]")
    p.add_argument("--peer-timeout", type=positive(float), default=10.0, metavar="S",
                   help="real time: fly on held controls this long without a reply (an autopilot restarting, "
                        "a serial device replugged), then end the flight with status 1 [s; default 10, as "
                        "PX4's COM_DL_LOSS_T]")
    p.add_argument("--max-catchup", type=positive(float), default=0.02, metavar="S",
                   help="real time: fly ticks missed in a stall up to this long back to back to keep "
                        "sim time on the wall clock; a longer stall re-bases the clock (a counted slip) [s]")
    p.add_argument("--sysid", type=int, default=1)
    p.add_argument("--autopilot-sysid", type=int, default=1)
    p.add_argument("--out", metavar="DIR")
    p.add_argument("--no-tlog", action="store_true", help="with --out: no hil.tlog of the HIL link (12 MB per "
                   "simulated minute at 1 kHz; docs/long-flights.md)")
    p.add_argument("--hil-local-port", type=int, default=0, metavar="PORT",
                   help="udpout: send from this local port (default: an ephemeral one), so that the "
                        "autopilot can be told to accept this simulator only (--hil-peer)")
    hil_link_args(p, "actuators")
    loop_delay_arg(p)
    wait_arg(p)
    cpu_arg(p)
    p.add_argument("--fifo", type=int, metavar="PRIO",
                   help="real time only: run SCHED_FIFO at PRIO (1-99) once warmed up when permitted, its ticks "
                        "woken by a timerfd (saucer-sitl fly --sched sets it; docs/real-time.md)")
    allow_remote_arg(p)
    telemetry_args(p)
    board_args(p)
    px4_sitl_args(p)


def px4_sitl_args(p: argparse.ArgumentParser) -> None:
    """``sim --px4-sitl``: be the simulator a PX4 SITL build flies (sitl/px4/sim_process.py)."""
    g = p.add_argument_group("PX4 SITL (--px4-sitl)")
    g.add_argument("--px4-sitl", action="store_true",
                   help="be PX4 SITL's simulator: listen on --hil tcpin:HOST:PORT (default 127.0.0.1:4560 + "
                        "--px4-instance) for PX4's simulator_mavlink, HIL_SENSOR each step (--sensor-rate, 250 Hz), "
                        "HIL_GPS 10 Hz, lockstep on time_usec (--real-time: the wall clock paces the sensors); "
                        "the plant is held in level flight until PX4 first answers armed, then the scenario starts")
    g.add_argument("--px4-instance", type=int, default=0, metavar="N",
                   help="--px4-sitl: PX4's instance (px4 -i N), which connects to port 4560 + N (default 0)")
    g.add_argument("--px4-dir", metavar="DIR",
                   help="--px4-sitl: the PX4 package (its etc/ holds the airframe the channel map is read from; "
                        "default $SAUCER_PX4_DIR, else ../shared/px4-sitl-v1.14.0 beside the repository)")
    g.add_argument("--px4-autostart", type=int, default=1030, metavar="ID",
                   help="--px4-sitl: the airframe PX4 runs (PX4_SYS_AUTOSTART; default 1030, Plane SITL)")
    g.add_argument("--px4-param", action="append", default=[], metavar="NAME=VALUE",
                   help="--px4-sitl: a PX4 parameter PX4 is given beyond the airframe's defaults (repeatable; "
                        "PWM_MAIN_FUNCn, PWM_MAIN_REV, CA_SV_CS* change the channel map)")
    g.add_argument("--stall", type=positive(float), default=1.0, metavar="S",
                   help="--px4-sitl lockstep: a step goes on without its reply after this long (Gazebo: 1 s)")
    g.add_argument("--px4-gcs", type=int, default=None, metavar="PORT",
                   help="--px4-sitl: also be PX4's ground station on UDP 127.0.0.1:PORT (where PX4's GCS link "
                        "sends): heartbeats, Position mode, arming and the scenario's altitude commands, in turns "
                        "on the lockstep clock so reruns are bit-identical (what fly --autopilot px4 does)")
    g.add_argument("--linger", type=positive(float), default=30.0, metavar="S",
                   help="--px4-sitl: after the flight keep the link open this long for PX4 to close it first")


def board_args(p: argparse.ArgumentParser) -> None:
    """``sim --board``: drive a real flight controller in HITL (sitl/board.py)."""
    p.add_argument("--board", choices=("px4",), default=None,
                   help="drive a flight controller on --hil DEVICE,BAUD as jMAVSim/Gazebo do a PX4 board in "
                        "HITL: heartbeats, sensors, its HIL_ACTUATOR_CONTROLS applied (real time)")
    p.add_argument("--gcs-forward", metavar="ENDPOINT",
                   help="--board: the board's other traffic to this ground station and back (udpout:HOST:PORT)")
    p.add_argument("--channel-map", metavar="NAME=CH,...",
                   help="--board: controls[] index of each effector (default PX4's fixed-wing AERT order: "
                        "ch_taileron=0,ch_elevator=1,ch_rudder=2,ch_throttle=3)")
    p.add_argument("--sensor-rate", type=positive(float), default=250.0, metavar="HZ",
                   help="--board: HIL_SENSOR rate, the plant's step rate [Hz]")


def board_options(args) -> dict:
    """``sim --board``: the HITL board link's options (sitl/board.py), checked here."""
    if args.board is None:
        if args.gcs_forward or args.channel_map:
            raise UsageError("--gcs-forward and --channel-map are for a HITL board (--board px4)")
        return {}
    from sitl.board import parse_channel_map

    if args.protocol != "sensors":
        raise UsageError("a HITL board reads raw sensors: --board needs --protocol sensors")
    if args.speed != 1.0:
        raise UsageError("a HITL board runs on its own clock: --board flies at --speed 1 only")
    if args.rate is not None and args.rate != args.sensor_rate:
        raise UsageError("--board: the plant steps at the sensor rate (one HIL_SENSOR a step): "
                         "set --sensor-rate, not --rate")
    return {"board": args.board, "gcs_forward": args.gcs_forward,
            "channel_map": parse_channel_map(args.channel_map or ""),
            "sensor_rate_hz": args.sensor_rate, "gps_rate_hz": args.gps_rate}


def px4_params(items: list[str]) -> dict[str, float]:
    """``--px4-param NAME=VALUE`` items → {NAME: value} (UsageError naming a bad one)."""
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            if not sep or not name.strip():
                raise ValueError
            out[name.strip()] = float(value)
        except ValueError:
            raise UsageError(f"--px4-param {item!r}: expected NAME=NUMBER") from None
    return out


def run_px4_cli(args, sc) -> int:
    """``sim --px4-sitl``: the channel map from the PX4 package's airframe, then the shell."""
    from sitl.px4.airframe import AirframeError, px4_channel_map
    from sitl.px4.paths import px4_dir
    from sitl.px4.sim_process import run_px4_sim

    if args.board is not None:
        raise UsageError("--px4-sitl and --board are two different flight controllers: choose one")
    if args.rate is not None and args.rate != args.sensor_rate:
        raise UsageError("--px4-sitl: the plant steps at the sensor rate (one HIL_SENSOR a step): "
                         "set --sensor-rate, not --rate")
    if not 0 <= args.px4_instance <= 65535 - 4560:
        raise UsageError(f"--px4-instance {args.px4_instance}: out of range")
    if args.px4_gcs is not None and not 1 <= args.px4_gcs <= 65535:
        raise UsageError(f"--px4-gcs {args.px4_gcs}: not a UDP port (1-65535)")
    hil_spec = f"tcpin:127.0.0.1:{4560 + args.px4_instance}" if args.hil == DEFAULT_HIL else args.hil
    d = px4_dir(args.px4_dir)
    try:
        cmap = px4_channel_map(d, args.px4_autostart, px4_params(args.px4_param))
    except (AirframeError, OSError) as exc:
        raise UsageError(f"--px4-sitl: PX4 channel map from {d}: {exc}") from None
    return run_px4_sim(sc, hil_spec, cmap, realtime=args.real_time, speed=args.speed,
                       sensor_rate_hz=args.sensor_rate, gps_rate_hz=args.gps_rate, timeout_s=args.timeout,
                       startup_timeout_s=args.startup_timeout, stall_s=args.stall, linger_s=args.linger,
                       out_dir=args.out, allow_remote=args.allow_remote, sysid=args.sysid,
                       gcs_port=args.px4_gcs, px4_instance=args.px4_instance)


def run_cli(args) -> int:
    from sitl.process import run_simulator

    sc = load_scenario(args)
    if args.fifo is not None and not args.real_time:
        raise UsageError("--fifo is for real time (--real-time) only: a lockstep process may spin on its socket "
                         "(--wait), and at SCHED_FIFO it would own its CPU")
    if args.loop_delay_ms != "off" and (args.px4_sitl or args.board):
        raise UsageError("--loop-delay-ms is for our autopilot's HIL_STATE link: a flight controller's "
                         "controls carry its own clock")
    if args.px4_sitl:
        return run_px4_cli(args, sc)
    if (board := board_options(args)):     # a HITL flight controller: its own shell (sitl/board_process.py)
        from sitl.board_process import run_board

        return run_board(sc, args.hil, timeout_s=args.timeout, startup_timeout_s=args.startup_timeout,
                         out_dir=args.out, sysid=args.sysid, allow_remote=args.allow_remote, **board)
    key = hil_key(args)
    delay_us = loop_delay_us(args.loop_delay_ms, sc, realtime=args.real_time, baud=serial_baud(args.hil),
                             signed=key is not None, speed=args.speed)
    return run_simulator(sc, args.hil, realtime=args.real_time, speed=args.speed, loop_delay_us=delay_us,
                         timeout_s=args.timeout, startup_timeout_s=args.startup_timeout,
                         max_catchup_s=args.max_catchup,
                         out_dir=args.out, sysid=args.sysid,
                         autopilot_sysid=args.autopilot_sysid, taps_factory=telemetry_factory("sim", args),
                         allow_remote=args.allow_remote, hil_peer=args.hil_peer, hil_key=key,
                         local_port=args.hil_local_port, protocol=args.protocol, gps_rate_hz=args.gps_rate,
                         tlog=not args.no_tlog, peer_timeout_s=args.peer_timeout, wait=args.wait, cpu=args.cpu,
                         fifo=args.fifo)
