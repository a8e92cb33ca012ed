"""The fault table: tracking error against link loss, delay, jitter and serial rate.

Default: for each (loss, delay, jitter, baud) the paper scenario flies as two processes in
real-time mode with the fault-injecting relay (:mod:`sitl.flight.relay`) between them: the
simulator sends to the relay, the relay to the autopilot and back. ``--in-memory``: the same
two cores and the same fault model (:class:`sitl.flight.link_model.RelayCore`) on the simulation
clock, a discrete-event loop with exact delays and no machine load (the reference for the
real-time table). Faults apply to each direction (the round trip loses 1 − (1 − p)² and is
delayed 2d); delays are simulated time: at ``--speed`` s the relay holds datagrams d / s of
wall time (jitter and USB frames likewise, and its line runs at baud × s), and the table gives
the mean delay it added (measured in real time).

``--jitter-ms`` adds a random delay per datagram on [0, J) (``--jitter-dist``; it may reorder
datagrams unless ``--jitter-order fifo``); ``--baud`` puts a serial line in each direction
(bytes × 10 / baud per frame, frames queue FIFO, a full transmit buffer loses the frame;
``--usb-frame-ms 1`` delivers on USB frame boundaries): see :mod:`sitl.flight.link_model`.

Tracking error is h − h_d against the reference filter on the simulation clock
(:func:`sitl.flight.tracking.ideal_reference`), since under loss the autopilot writes one row per state it
received, not one per step. The loop-health columns say how real the real-time run was:
held % (periods flown on a held actuator), control age p50 / p99 (how old the actuator
flown in each period was, measured by the simulator from the echoed time_usec), tick
lateness p99 and drift (slips of a busy machine are counted and show there).

Flights run one after another (the processes and the relay share the machine).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from sitl.flight.memory_link import fly_link
from sitl.flight.tracking import tracking

LOSS_PCT = (0.0, 1.0, 5.0, 10.0, 20.0)
DELAY_MS = (0.0, 1.0, 2.0, 5.0, 10.0, 20.0)
JITTER_MS = (0.0,)
BAUD = (0.0,)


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
    if "stopped" in summary:        # ended early (a child died, a signal): not a flight that held
        row.update(completed=False, error=summary["stopped"])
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
              in_memory: bool = False, jitter_ms=JITTER_MS, baud=BAUD, link: dict | None = None,
              loop_delay=None) -> list[dict]:
    """Fly every (jitter, baud, loss, delay) case, one after another; one row each.

    ``link``: further :class:`sitl.flight.link_model.LinkFaults` keywords for every case (jitter
    distribution and order, USB frame period, transmit buffer). ``loop_delay(baud)``: the constant
    loop delay D [µs] of the cases at that baud rate (0: none; :mod:`sitl.loop_delay`)."""
    from sitl.flight.link_model import LinkFaults

    link = dict(link or {})
    parent = None if in_memory else Path(out_dir) if out_dir else Path(tempfile.mkdtemp(prefix="saucer-faults-"))
    rows = []
    for j in jitter_ms:
        for b in baud:
            for loss in loss_pct:
                for d in delay_ms:
                    faults = LinkFaults(drop=loss / 100.0, delay_s=d * 1e-3, jitter_s=j * 1e-3, baud=b, **link)
                    d_us = loop_delay(b) if loop_delay else 0
                    if in_memory:
                        summary = fly_link(sc, params, faults, faults, seed, loop_delay_us=d_us)
                        row = case_row(loss, d, 1.0, summary, 1 if summary["diverged"] else 0, jitter_ms=j, baud=b)
                        # exact on the simulation clock: what the relay model added
                        row["measured_delay_ms"] = {k: v["mean"] for k, v in
                                                    summary["relay_report"]["added_delay_ms"].items()}
                    else:
                        row = _real_time_case(sc, params, scenario_file, parent, faults, loss, d, j, b, speed,
                                              seed, timeout_s, d_us)
                    row["loop_delay_ms"] = d_us * 1e-3 if d_us else None
                    rows.append(row)
                    log(format_row(row))
    return rows


def _relay_options(f, speed: float, seed: int) -> dict:
    """``saucer-sitl relay`` options for LinkFaults ``f`` in simulated time, at ``speed``
    (durations / speed, line rate × speed); defaults left out."""
    from sitl.flight.link_model import TX_BUFFER_BYTES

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
                    speed: float, seed: int, timeout_s: float, loop_delay_us: int = 0) -> dict:
    """One case flown as two real-time processes through the relay (both told the loop delay)."""
    from sitl.flight import launcher
    from telemetry import rundir

    run = parent / (f"loss{loss:g}_delay{d:g}ms" + (f"_jitter{j:g}ms" if j else "") + (f"_baud{b:g}" if b else ""))
    try:
        summary, _, status = launcher.fly_two_process(
            sc, params, scenario_file, str(run), realtime=True, speed=speed, timeout_s=timeout_s,
            relay=_relay_options(faults, speed, seed),
            child_args=["--loop-delay-ms", repr(loop_delay_us * 1e-3)] if loop_delay_us else None)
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


