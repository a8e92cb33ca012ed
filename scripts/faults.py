"""``saucer-sitl faults``: tracking error against link loss, delay, jitter and serial rate.

Default: for each (loss, delay, jitter, baud) the paper scenario flies as two processes in
real-time mode with the fault-injecting relay (:mod:`scripts.relay`) between them: the
simulator sends to the relay, the relay to the autopilot and back. ``--in-memory``: the same
two cores and the same fault model (:class:`scripts.relay.RelayCore`) on the simulation
clock, a discrete-event loop with exact delays and no machine load (the reference for the
real-time table). Faults apply to each direction (the round trip loses 1 − (1 − p)² and is
delayed 2d); delays are simulated time: at ``--speed`` s the relay holds datagrams d / s of
wall time (jitter and USB frames likewise, and its line runs at baud × s), and the table gives
the mean delay it added (measured in real time).

``--jitter-ms`` adds a random delay per datagram on [0, J) (``--jitter-dist``; it may reorder
datagrams unless ``--jitter-order fifo``); ``--baud`` puts a serial line in each direction
(bytes × 10 / baud per frame, frames queue FIFO, a full transmit buffer loses the frame;
``--usb-frame-ms 1`` delivers on USB frame boundaries): see :mod:`scripts.relay`.

Tracking error is h − h_d against the reference filter on the simulation clock
(:func:`ideal_reference`), since under loss the autopilot writes one row per state it
received, not one per step. The loop-health columns say how real the real-time run was:
held % (periods flown on a held actuator), control age p50 / p99 (how old the actuator
flown in each period was, measured by the simulator from the echoed time_usec), tick
lateness p99 and drift (slips of a busy machine are counted and show there).

Flights run one after another (the processes and the relay share the machine).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np
from numba import njit

from autopilot.core import command_at
from autopilot.reference import discretise, reference_step

LOSS_PCT = (0.0, 1.0, 5.0, 10.0, 20.0)
DELAY_MS = (0.0, 1.0, 2.0, 5.0, 10.0, 20.0)
JITTER_MS = (0.0,)
BAUD = (0.0,)


def _floats(s: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in s.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{s!r}: expected comma-separated numbers") from None
    if not vals or any(not (math.isfinite(v) and v >= 0) for v in vals):
        raise argparse.ArgumentTypeError(f"{s!r}: expected non-negative numbers")
    return vals


def add_arguments(p: argparse.ArgumentParser) -> None:
    from scripts.cli import _controller_args, _positive, _scenario_args
    from scripts.relay import add_link_model_arguments

    _scenario_args(p)
    _controller_args(p)
    p.add_argument("--loss", type=_floats, default=LOSS_PCT, metavar="PCT,...",
                   help="loss per direction [%%] (default 0,1,5,10,20)")
    p.add_argument("--delay-ms", type=_floats, default=DELAY_MS, metavar="MS,...",
                   help="added delay per direction, simulated time [ms] (default 0,1,2,5,10,20)")
    p.add_argument("--jitter-ms", type=_floats, default=JITTER_MS, metavar="MS,...",
                   help="extra random delay per datagram on [0, J), simulated time [ms] (default 0)")
    p.add_argument("--baud", type=_floats, default=BAUD, metavar="B,...",
                   help="serial line rate per direction [bit/s], 0: none (default 0)")
    add_link_model_arguments(p)
    p.add_argument("--speed", type=_positive(float), default=4.0, help="real-time speed factor (default 4)")
    p.add_argument("--seed", type=int, default=1, help="relay seed (same loss pattern in every case)")
    p.add_argument("--timeout", type=_positive(float), default=20.0, help="simulator stall timeout [s]")
    p.add_argument("--in-memory", action="store_true",
                   help="fly the same cores and fault model in memory on the simulation clock (exact delays, "
                        "no machine load) instead of real time over UDP")
    p.add_argument("--out", metavar="DIR", help="parent of the per-case run directories (default: temporary)")
    p.add_argument("--json", action="store_true")


@njit(cache=True)
def _reference_run(z: np.ndarray, cmds: np.ndarray, h_start: float, h0: float, period_us: int,
                   steps: int) -> np.ndarray:
    out = np.empty(steps)
    s = np.array([h_start, 0.0])
    cmd_prev = h0
    for k in range(steps):
        if k:
            s = reference_step(z, s, cmd_prev)
        out[k] = s[0]
        cmd_prev = command_at(cmds, k * period_us * 1e-6, h0)
    return out


def ideal_reference(sc, params) -> np.ndarray:
    """h_d [m] at every step on the simulation clock: the autopilot's reference filter started
    at rest at the wire altitude of t = 0 and stepped once per period with the scheduled
    command. Tracking error against it does not depend on which states reached the autopilot
    (its own h_d rows are one per state it received, not one per step)."""
    return _reference_run(discretise(params.reference, sc.period_us * 1e-6), sc.command_array(),
                          round(sc.h0_m * 1000.0) * 1e-3, sc.h0_m, sc.period_us, sc.steps)


def tracking(sc, params, sim_hist: np.ndarray) -> dict:
    """Tracking metrics of a flown history against :func:`ideal_reference`."""
    from telemetry import history as hc

    n = len(sim_hist)
    e = sim_hist[:, hc.C_H] - ideal_reference(sc, params)[:n]
    t = sim_hist[:, hc.C_T]
    late = e[t > 20.0]
    return {"max_abs_error_m": float(np.max(np.abs(e))) if n else math.nan,
            "max_abs_error_after_20s_m": float(np.max(np.abs(late))) if late.size else math.nan,
            "rms_error_m": float(np.sqrt(np.mean(e * e))) if n else math.nan,
            "max_abs_elevator_deg": float(np.degrees(np.max(np.abs(sim_hist[:, hc.C_D1])))) if n else math.nan,
            "sim_seconds": n * sc.period_us * 1e-6}


def fly_link(sc, params, up, down=None, seed: int = 1, stale_timeout_s: float = 0.5, **core_options) -> dict:
    """Fly the real-time protocol in memory through :class:`scripts.relay.RelayCore`.

    Both cores run as in the processes (simulator in real-time mode, autopilot without the
    lockstep flag, its stale-stream timer driven), on the simulation clock with exact
    delays: a discrete-event loop, deterministic for a seed, no sockets and no machine load.
    A datagram due exactly at a tick is delivered before it. As the shell, the simulator
    re-sends its state every 50 ms until the first actuator arrives, then re-sends the
    then-current state and starts its clock at that instant; TIMESYNC answers go back at once,
    stamped with the continuous simulation clock. ``core_options`` go to
    :class:`autopilot.core.AutopilotCore` (e.g. ``engage_hold_s``).
    """
    import heapq

    from autopilot.core import AutopilotCore
    from scripts.relay import DOWN, UP, RelayCore
    from sitl.simulator import DIVERGE_ERROR_M, SimulatorCore

    sim = SimulatorCore(sc, lockstep=False)
    ap = AutopilotCore(params, sc, lockstep=False, stale_timeout_s=stale_timeout_s, **core_options)
    relay = RelayCore(up, down, seed)
    period = sc.period_us * 1e-6
    heap: list = []
    seq = 0
    clock: list[float] = []           # [t0, k0 T] once the simulator's clock runs

    def post(direction, data, now):
        nonlocal seq
        for t in relay.plan(direction, now, len(data)):
            heapq.heappush(heap, (t, seq, direction, data))
            seq += 1

    def deliver_until(t_end, until_fresh=False):
        """Deliver what is due by ``t_end``; with ``until_fresh`` stop at the datagram that
        brings the first actuator and return its time."""
        while heap and heap[0][0] <= t_end + 1e-9:
            t, _, direction, data = heapq.heappop(heap)
            if direction == UP:
                reply = ap.receive(data, t)
                if reply is not None:
                    post(DOWN, reply, t)
                for request in ap.datagrams_to_send():   # TIMESYNC: the autopilot measures the link
                    post(DOWN, request, t)
            else:
                now_ns = round((clock[1] + t - clock[0]) * 1e9) if clock else None
                if not sim.receive(data, now_ns):
                    for answer in sim.datagrams_to_send():
                        post(UP, answer, t)
                if until_fresh and sim.fresh:
                    return t
        return None

    t = 0.0
    while True:                           # as the shell: the clock starts with the first actuator
        post(UP, sim.state_frame(), t)
        t_first = deliver_until(t + 0.05, until_fresh=True)
        if t_first is not None:
            break
        t += 0.05
        if t > 60.0:
            raise RuntimeError("in-memory link: no actuator for the first state in 60 s")
    post(UP, sim.state_frame(), t_first)  # re-based: the then-current state, the clock from now
    t0, k0 = t_first, sim.k
    clock[:] = [t0, k0 * period]
    while not sim.done:
        t_tick = t0 + (sim.k - k0 + 1) * period
        deliver_until(t_tick)
        trim = ap.handle_timer(t_tick)
        if trim is not None:
            post(DOWN, trim, t_tick)
        sim.advance_holding()
        if not sim.done:
            post(UP, sim.state_frame(), t_tick)
    hist = sim.flown()
    trk = tracking(sc, params, hist)
    lost = trk["max_abs_error_m"] > DIVERGE_ERROR_M     # the processes' bound (sitl.simulator)
    return dict(trk, diverged=bool(sim.diverged or sim.k < sc.steps or lost),
                sim_report={"steps": sim.k, "held_periods": sim.held, "late_replies": sim.late,
                            "duplicate_replies": sim.duplicates, "startup_wait_seconds": t0,
                            "timesync_answered": sim.timesync_answered,
                            "rejected": {k.value: v for k, v in sim.rejected.counts.items()}}
                | sim.control_age_report(),
                autopilot_failsafe=ap.failsafe_report(), autopilot_link=ap.link_report(),
                relay_report=relay.report())


def case_row(loss_pct: float, delay_ms: float, speed: float, summary: dict | None, status: int,
             error: str | None = None, jitter_ms: float = 0.0, baud: float = 0.0) -> dict:
    """One table row from a flight summary (``None`` when the flight produced nothing)."""
    row = {"loss_pct": loss_pct, "delay_ms": delay_ms, "jitter_ms": jitter_ms, "baud": baud, "status": status}
    if summary is None:
        return dict(row, diverged=True, error=error)
    rep = summary.get("sim_report", {})
    relay = summary.get("relay_report", {})
    counts = relay.get("counts", {})
    meas = relay.get("measured_delay_ms", {})
    age = rep.get("control_age_ms") or {}
    steps = max(int(rep.get("steps", 0)), 1)
    row.update({k: summary.get(k) for k in ("max_abs_error_m", "max_abs_error_after_20s_m", "rms_error_m",
                                           "max_abs_elevator_deg", "diverged", "sim_seconds")})
    row.update({
        "held_pct": 100.0 * rep.get("held_periods", 0) / steps,
        "late_replies": rep.get("late_replies"),
        "control_age_p50_ms": age.get("p50"),
        "control_age_p99_ms": age.get("p99"),
        "lateness_p99_ms": rep.get("lateness_ms", {}).get("p99"),
        "drift_ms": rep.get("drift_ms"),
        "slips": rep.get("slips"),
        "measured_delay_ms": {d: v.get("mean", float("nan")) * speed for d, v in meas.items()},
        "relay_dropped": {d: c.get("dropped", 0) for d, c in counts.items()},
        "relay_overflowed": {d: c.get("overflowed", 0) for d, c in counts.items()},
        "relay_received": {d: c.get("received", 0) for d, c in counts.items()},
    })
    return row


def run_table(sc, params, loss_pct, delay_ms, speed: float, seed: int, out_dir: str | None,
              timeout_s: float, scenario_file: str | None = None, log=print,
              in_memory: bool = False, jitter_ms=JITTER_MS, baud=BAUD, link: dict | None = None) -> list[dict]:
    """Fly every (jitter, baud, loss, delay) case, one after another; one row each.

    ``link``: further :class:`scripts.relay.LinkFaults` keywords for every case (jitter
    distribution and order, USB frame period, transmit buffer)."""
    from scripts.relay import LinkFaults

    link = dict(link or {})
    parent = None if in_memory else Path(out_dir) if out_dir else Path(tempfile.mkdtemp(prefix="saucer-faults-"))
    rows = []
    for j in jitter_ms:
        for b in baud:
            for loss in loss_pct:
                for d in delay_ms:
                    faults = LinkFaults(drop=loss / 100.0, delay_s=d * 1e-3, jitter_s=j * 1e-3, baud=b, **link)
                    if in_memory:
                        summary = fly_link(sc, params, faults, faults, seed)
                        row = case_row(loss, d, 1.0, summary, 1 if summary["diverged"] else 0, jitter_ms=j, baud=b)
                        # exact on the simulation clock: what the relay model added
                        row["measured_delay_ms"] = {k: v["mean"] for k, v in
                                                    summary["relay_report"]["added_delay_ms"].items()}
                    else:
                        row = _real_time_case(sc, params, scenario_file, parent, faults, loss, d, j, b, speed,
                                              seed, timeout_s)
                    rows.append(row)
                    log(format_row(row))
    return rows


def _relay_options(f, speed: float, seed: int) -> dict:
    """``saucer-sitl relay`` options for LinkFaults ``f`` in simulated time, at ``speed``
    (durations / speed, line rate × speed); defaults left out."""
    from scripts.relay import TX_BUFFER_BYTES

    opts = {"drop": f.drop, "delay_ms": f.delay_s * 1e3 / speed, "seed": seed}
    if f.jitter_s:
        opts.update(jitter_ms=f.jitter_s * 1e3 / speed, jitter_dist=f.jitter_dist.value)
    if f.in_order:
        opts["jitter_order"] = "fifo"
    if f.baud:
        opts["baud"] = f.baud * speed
    if f.usb_frame_s:
        opts["usb_frame_ms"] = f.usb_frame_s * 1e3 / speed
    if f.tx_buffer_bytes != TX_BUFFER_BYTES:
        opts["tx_buffer"] = f.tx_buffer_bytes
    return opts


def _real_time_case(sc, params, scenario_file, parent: Path, faults, loss: float, d: float, j: float, b: float,
                    speed: float, seed: int, timeout_s: float) -> dict:
    """One case flown as two real-time processes through the relay."""
    from scripts import launcher
    from telemetry import rundir

    run = parent / (f"loss{loss:g}_delay{d:g}ms" + (f"_jitter{j:g}ms" if j else "") + (f"_baud{b:g}" if b else ""))
    try:
        summary, _, status = launcher.fly_two_process(
            sc, params, scenario_file, str(run), realtime=True, speed=speed, timeout_s=timeout_s,
            relay=_relay_options(faults, speed, seed))
        summary.update(tracking(sc, params, rundir.read_sim(run)[1]))
        row = case_row(loss, d, speed, summary, status, jitter_ms=j, baud=b)
        if status == 130:                    # Ctrl-C in the launcher: stop the table
            raise KeyboardInterrupt
    except launcher.LaunchFailed as exc:
        row = case_row(loss, d, speed, None, 1, str(exc), jitter_ms=j, baud=b)
    row["run_dir"] = str(run)
    return row


HEADER = (f"{'loss %':>6} {'delay ms':>8} {'jit. ms':>7} {'baud':>8} {'meas. ms':>8} {'max|e| m':>9} "
          f"{'>20s m':>8} {'rms m':>8} {'held %':>6} {'age p50/p99 ms':>14} {'p99 late ms':>11} {'drift ms':>8} "
          f"{'flown s':>7} {'diverged':>8}")


def format_row(r: dict) -> str:
    def f(v, spec):
        return format(v, spec) if isinstance(v, (int, float)) else f"{'-':>{spec.split('.')[0]}}"

    meas = r.get("measured_delay_ms") or {}
    mean = sum(meas.values()) / len(meas) if meas else float("nan")
    age = f"{f(r.get('control_age_p50_ms'), '6.1f')}/{f(r.get('control_age_p99_ms'), '<7.1f')}"
    return (f"{r['loss_pct']:>6g} {r['delay_ms']:>8g} {r.get('jitter_ms', 0.0):>7g} {r.get('baud', 0.0):>8g} "
            f"{f(mean, '8.2f')} {f(r.get('max_abs_error_m'), '9.4f')} "
            f"{f(r.get('max_abs_error_after_20s_m'), '8.4f')} {f(r.get('rms_error_m'), '8.4f')} "
            f"{f(r.get('held_pct'), '6.2f')} {age:>14} {f(r.get('lateness_p99_ms'), '11.3f')} "
            f"{f(r.get('drift_ms'), '8.2f')} {f(r.get('sim_seconds'), '7.1f')} {str(bool(r.get('diverged'))):>8}")


def pivot(rows: list[dict], key: str = "max_abs_error_after_20s_m") -> str:
    """``key`` as a loss × delay grid, one per (jitter, baud) pair flown."""
    grids = []
    for j, b in sorted({(r.get("jitter_ms", 0.0), r.get("baud", 0.0)) for r in rows}):
        sub = [r for r in rows if (r.get("jitter_ms", 0.0), r.get("baud", 0.0)) == (j, b)]
        losses = sorted({r["loss_pct"] for r in sub})
        delays = sorted({r["delay_ms"] for r in sub})
        cell = {(r["loss_pct"], r["delay_ms"]): r for r in sub}
        link = "".join([f", jitter {j:g} ms" if j else "", f", {b:g} baud" if b else ""])
        lines = [f"{key} (rows: loss % per direction; columns: delay ms per direction{link})",
                 f"{'':>8}" + "".join(f"{d:>10g}" for d in delays)]
        for loss in losses:
            vals = []
            for d in delays:
                r = cell.get((loss, d))
                v = None if r is None else r.get(key)
                vals.append("diverged" if r is not None and r.get("diverged") else
                            (f"{v:.4f}" if isinstance(v, float) else "-"))
            lines.append(f"{loss:>8g}" + "".join(f"{v:>10}" for v in vals))
        grids.append("\n".join(lines))
    return "\n\n".join(grids)


def run_cli(args) -> int:
    from scripts.cli import EXIT_FAILED, EXIT_OK, UsageError, controller_params, load_scenario
    from scripts.relay import LinkFaults, link_model_kwargs

    sc = load_scenario(args)
    params = controller_params(args)
    link = link_model_kwargs(args)
    try:                                  # every combination the table will fly is a valid link
        for j in args.jitter_ms:
            for b in args.baud:
                LinkFaults(jitter_s=j * 1e-3, baud=b, **link)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    how = "in memory on the simulation clock" if args.in_memory else f"real time x{args.speed:g} over UDP"
    model = (f"jitter {args.jitter_dist} on [0, J), order {args.jitter_order}"
             + (f", USB frames {args.usb_frame_ms:g} ms" if args.usb_frame_ms else "")
             + (f", transmit buffer {args.tx_buffer} B" if any(args.baud) else ""))
    print(f"saucer-sitl faults: {sc.name}, controller {params.kind.name.lower()}, {sc.duration_s:g} s at "
          f"{sc.rate_hz:g} Hz, {how}, relay seed {args.seed}; loss, delay, jitter and serial line per direction "
          f"({model}); tracking error against the reference on the simulation clock", file=sys.stderr, flush=True)
    print(HEADER, file=sys.stderr, flush=True)
    rows = run_table(sc, params, args.loss, args.delay_ms, args.speed, args.seed, args.out, args.timeout,
                     args.scenario, log=lambda line: print(line, file=sys.stderr, flush=True),
                     in_memory=args.in_memory, jitter_ms=args.jitter_ms, baud=args.baud, link=link)
    print("\n" + pivot(rows) + "\n\n" + pivot(rows, "max_abs_error_m"), file=sys.stderr, flush=True)
    if args.json:
        print(json.dumps({"scenario": sc.name, "controller": params.kind.name.lower(), "in_memory": args.in_memory,
                          "speed": None if args.in_memory else args.speed,
                          "link": link,
                          "seed": args.seed, "duration_s": sc.duration_s, "rows": rows}, sort_keys=True, default=str))
    clean = [r for r in rows if r["loss_pct"] == 0 and r["delay_ms"] == 0 and not r["jitter_ms"] and not r["baud"]]
    return EXIT_FAILED if any(r.get("diverged") for r in clean) else EXIT_OK
