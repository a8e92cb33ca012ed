"""``saucer-sitl faults``: the table of tracking error against link loss, delay, jitter and
serial rate (:mod:`sitl.flight.faults`)."""

from __future__ import annotations

import argparse
import json
import math
import sys

from scripts.common import (
    EXIT_FAILED,
    EXIT_OK,
    UsageError,
    add_link_model_arguments,
    controller_args,
    controller_params,
    link_model_kwargs,
    load_scenario,
    loop_delay_arg,
    loop_delay_us,
    positive,
    scenario_args,
)
from sitl.flight.faults import BAUD, DELAY_MS, JITTER_MS, LOSS_PCT


def _floats(s: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in s.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{s!r}: expected comma-separated numbers") from None
    if not vals or any(not (math.isfinite(v) and v >= 0) for v in vals):
        raise argparse.ArgumentTypeError(f"{s!r}: expected non-negative numbers")
    return vals


def add_arguments(p: argparse.ArgumentParser) -> None:
    scenario_args(p)
    controller_args(p)
    p.add_argument("--loss", type=_floats, default=LOSS_PCT, metavar="PCT,...",
                   help="loss per direction [%%] (default 0,1,5,10,20)")
    p.add_argument("--delay-ms", type=_floats, default=DELAY_MS, metavar="MS,...",
                   help="added delay per direction, simulated time [ms] (default 0,1,2,5,10,20)")
    p.add_argument("--jitter-ms", type=_floats, default=JITTER_MS, metavar="MS,...",
                   help="extra random delay per datagram on [0, J), simulated time [ms] (default 0)")
    p.add_argument("--baud", type=_floats, default=BAUD, metavar="B,...",
                   help="serial line rate per direction [bit/s], 0: none (default 0)")
    add_link_model_arguments(p)
    p.add_argument("--speed", type=positive(float), default=4.0, help="real-time speed factor (default 4)")
    loop_delay_arg(p)
    p.add_argument("--seed", type=int, default=1, help="relay seed (same loss pattern in every case)")
    p.add_argument("--timeout", type=positive(float), default=20.0, help="simulator stall timeout [s]")
    p.add_argument("--in-memory", action="store_true",
                   help="fly the same cores and fault model in memory on the simulation clock (exact delays, "
                        "no machine load) instead of real time over UDP")
    p.add_argument("--out", metavar="DIR", help="parent of the per-case run directories (default: temporary)")
    p.add_argument("--json", action="store_true")


def run_cli(args) -> int:
    from sitl.flight.faults import HEADER, pivot, run_table
    from sitl.flight.link_model import LinkFaults

    sc = load_scenario(args)
    params = controller_params(args, sc)
    link = link_model_kwargs(args)
    try:                                  # every combination the table will fly is a valid link
        for j in args.jitter_ms:
            for b in args.baud:
                LinkFaults(jitter_s=j * 1e-3, baud=b, **link)
    except ValueError as exc:
        raise UsageError(str(exc)) from None

    def loop_delay(baud: float) -> int:   # in memory the cores' frames are unsigned, the processes' signed
        return loop_delay_us(args.loop_delay_ms, sc, realtime=True, baud=baud or None, signed=not args.in_memory,
                             usb_frame_ms=args.usb_frame_ms, speed=1.0 if args.in_memory else args.speed)

    for b in args.baud:                   # refused before any flight (auto without a serial line)
        loop_delay(b)
    how = "in memory on the simulation clock" if args.in_memory else f"real time x{args.speed:g} over UDP"
    model = (f"jitter {args.jitter_dist} on [0, J), order {args.jitter_order}"
             + (f", USB frames {args.usb_frame_ms:g} ms" if args.usb_frame_ms else "")
             + (f", transmit buffer {args.tx_buffer} B" if any(args.baud) else "")
             + (f", loop delay {args.loop_delay_ms}" + (" ms" if args.loop_delay_ms != "auto" else "")
                if args.loop_delay_ms != "off" else ""))
    print(f"saucer-sitl faults: {sc.name}, controller {params.controller}, {sc.duration_s:g} s at "
          f"{sc.rate_hz:g} Hz, {how}, relay seed {args.seed}; loss, delay, jitter and serial line per direction "
          f"({model}); tracking error against the reference on the simulation clock", file=sys.stderr, flush=True)
    print(HEADER, file=sys.stderr, flush=True)
    rows = run_table(sc, params, args.loss, args.delay_ms, args.speed, args.seed, args.out, args.timeout,
                     args.scenario, log=lambda line: print(line, file=sys.stderr, flush=True),
                     in_memory=args.in_memory, jitter_ms=args.jitter_ms, baud=args.baud, link=link,
                     loop_delay=loop_delay)
    print("\n" + pivot(rows) + "\n\n" + pivot(rows, "max_abs_error_m"), file=sys.stderr, flush=True)
    if args.json:
        print(json.dumps({"scenario": sc.name, "controller": params.controller, "in_memory": args.in_memory,
                          "speed": None if args.in_memory else args.speed,
                          "link": link,
                          "seed": args.seed, "duration_s": sc.duration_s, "rows": rows}, sort_keys=True, default=str))
    clean = [r for r in rows if r["loss_pct"] == 0 and r["delay_ms"] == 0 and not r["jitter_ms"] and not r["baud"]]
    return EXIT_FAILED if any(r.get("diverged") or r.get("completed") is False for r in clean) else EXIT_OK
