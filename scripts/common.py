"""What every subcommand shares: exit codes, usage errors, argument types, JSON output.

Exit status: 0 success, 1 a flight diverged or a check failed, 2 bad usage or bad input
(:class:`UsageError`), 130 / 143 stopped by SIGINT / SIGTERM. With ``--json`` one JSON
object goes to stdout; human text always goes to stderr (:func:`emit`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys

from sitl.flight.link_model import TX_BUFFER_BYTES, Jitter

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
#: Keys every ``fly --json`` summary holds (the command-line contract).
CONTRACT_KEYS = ("max_abs_error_m", "max_abs_error_after_20s_m", "rms_error_m",
                 "max_abs_elevator_deg", "elevator_total_variation_deg",
                 "peak_abs_q_after_2s_deg_s", "diverged", "sim_seconds", "wall_seconds",
                 "real_time_factor")


class UsageError(Exception):
    """Bad usage or input: the message says what to fix (exit status 2)."""


def positive(kind):
    """argparse type: a finite number of ``kind`` (int or float) > 0."""
    def conv(s: str):
        try:
            v = kind(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{s!r} is not a number") from None
        if not (math.isfinite(v) and v > 0):
            raise argparse.ArgumentTypeError(f"{s!r} must be > 0")
        return v
    return conv


def scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", metavar="FILE", help="scenario TOML (default: the paper's Section 5)")
    p.add_argument("--rate", type=positive(float), metavar="HZ", help="control rate (default: scenario's, 1000)")
    p.add_argument("--duration", type=positive(float), metavar="S", help="override the scenario duration")


def controller_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--controller", default=None, metavar="LAW",
                   help="eso (default): proposed ESO backstepping; acfb: adaptive command-filtered "
                        "backstepping; pid: cascaded PID; package.module:Name: your own law "
                        "(docs/own-controller.md), e.g. examples.lqr:Law; default: the scenario's "
                        "[scenario] controller, else eso")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="set a controller parameter by its MAVLink name, as a ground station would "
                        "(repeatable), e.g. --param INS_F_LPF=100 --param BS_K3=8")


def telemetry_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rerun", default="off", choices=("off", "save", "spawn", "serve"),
                   help="live telemetry to rerun: save an .rrd (headless), spawn a viewer, or serve gRPC "
                        "(on every interface: needs --allow-remote)")
    p.add_argument("--rrd", metavar="FILE", help="where --rerun save writes (default: RUN_DIR/<side>.rrd)")
    p.add_argument("--recording-id", metavar="ID", help="rerun recording id shared by both processes")
    p.add_argument("--viewer", dest="rerun", action="store_const", const="spawn",
                   help="same as --rerun spawn: stream to a local rerun viewer")


def allow_remote_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--allow-remote", action="store_true",
                   help="allow sockets off loopback: udpin:0.0.0.0:PORT (every interface), a LAN address, "
                        "udpout to another host, --rerun serve (default: refuse, exit 2)")


def signing_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--signing-key-file", metavar="FILE",
                   help="MAVLink 2 signing on every ground-station link: FILE holds one line, the 32-byte key "
                        "as 64 hex digits or a passphrase (key = SHA-256 of it, as MAVProxy's 'signing key'); "
                        "or set $SAUCER_SITL_SIGNING_KEY. Unsigned or wrongly signed messages are dropped")


def cpu_arg(p: argparse.ArgumentParser) -> None:
    """``--cpu N``: the launcher's placement, taken once the process has compiled its kernels."""
    p.add_argument("--cpu", type=int, metavar="N",
                   help="pin the process to CPU N once its kernels are compiled (saucer-sitl fly's placement: "
                        "a first run's two compiles then use two CPUs, the lockstep flight one)")


def wait_arg(p: argparse.ArgumentParser, launcher: bool = False) -> None:
    """``--wait block|spin|auto``: how a lockstep process waits for the other side's datagram
    (sitl/link/wait.py; docs/performance.md). The launcher's default is ``auto`` (it measures
    both and flies the faster); a process started alone blocks unless told."""
    auto = ("auto (default): a short ping-pong of the real frames at start-up with each, the faster flies "
            "(said on stderr and as wait_policy in --json)" if launcher else
            "auto: spin for the first 1000 waits and keep spinning only if most found their datagram")
    p.add_argument("--wait", choices=("block", "spin", "auto"), default="auto" if launcher else "block",
                   help="lockstep: block" + ("" if launcher else " (default)") + " sleeps in the event loop "
                        "until the next datagram; spin polls the socket up to 200 µs first (pays with the other "
                        "process on another CPU"
                        + (": both are then placed on two CPUs when two may be used" if launcher else "")
                        + f"); {auto}. Real time always blocks")


