"""``saucer-sitl bench``: real-time factors measured side by side in one run (:mod:`sitl.flight.bench`)."""

from __future__ import annotations

import argparse
import dataclasses
import time

from scripts.common import EXIT_OK, UsageError, emit
from sitl.flight.bench import (
    DEFAULT_PLACEMENT,
    PLACEMENTS,
    WHAT,
    bench_breakdown,
    bench_inprocess,
    bench_laws,
    bench_signing,
    bench_stream,
    bench_telemetry,
    bench_transport,
    bench_udp,
)
from sitl.flight.bench_acceptance import RATIOS, bench_acceptance, verdict


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--what", default="floor,inprocess,breakdown,stream,udp,signing,transport",
                   help=f"comma-separated sections: {', '.join(WHAT)}")
    p.add_argument("--duration", type=float, default=100.0, help="simulated seconds per flight")
    p.add_argument("--rate", type=float, default=1000.0, help="control rate [Hz]")
    p.add_argument("--repeat", type=int, default=3, help="runs per figure (median)")
    p.add_argument("--pin", action="store_true", help="udp, transport: also with both processes on CPU 0")
    p.add_argument("--controller", action="append", default=[], metavar="LAW",
                   help="laws: a law of one's own (package.module:Name, repeatable) timed beside the paper's")
    p.add_argument("--json", action="store_true")


def _scenario(args):
    from sitl import scenario

    return dataclasses.replace(scenario.load(), duration_s=args.duration).with_rate(args.rate)


def _floor_ratios(res: dict) -> list[str]:
    """Each two-process figure over the floor measured in this run: at the same placement
    (both on one CPU, one on each of two, or the scheduler's: ``floor_placement``), over the
    blocking one-CPU floor (issue 20's "C floor"), and, with ``breakdown`` in the run, over
    that floor plus both cores' step in memory (issue 20's acceptance: within 2x, and within
    6x of the floor alone)."""
    floor = res["floor"][res["floor"]["kind"]]
    one = floor.get("one CPU", floor["scheduler"])["us_per_round_trip"]
    cores = res.get("breakdown", {}).get("cores_step_us")
    out, ratios = [], res.setdefault("floor_ratios", {})
    for section, key in (("udp", "us_per_step"), ("transport", "us_per_round_trip")):
        for name, v in res.get(section, {}).items():
            same = floor.get(v.get("floor_placement", "one CPU" if v["placement"].startswith("pinned") else
                                   "scheduler"), floor["scheduler"])["us_per_round_trip"]
            ratios[f"{section} {name}"] = v[key] / same
            r = {"same_placement": v[key] / same, "one_cpu_floor": v[key] / one}
            line = (f"  {section} {name} [{v.get('wait_policy', 'block')}]: {r['same_placement']:.1f}x the floor "
                    f"at the same placement, {r['one_cpu_floor']:.1f}x the blocking one-CPU floor")
            if cores is not None and section == "udp":
                r["floor_plus_cores"] = v[key] / (one + cores)
                line += f", {r['floor_plus_cores']:.2f}x (that floor + both cores in memory, {one + cores:.1f} µs)"
            res.setdefault("floor_ratios_detail", {})[f"{section} {name}"] = r
            out.append(line)
    return out


def _acceptance(res: dict) -> list[str]:
    """Issue 20's acceptance figures for fly's default (signed, ``--wait auto``) from this run:
    over (blocking one-CPU floor + both cores in memory), aim ≤ 2; over that floor alone,
    aim ≤ 6; signed over unsigned wall, aim ≤ 1.1. From the ``acceptance`` section where it
    ran (round by round, :mod:`sitl.flight.bench_acceptance`), else from the sections that ran
    (``floor``, ``breakdown``, ``udp``, ``signing``: figures measured minutes apart)."""
    if "acceptance" in res:
        a = res["acceptance"]
        acc = {k: a[k] for k in ("over_floor_plus_cores", "over_floor", "signed_over_unsigned")}
        intervals = a.get("intervals", {})
        res["acceptance_figures"] = acc | {"from": "acceptance rounds", "intervals": intervals,
                                           "verdicts": {k: verdict(intervals.get(k), v, AIMS[k][1])
                                                        for k, v in acc.items()}}
        return _aims_line(acc, f"medians of {len(a['rounds'])} rounds", intervals)
    d = res.get("floor_ratios_detail", {}).get(f"udp {DEFAULT_PLACEMENT}")
    acc: dict = {}
    if d is not None:
        if "floor_plus_cores" in d:
            acc["over_floor_plus_cores"] = d["floor_plus_cores"]
        acc["over_floor"] = d["one_cpu_floor"]
    if "signing" in res:
        acc["signed_over_unsigned"] = res["signing"]["signed_over_unsigned_wall"]
    if not acc:
        return []
    res["acceptance_figures"] = acc | {"from": "sections",
                                       "verdicts": {k: verdict(None, v, AIMS[k][1]) for k, v in acc.items()}}
    return _aims_line(acc, "from the sections", {})


