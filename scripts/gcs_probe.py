"""``saucer-sitl gcs-probe``: the ground-station probes (:mod:`sitl.flight.gcs_probe`) — MAVSDK
and MAVProxy, real clients in child processes — against any MAVLink UDP vehicle, or against our
autopilot and PX4 SITL started for the purpose, with the comparison table
(docs/ground-stations-vs-px4.md)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from scripts.common import EXIT_FAILED, EXIT_OK, UsageError
from sitl.flight import gcs_probe, gcs_table, gcs_vehicles


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vehicle", choices=("ours", "px4", "both"), default=None,
                   help="start the vehicle(s) and probe them: ours (a real-time fly with two ground-station links), "
                        "px4 (PX4 SITL on our simulator with its stock GCS and API links), both (one after the "
                        "other, then DIR/table.md)")
    p.add_argument("--mavsdk", metavar="URL", help="probe a running vehicle: MAVSDK's endpoint (udpout:HOST:PORT "
                                                   "to send to the vehicle's port, udpin:HOST:PORT to listen)")
    p.add_argument("--mavproxy", metavar="URL", help="probe a running vehicle: MAVProxy's endpoint (same syntax; a "
                                                     "different link of the vehicle than MAVSDK's)")
    p.add_argument("--param", default="BS_K3", help="a REAL32 parameter to get, set and set back (default BS_K3)")
    p.add_argument("--param-value", type=float, default=8.5, help="the value set (default 8.5)")
    p.add_argument("--alt", type=float, default=360.0, help="MAVProxy changealt target [m] (default 360)")
    p.add_argument("--mode", default="LOITER", help="MAVProxy mode to set (default LOITER)")
    p.add_argument("--no-actions", action="store_true", help="MAVSDK: no arm/hold/goto/mission start/disarm")
    p.add_argument("--px4", metavar="DIR", default=None, help="--vehicle px4: PX4 SITL directory (default "
                                                             "$SAUCER_PX4_DIR, else ../shared/px4-sitl-v1.14.0)")
    p.add_argument("--out", required=True, metavar="DIR", help="where the clients' files and the results go")
    p.add_argument("--json", action="store_true", help="the results as one JSON object on stdout")


def run_cli(args) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.vehicle is None:
        if not (args.mavsdk or args.mavproxy):
            raise UsageError("give --vehicle ours|px4|both, or --mavsdk URL and/or --mavproxy URL of a running vehicle")
        res = gcs_probe.probe(args.mavsdk, args.mavproxy, out, param=args.param, param_value=args.param_value,
                              alt_m=args.alt, mode=args.mode, actions=not args.no_actions)
        (out / "probe.json").write_text(json.dumps(res, indent=1) + "\n")
    else:
        if args.mavsdk or args.mavproxy:
            raise UsageError("--vehicle starts its own vehicle: --mavsdk / --mavproxy are for a running one")
        res = {}
        for name in (("px4", "ours") if args.vehicle == "both" else (args.vehicle,)):
            ctx = (gcs_vehicles.our_vehicle(out / name) if name == "ours"
                   else gcs_vehicles.px4_vehicle(out / name, args.px4))
            with ctx as v:
                res[name] = gcs_vehicles.probe_vehicle(v, out / name / "probe")
            (out / f"{name}.json").write_text(json.dumps(res[name], indent=1) + "\n")
            print(f"saucer-sitl gcs-probe: {name}: {out / f'{name}.json'}", file=sys.stderr)
        if len(res) == 2:
            (out / "table.md").write_text(gcs_table.table_markdown(gcs_table.compare(res["px4"], res["ours"])))
            print(f"saucer-sitl gcs-probe: table {out / 'table.md'}", file=sys.stderr)
    if args.json:
        print(json.dumps(res))
    return EXIT_OK if all(_answered(r) for r in (res.values() if args.vehicle else [res])) else EXIT_FAILED


def _answered(r: dict) -> bool:
    """Every client that ran found the vehicle (MAVSDK connected, MAVProxy logged its heartbeat)."""
    ok = True
    if "mavsdk" in r:
        ok &= bool(r["mavsdk"].get("connected"))
    if "mavproxy" in r:
        ok &= r["mavproxy"].get("tlog", {}).get("vehicle_ids") is not None
    return ok