def host_port(s: str) -> tuple[str, int]:
    host, sep, port = s.rpartition(":")
    try:
        n = int(port)
    except ValueError:
        n = -1
    if not sep or not host or not 0 < n < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {s!r}")
    return host, n


def hil_link_args(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--hil-peer", type=host_port, metavar="HOST:PORT",
                   help=f"take {what} from this address only (default: "
                        + ("the udpout target; udpin: the first heartbeat's sender" if what == "actuators"
                           else "the first simulator whose state is answered") + "); others: dropped, wrong_peer")
    p.add_argument("--hil-signing-key-file", metavar="FILE",
                   help="MAVLink 2 signing on the HIL link: FILE holds the key as --signing-key-file does; "
                        "unsigned, forged and replayed frames are dropped and counted")
    p.add_argument("--hil-key-fd", type=int, metavar="FD", help=argparse.SUPPRESS)   # the launcher's pipe


def hil_key(args) -> bytes | None:
    """The HIL link's key: ``--hil-signing-key-file`` or the launcher's pipe (``--hil-key-fd``)."""
    from sitl.link.signing import SigningKeyError, read_key_fd, read_key_file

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



#: ``fly``'s default loop delay is ``auto`` on a serial line this slow or slower, in real time
#: (at 115200 baud the round trip straddles one and two periods: docs/serial-and-hardware.md);
#: off on faster lines and UDP, where the measured horizon flies in band.
AUTO_LOOP_DELAY_MAX_BAUD = 115200


def loop_delay_arg(p: argparse.ArgumentParser, default: str | None = "off") -> None:
    """``--loop-delay-ms MS|auto|off``: a constant loop delay (sitl/loop_delay.py)."""
    p.add_argument("--loop-delay-ms", type=_loop_delay, default=default, metavar="MS|auto|off",
                   help="real time: every control flies exactly this long after the state it answers (rounded "
                        "to whole periods; the simulator queues it by its time_usec, the autopilot predicts over "
                        "it), so wire jitter no longer changes the loop's delay; auto: from the serial line's baud "
                        "rate and frame sizes; off: the newest control flies at the next tick"
                        + (f" (default: auto on a serial line at <= {AUTO_LOOP_DELAY_MAX_BAUD} baud in real time, "
                           "else off)" if default is None else " (default off; both ends must agree)"))


def _loop_delay(s: str):
    if s in ("auto", "off"):
        return s
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{s!r}: expected a delay in ms, auto or off") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"{s!r}: a loop delay is > 0 ms (off: none)")
    return v


def serial_baud(hil_spec: str) -> int | None:
    """The baud rate of a serial HIL connection string; None for UDP or TCP (or one that does not
    parse: the process refuses it itself, with its own message)."""
    from sitl.link import endpoints

    try:
        ep = endpoints.parse(hil_spec)
    except ValueError:       # the shell reports a bad string (exit 2)
        return None
    return ep.baud if ep.mode == "serial" else None


def loop_delay_us(value, sc, *, realtime: bool, baud: float | None, signed: bool,
                  usb_frame_ms: float = 0.0, speed: float = 1.0) -> int:
    """D [µs of simulation time], a whole number of periods, of ``--loop-delay-ms`` (None: ``fly``'s
    default); 0: none. ``baud``: the serial line's (None: UDP). UsageError in lockstep, for
    ``auto`` without a serial line, below one period or beyond the predictor's 400 ms."""
    from sitl.link.serial_link import auto_loop_delay_periods

    if value is None:
        value = "auto" if realtime and baud and baud <= AUTO_LOOP_DELAY_MAX_BAUD else "off"
    if value == "off":
        return 0
    if not realtime:
        raise UsageError("--loop-delay-ms is for real time: in lockstep each control flies its own period")
    t_us = sc.period_us
    if value == "auto":
        if not baud:
            raise UsageError("--loop-delay-ms auto derives the delay from a serial line's baud rate: "
                             "on UDP give it in ms")
        n = auto_loop_delay_periods(baud, t_us * 1e-6, signed, usb_frame_ms * 1e-3, speed)
    else:
        n = round(value * 1e3 / t_us)
        if n < 1:
            raise UsageError(f"--loop-delay-ms {value:g}: less than one period ({t_us * 1e-3:g} ms at "
                             f"{sc.rate_hz:g} Hz); a control cannot fly before the next tick")
    if n * t_us > 400_000:
        raise UsageError(f"--loop-delay-ms: {n * t_us * 1e-3:g} ms is beyond the predictor's 400 ms (LINK_DELAY_MS)")
    return n * t_us