#: Issue 20's aims: key -> (label, aim).
AIMS = {k: (label, RATIOS[k]) for k, label in (("over_floor_plus_cores", "over floor + cores"),
                                                ("over_floor", "over the floor"),
                                                ("signed_over_unsigned", "signed/unsigned"))}


def _aims_line(acc: dict, how: str, intervals: dict) -> list[str]:
    """The acceptance line: each median, its interval where the rounds gave one
    (:func:`sitl.flight.bench_acceptance.median_interval`) and its verdict."""
    def one(k: str, v: float) -> str:
        iv = intervals.get(k)
        span = "" if iv is None else f" [{iv[0]:.2f}-{iv[1]:.2f}, {iv[2]:.0%}]"
        return f"{AIMS[k][0]} {v:.2f}{span} (aim ≤ {AIMS[k][1]:g}: {verdict(iv, v, AIMS[k][1])})"
    return [f"  issue 20 acceptance, fly's default ({how}): " + "; ".join(one(k, v) for k, v in acc.items())]


def run_cli(args) -> int:
    what = [w.strip() for w in args.what.split(",") if w.strip()]
    bad = set(what) - set(WHAT)
    if bad:
        raise UsageError(f"unknown bench section(s) {sorted(bad)}; choose from {WHAT}")
    sc = _scenario(args)
    res: dict = {"rate_hz": sc.rate_hz, "sim_seconds": sc.duration_s, "repeat": args.repeat}
    lines = [f"saucer-sitl bench: {sc.duration_s:g} s at {sc.rate_hz:g} Hz, median of {args.repeat}"]
    t0 = time.perf_counter()
    if "floor" in what:
        from sitl.flight.bench import _wire_frames
        from sitl.flight.bench_floor import bench_floor
        from sitl.link.framing import SIGNATURE_LEN

        state, reply = _wire_frames()            # signed, as fly sends them by default
        r = res["floor"] = bench_floor(len(state) + SIGNATURE_LEN, len(reply) + SIGNATURE_LEN, args.repeat,
                                       n=max(3000, min(50_000, sc.steps)))   # as many as a flight's steps
        for name, v in r[r["kind"]].items():
            lines.append(f"  floor ({r['kind'].upper()} blocking UDP ping-pong, two processes, "
                         f"{r['frame_bytes'][0]}/{r['frame_bytes'][1]} B), {name}: "
                         f"{v['us_per_round_trip']:.2f} µs/round trip, {v['round_trips_per_s']:.0f}/s")
    if "inprocess" in what:
        r = res["inprocess"] = bench_inprocess(sc, args.repeat)
        lines.append(f"  in-process, MAVLink frames in memory: RTF {r['mavlink_frames_rtf']:.1f} "
                     f"({r['frames_us_per_step']:.1f} µs/step); compiled loop: RTF {r['compiled_rtf']:.1f}; "
                     f"frames/compiled wall ratio {r['frames_over_compiled']:.2f}")
    placements = PLACEMENTS + ((("pinned_cpu0", 0, "block"),) if args.pin else ())
    if "breakdown" in what:
        r = res["breakdown"] = bench_breakdown(sc, n=max(2000, min(20000, sc.steps)))
        parts = ("codec_us", "wire_conversions_us", "controller_us", "plant_us")
        lines.append("  per step in memory [µs], parts as separate calls: "
                     + ", ".join(f"{k[:-3]} {r[k]:.2f}" for k in parts))
        lines.append("  per step in memory [µs], as the cores run: "
                     + ", ".join(f"{k[:-3]} {v:.2f}" for k, v in r.items() if k not in parts))
    if "laws" in what:
        from autopilot.controller import ControllerParams
        from autopilot.law import LawError

        try:
            for name in args.controller:
                ControllerParams.for_controller(name)
        except LawError as exc:
            raise UsageError(str(exc)) from None
        r = res["laws"] = bench_laws(sc, args.controller, args.repeat)
        lines.append("  control step (measurement to reply, law included), best of the rounds [µs]: "
                     + ", ".join(f"{k} {v['step_us']:.2f} ({v['over_eso']:.2f}x eso)" for k, v in r.items()))
    if "stream" in what:
        r = res["stream"] = bench_stream(sc, args.repeat)
        lines.append(f"  stream receive path (serial), {r['frames']} frames of a flight, per frame [µs]: parser "
                     f"{r['frame_reads_us']:.2f} (a frame per read), {r['reads_16_bytes_us']:.2f} (16-byte reads), "
                     f"{r['one_read_us']:.2f} (one read); autopilot core receive (the UDP path) "
                     f"{r['core_receive_us']:.2f}; parser/core {r['parser_over_core_receive']:.2f}")
        lines.append(f"  cores' step in memory [µs]: UDP path {r['loop_udp_us']:.2f}, stream path "
                     f"{r['loop_stream_us']:.2f} (two frames through parsers); "
                     f"stream/UDP {r['loop_stream_over_udp']:.3f}")
    if "udp" in what:
        r = res["udp"] = bench_udp(sc, args.repeat, placements)
        for name, v in r.items():
            lines.append(f"  two processes over UDP, lockstep, {name}: RTF {v['rtf']:.1f}, "
                         f"{v['steps_per_s']:.0f} steps/s, {v['us_per_step']:.1f} µs/step = sim core "
                         f"{v['sim_core_us']:.1f} + autopilot core {v['autopilot_core_us']:.1f} + shells, "
                         f"transport, scheduling {v['shell_transport_us']:.1f} [{v['wait_policy']}, "
                         f"{v['placement']}]")
        if "inprocess" in res:
            ratio = res["inprocess"]["mavlink_frames_rtf"] / r[DEFAULT_PLACEMENT]["rtf"]
            lines.append(f"  UDP (default placement)/in-process wall ratio: {ratio:.2f}")
    if "acceptance" in what:
        r = res["acceptance"] = bench_acceptance(sc, args.repeat)
        for i, x in enumerate(r["rounds"]):
            probe = "" if x["probe_us"] is None else (f", probe block {x['probe_us']['block_us']:.1f} / spin "
                                                      f"{x['probe_us']['spin_us']:.1f} µs")
            lines.append(f"  acceptance round {i + 1} ({x['wait_policy']}{probe}): floor {x['floor_us']:.2f}, "
                         f"cores in memory {x['cores_us']:.1f}, signed {x['signed_us_per_step']:.1f}, unsigned "
                         f"{x['unsigned_us_per_step']:.1f} µs/step: over the floor {x['over_floor']:.2f}, over "
                         f"floor + cores {x['over_floor_plus_cores']:.2f}, signed/unsigned "
                         f"{x['signed_over_unsigned']:.3f}")
    if "signing" in what:
        r = res["signing"] = bench_signing(sc, args.repeat)
        lines.append(f"  HIL link signing, two processes, lockstep, default placement ({r['wait_policy']}): signed RTF "
                     f"{r['signed']['rtf']:.1f} ({r['signed']['us_per_step']:.1f} µs/step) vs unsigned RTF "
                     f"{r['unsigned']['rtf']:.1f} ({r['unsigned']['us_per_step']:.1f} µs/step), signed/unsigned "
                     f"wall {r['signed_over_unsigned_wall']:.3f} (median of {len(r['pair_ratios'])} adjacent pairs: "
                     f"{' '.join(f'{x:.2f}' for x in r['pair_ratios'])}; medians' ratio "
                     f"{r['signed_over_unsigned_median_walls']:.3f})")
        lines.append(f"  per frame [µs]: signed in the step kernel {r['kernel_seal_us_per_frame']:.2f} "
                     f"(through a dispatcher; SHA-NI {r['sha_ni']}), "
                     f"passed by the guard {r['guard_seal_us_per_frame']:.2f}, "
                     f"filled by the guard when sent again {r['fill_us_per_frame']:.2f}; accept signed "
                     f"{r['accept_signed_us_per_frame']:.2f} (checked in Python "
                     f"{r['accept_signed_python_us_per_frame']:.2f}; "
                     f"unsigned {r['accept_unsigned_us_per_frame']:.2f}); "
                     f"added per step (2 frames) {r['added_us_per_step']:.2f}")
    if "transport" in what:
        r = res["transport"] = bench_transport(min(sc.steps, 20000), args.repeat, placements)
        for name, v in r.items():
            lines.append(f"  transport alone (both shells, echo cores, same frame sizes), {name}: "
                         f"{v['us_per_round_trip']:.1f} µs/round trip, {v['round_trips_per_s']:.0f}/s "
                         f"[{v['wait_policy']}, {v['placement']}]")
    if "cache" in what:
        from sitl.flight.bench_cache import bench_cache

        r = res["cache"] = bench_cache(sc, args.repeat, steps=max(500, min(3000, sc.steps)))
        lines.append("  both cores in memory, per call, with what a hand-over puts between two calls [µs, wall / CPU]: "
                     + "; ".join(f"{k} {v['both_us']:.1f} / {v['both_cpu_us']:.1f} ({v['cpu_over_warm']:.2f}x)"
                                 for k, v in r.items()))
    if "telemetry" in what:
        r = res["telemetry"] = bench_telemetry(sc, args.repeat)
        lines.append(f"  telemetry (rerun .rrd) off RTF {r['off_rtf']:.1f}, on RTF {r['on_rtf']:.1f}, "
                     f"on/off wall {r['on_over_off_wall']:.3f}")
    if "floor" in res:
        lines += _floor_ratios(res)
    lines += _acceptance(res)
    res["bench_wall_s"] = time.perf_counter() - t0
    emit(res, args.json, "\n".join(lines))
    return EXIT_OK
