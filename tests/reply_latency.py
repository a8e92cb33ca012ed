"""Issue 20 item 3's measurement: the autopilot's reply latency in a real-time paper flight
that MAVSDK and MAVProxy join mid-way (every parameter downloaded, one set each, a new
altitude target) beside CPU-bound processes. Not a test (no timing assertions): a harness
that reuses the e2e test's client drivers (:mod:`test_gcs_clients`).

    python tests/reply_latency.py --runs 10 --hogs 2 --duration 35 [-- FLY_ARGS...]

One line per run (reply latency p50 / p99 / p99.9 / max, max |h − h_d| after the join, the
scheduling the processes got, the load) and a JSON object of all runs on stdout with
``--json``. The hogs (``sh -c 'while :; do :; done'``) and every client are killed at the
end of each run, whatever happens. Extra arguments after ``--`` go to ``saucer-sitl fly``.
``--gap-probe S`` instead spins a thread for S s (10 ms on, 10 ms off, beside the hogs) and
counts the pauses in it that no context switch explains: time the machine (a VM's host,
interrupts) took from the CPU, which no scheduling inside it can give back.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
from conftest import REPO, cli  # noqa: E402
from test_gcs_clients import LAT0, LON0, N_PARAMS, mavproxy, mavsdk_client  # noqa: E402

from autopilot import signals as sig  # noqa: E402
from sitl.flight import launcher  # noqa: E402
from telemetry import history as hc  # noqa: E402
from telemetry import rundir  # noqa: E402


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGTERM) if p.pid == os.getpgid(p.pid) else p.terminate()
            except (ProcessLookupError, PermissionError):
                pass
    for p in procs:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=5)


def one_run(tmp: Path, duration: float, hogs: int, fly_args: list[str], env: dict) -> dict:
    """Fly once; returns the run's figures (or ``{"error": ...}``)."""
    procs: list[subprocess.Popen] = []
    hog_procs = [subprocess.Popen(["sh", "-c", "while :; do :; done"], start_new_session=True)
                 for _ in range(hogs)]
    try:
        p_mp, p_sdk = launcher.free_udp_port(), launcher.free_udp_port()
        out = tmp / "run"
        fly = subprocess.Popen(cli("fly", "--real-time", "--duration", repr(duration), "--out", str(out), "--json",
                                   "--gcs", f"udpout:127.0.0.1:{p_mp}", "--gcs", f"udpout:127.0.0.1:{p_sdk}",
                                   *fly_args),
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp)
        procs.append(fly)
        started: queue.Queue = queue.Queue()
        err: list[str] = []

        def read_err():
            for line in fly.stderr:
                err.append(line)
                if line.startswith("sim: HIL link"):
                    started.put(time.monotonic())

        threading.Thread(target=read_err, daemon=True).start()
        try:
            t0 = started.get(timeout=300)
        except queue.Empty:
            return {"error": "the flight never started: " + "".join(err[-10:])}
        time.sleep(max(0.0, t0 + 3.5 - time.monotonic()))
        mp = mavproxy(tmp, p_mp, procs, env)
        time.sleep(max(0.0, t0 + 4.5 - time.monotonic()))
        client = mavsdk_client(tmp, procs, env, p_sdk)
        ok = client.reply(30).get("ev") == "connected"
        allp = client.ask(op="params", wait=90)
        mp.expect(rf"Received {N_PARAMS} parameters", timeout=90)
        ok &= allp["n"] == N_PARAMS
        ok &= client.ask(op="set", name="BS_K3", value=8.5) == {"op": "set", "ok": True}
        ok &= client.ask(op="goto", lat=LAT0, lon=LON0, alt=460.0) == {"op": "goto", "ok": True}
        mark = mp.send("param set BS_K2 8.5")
        mp.expect(r"AP: param BS_K2 = 8\.5", timeout=60, since=mark)
        t_done = time.monotonic() - t0
        stdout, _ = fly.communicate(timeout=duration + 120)
        client.close()
        mp.close()
        if fly.returncode not in (0, 1):
            return {"error": f"fly exit {fly.returncode}: " + "".join(err[-10:])}
        summary = json.loads(stdout)
        report = json.loads((out / "autopilot_report.json").read_text())
        events = json.loads((out / "gcs_events.json").read_text())
        t_join = min(e["after_time_us"] for e in events) * 1e-6
        _, simh = rundir.read_sim(out)
        _, aph, ap_t = rundir.read_autopilot(out)
        i_sim, i_ap = hc.pair_rows(len(simh), len(aph), ap_t, 1000)
        t = simh[i_sim, hc.C_T]
        e = np.abs(simh[i_sim, hc.C_H] - aph[i_ap, sig.H_D])
        lat = summary["autopilot_reply_latency_ms"]
        return {"clients_ok": bool(ok), "diverged": summary["diverged"], "t_join_s": round(t_join, 2),
                "clients_done_s": round(t_done, 1), "reply_latency_ms": lat,
                "max_err_m": float(np.max(e[t > 1.0])), "max_err_after_join_m": float(np.max(e[t > t_join])),
                "priority": summary.get("process_priority"), "scheduling": summary.get("process_scheduling"),
                "sim_scheduling": summary.get("sim_scheduling"),
                "control_age_ms": summary["sim_report"].get("control_age_ms"),
                "held_periods": summary["sim_report"].get("held_periods"),
                "slow_replies": report.get("slow_replies"), "superseded": report.get("superseded"),
                "gcs_turn_cpu_max_ms": report["gcs"]["turn_cpu_ms"]["max"],
                "load": os.getloadavg()[0]}
    except Exception as exc:   # a run that fails is reported, the next one still flies
        return {"error": repr(exc)}
    finally:
        _stop(procs)
        for h in hog_procs:
            try:
                os.killpg(h.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            h.wait(timeout=10)


def gap_probe(duration_s: float, hogs: int) -> dict:
    """Pauses over 0.3 ms in a spinning thread, with and without a context switch in them."""
    import resource

    hog_procs = [subprocess.Popen(["sh", "-c", "while :; do :; done"], start_new_session=True)
                 for _ in range(hogs)]
    try:
        gaps, spun, t_end = [], 0.0, time.perf_counter() + duration_s
        while time.perf_counter() < t_end:
            ru0 = resource.getrusage(resource.RUSAGE_THREAD)
            w0 = last = time.perf_counter()
            while (now := time.perf_counter()) - w0 < 0.010:
                if now - last > 0.3e-3:
                    ru = resource.getrusage(resource.RUSAGE_THREAD)
                    gaps.append((now - last, ru.ru_nvcsw - ru0.ru_nvcsw + ru.ru_nivcsw - ru0.ru_nivcsw))
                    ru0 = ru
                last = now
            spun += now - w0
            time.sleep(0.010)
    finally:
        for h in hog_procs:
            os.killpg(h.pid, signal.SIGKILL)
            h.wait(timeout=10)
    clean = sorted(g for g, sw in gaps if sw == 0)
    return {"spun_s": round(spun, 1), "gaps_over_0.3ms": len(gaps), "without_context_switch": len(clean),
            "over_1ms": sum(g > 1e-3 for g in clean), "over_5ms": sum(g > 5e-3 for g in clean),
            "largest_ms": [round(g * 1e3, 2) for g in clean[-8:]]}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    fly_args = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--hogs", type=int, default=2)
    p.add_argument("--duration", type=float, default=35.0)
    p.add_argument("--json", action="store_true")
    p.add_argument("--gap-probe", type=float, metavar="S", help="spin S s beside the hogs instead of flying")
    args = p.parse_args(argv)
    if args.gap_probe:
        r = gap_probe(args.gap_probe, args.hogs)
        print(json.dumps(r))
        return 0
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    runs = []
    for i in range(args.runs):
        with tempfile.TemporaryDirectory(prefix="reply-latency-") as d:
            r = one_run(Path(d), args.duration, args.hogs, fly_args, env)
        runs.append(r)
        if "error" in r:
            print(f"run {i + 1}: {r['error']}", file=sys.stderr, flush=True)
            continue
        lat = r["reply_latency_ms"]
        print(f"run {i + 1}: reply p50 {lat['p50']:.3f} / p99 {lat['p99']:.3f} / p99.9 {lat['p99.9']:.3f} / max "
              f"{lat['max']:.2f} ms; max|e| {r['max_err_m']:.4f} m ({r['max_err_after_join_m']:.4f} after the join "
              f"at {r['t_join_s']} s); {'diverged' if r['diverged'] else 'in band'}; clients "
              f"{'ok' if r['clients_ok'] else 'FAILED'} in {r['clients_done_s']} s; {r['priority']}"
              f"; autopilot {r['scheduling']}; sim {r['sim_scheduling']}; held {r['held_periods']}, control age "
              f"p99 {(r['control_age_ms'] or {}).get('p99')} ms; slow {r['slow_replies']}; "
              f"load {r['load']:.2f}", file=sys.stderr, flush=True)
    if args.json:
        print(json.dumps({"runs": runs, "hogs": args.hogs, "duration_s": args.duration, "fly_args": fly_args}))
    return 0 if all("error" not in r for r in runs) else 1


if __name__ == "__main__":
    sys.exit(main())
