"""``saucer-sitl compare``: tables of the proposed law against the comparators, the 64 sign
corners and the 10 µs-step reference (:mod:`sitl.flight.compare`)."""

from __future__ import annotations

import argparse

from scripts.common import EXIT_FAILED, EXIT_OK, UsageError, emit, load_scenario, scenario_args


def add_arguments(p: argparse.ArgumentParser) -> None:
    scenario_args(p)
    p.add_argument("--controller", action="append", default=[], metavar="package.module:Name",
                   help="also fly this law of your own (compiled; repeatable), e.g. examples.lqr:Law")
    p.add_argument("--corners", action="store_true", help="also fly the proposed law on the 64 sign corners")
    p.add_argument("--smoothness", action="store_true", help="also compare with the 10 µs-step reference (slow)")
    p.add_argument("--top", type=int, default=8, help="corner rows to print (worst first)")
    p.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    p.add_argument("--json", action="store_true")


def run_cli(args) -> int:
    from autopilot.controller import ControllerParams
    from autopilot.law import LawError
    from sitl.flight import compare

    sc = load_scenario(args)
    result: dict = {"scenario": sc.name, "rate_hz": sc.rate_hz}
    for name in args.controller:
        try:
            if not ControllerParams.for_controller(name).flying_law().compiled:
                raise LawError(f"{name}: compare flies the compiled loop; its step and init must be numba @njit")
        except LawError as exc:
            raise UsageError(str(exc)) from None
    rows = compare.controllers(sc, args.workers, tuple(args.controller))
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
    emit(result, args.json, "\n".join(human))
    return EXIT_FAILED if failed else EXIT_OK