def telemetry_factory(side: str, args):
    """taps_factory for a process, or None when telemetry is off."""
    if getattr(args, "rerun", "off") == "off":
        return None
    from telemetry import rerun_stream

    try:
        return rerun_stream.taps_factory(side, args)
    except ValueError as exc:        # e.g. --rerun spawn without a viewer executable
        raise UsageError(str(exc)) from None


def load_scenario(args):
    from sitl import scenario as scn

    sc = scn.load(args.scenario)
    if args.rate is not None:
        sc = sc.with_rate(args.rate)
    if getattr(args, "duration", None) is not None:
        sc = dataclasses.replace(sc, duration_s=float(args.duration))
    return sc


def controller_params(args, sc=None):
    """The controller's parameters: ``--controller`` (else the scenario's ``controller``, else
    eso; a loaded law is checked first, :func:`autopilot.law.load`), then each ``--param
    NAME=VALUE`` in order (bounds checked by the parameter table; a bad one, or a law that
    cannot fly, is a UsageError naming it)."""
    from autopilot.controller import ControllerParams
    from autopilot.law import LawError
    from sitl.parameters import ParameterError

    name = args.controller or (sc.controller if sc is not None and sc.controller else "eso")
    try:
        params = ControllerParams.for_controller(name)
    except (LawError, ParameterError) as exc:
        raise UsageError(str(exc)) from None
    for item in getattr(args, "param", None) or []:
        name, sep, text = item.partition("=")
        try:
            value = float(text)
        except ValueError:
            value = None
        if not sep or not name.strip() or value is None:
            raise UsageError(f"--param {item!r}: expected NAME=VALUE with a number, e.g. --param BS_K3=8")
        try:
            params = params.with_parameter(name.strip().upper(), value)
        except ParameterError as exc:
            raise UsageError(f"--param {item}: {exc}") from None
    return params


def emit(result: dict, as_json: bool, human: str) -> None:
    print(human, file=sys.stderr)
    if as_json:
        print(json.dumps(result, sort_keys=True, default=str))


def signing_key(args):
    """(key, source) of ``--signing-key-file`` or the environment, None without; bad ones: UsageError."""
    from sitl.link.signing import SigningKeyError, load_signing_key

    try:
        return load_signing_key(args.signing_key_file, os.environ)
    except SigningKeyError as exc:
        raise UsageError(str(exc)) from None


def add_link_model_arguments(p: argparse.ArgumentParser) -> None:
    """The jitter distribution and serial-line options but ``--baud`` (shared with
    ``saucer-sitl faults``, where the delay, jitter and baud rate are lists)."""
    p.add_argument("--jitter-dist", choices=[j.value for j in Jitter], default=Jitter.UNIFORM.value,
                   help="uniform on [0, J) (mean J/2) or exp: truncated exponential of scale J/4 "
                        "(mean 0.231 J)")
    p.add_argument("--jitter-order", choices=("any", "fifo"), default="any",
                   help="any: jitter may reorder datagrams (a UDP network); fifo: never (a serial line "
                        "always is)")
    p.add_argument("--usb-frame-ms", type=float, default=0.0,
                   help="deliver on USB frame boundaries of this period [ms] (USB CDC: 1); 0: none")
    p.add_argument("--tx-buffer", type=int, default=TX_BUFFER_BYTES,
                   help=f"serial transmit buffer [bytes] (default {TX_BUFFER_BYTES}); a frame that does "
                        "not fit is lost")


def link_model_kwargs(args) -> dict:
    """LinkFaults keywords of :func:`add_link_model_arguments` (baud apart: it may be a list)."""
    return {"jitter_dist": Jitter(args.jitter_dist), "in_order": args.jitter_order == "fifo",
            "usb_frame_s": args.usb_frame_ms * 1e-3, "tx_buffer_bytes": args.tx_buffer}
