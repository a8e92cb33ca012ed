"""Fly a scenario through two OS processes over MAVLink/UDP (the product's main job).

Starts ``saucer-sitl autopilot`` and ``saucer-sitl sim`` as child processes on a free
loopback port, waits for the simulator to finish, stops the autopilot, merges both time
histories into one run directory with metrics and the configuration used, and returns the
exit status (1 when a process failed or the flight diverged). Ctrl-C stops both children.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

from autopilot.controller import ControllerParams
from autopilot.signing import KEY_ENV
from sitl.scenario import Scenario
from telemetry import history as hc
from telemetry import metrics as tm
from telemetry import rundir
from telemetry.progress import Progress, follow_lines


def free_udp_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class LaunchFailed(RuntimeError):
    pass


def _cpu_idle_ticks() -> dict[int, int]:
    """Idle + iowait jiffies per CPU from /proc/stat (empty where unavailable)."""
    ticks = {}
    try:
        with open("/proc/stat") as f:
            for line in f:
                if line.startswith("cpu") and line[3].isdigit():
                    parts = line.split()
                    ticks[int(parts[0][3:])] = int(parts[4]) + int(parts[5])
    except (OSError, ValueError, IndexError):
        return {}
    return ticks


def choose_cpu(sample_s: float = 0.1) -> int | None:
    """The CPU to pin a lockstep pair to: the idlest over ``sample_s`` among those this
    process may use (``os.sched_getaffinity``); ties go to the highest-numbered (CPU 0 tends
    to take more interrupts). None where affinity cannot be set."""
    if not hasattr(os, "sched_getaffinity"):
        return None
    allowed = sorted(os.sched_getaffinity(0))
    if len(allowed) == 1:
        return allowed[0]
    a = _cpu_idle_ticks()
    time.sleep(sample_s)
    b = _cpu_idle_ticks()
    idle = {c: b[c] - a[c] for c in allowed if c in a and c in b}
    if not idle:
        return allowed[-1]
    return max(allowed, key=lambda c: (idle.get(c, -1), c))


def resolve_pin(pin_cpu: int | str | None, realtime: bool) -> tuple[int | None, str]:
    """(CPU to pin both processes to or None, how it was chosen) for ``--pin-cpu``.

    ``auto`` (the default): lockstep runs pin both processes to one CPU — the two never run
    at the same time (one waits for the other's datagram), and on one CPU each hand-over is
    a direct wake-up instead of a cross-CPU one whose latency dominated the step (measured,
    scripts/bench.py). Real time is not pinned: there both may have work at the same tick,
    and sharing one CPU (with whatever else runs on it) only adds tick lateness.
    """
    if pin_cpu is None or pin_cpu == "none":
        return None, "not pinned"
    if pin_cpu == "auto":
        if realtime:
            return None, "not pinned (real time)"
        cpu = choose_cpu()
        return cpu, ("not pinned (no CPU affinity here)" if cpu is None else
                     f"pinned to CPU {cpu} (auto: idlest of {sorted(os.sched_getaffinity(0))})")
    cpu = int(pin_cpu)
    if hasattr(os, "sched_getaffinity") and cpu not in os.sched_getaffinity(0):
        raise LaunchFailed(f"--pin-cpu {cpu}: not one of the CPUs this process may use "
                           f"{sorted(os.sched_getaffinity(0))}")
    return cpu, f"pinned to CPU {cpu}"


#: Niceness of the processes of a real-time flight by default: ahead of whatever else runs at
#: the default 0 (measured: with two CPU-bound processes beside a real-time flight at nice 0,
#: RTT p99 16 ms, half of the periods flown on a held actuator).
REAL_TIME_NICE = -10


def resolve_nice(nice: int | str | None, realtime: bool) -> int | None:
    """Niceness to start the children at: ``"auto"`` gives a real-time flight
    :data:`REAL_TIME_NICE` (a flight controller's loop runs ahead of other work: PX4 on Linux
    runs its tasks SCHED_FIFO when it may) and leaves lockstep alone; None leaves both alone."""
    if nice == "auto":
        return REAL_TIME_NICE if realtime else None
    return None if nice is None else int(nice)


def _set_nice(nice: int) -> None:
    """In the child before exec: lower niceness needs root or CAP_SYS_NICE; without, keep
    the inherited one (the parent reads what the child got and says so)."""
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    except OSError:
        pass


def _priority_note(want: int | None, procs: list[subprocess.Popen]) -> str:
    """What niceness the children run at, and why not the one asked for."""
    try:
        got = sorted({os.getpriority(os.PRIO_PROCESS, p.pid) for p in procs})
    except OSError:          # a child already gone
        got = []
    have = "/".join(str(n) for n in got) or "?"
    if want is None or got == [want]:
        return f"nice {have}"
    note = (f"nice {have}, not {want}: lowering niceness needs root or CAP_SYS_NICE; other work on the "
            f"machine can delay the loop")
    print(f"launcher: warning: {note}", file=sys.stderr, flush=True)
    return note


def fly_two_process(sc: Scenario, params: ControllerParams, scenario_file: str | None,
                    out_dir: str | None, *, realtime: bool = False, speed: float = 1.0,
                    timeout_s: float = 10.0, pin_cpu: int | str | None = "auto",
                    nice: int | str | None = "auto",
                    extra_env: dict | None = None, child_args: list[str] | None = None,
                    autopilot_args: list[str] | None = None, progress: bool = False,
                    relay: dict | None = None, link: str = "udp", baud: int = 921600,
                    usb_frame_ms: float = 0.0) -> tuple[dict, Path, int]:
    """Run both processes; returns (summary metrics, run dir, exit status).

    ``pin_cpu``: a CPU number, ``"auto"`` (lockstep: pin both to the idlest CPU; real time:
    not pinned) or None / ``"none"`` (left to the scheduler); see :func:`resolve_pin`. The
    choice is in the summary (``cpu_pinning``). ``nice``: niceness of every child, ``"auto"``
    (:func:`resolve_nice`) or None; what they got is in the summary (``process_priority``).

    ``child_args`` go to both children, ``autopilot_args`` to the autopilot only (e.g. ``--gcs URL``,
    ``--signing-key-file PATH``); ``$SAUCER_SITL_SIGNING_KEY`` reaches the autopilot only.
    With ``--rerun`` in ``child_args`` and no ``--recording-id``, one id is generated for
    both (one rerun recording). ``progress``: a progress bar from the children's stderr.
    ``relay``: options of ``saucer-sitl relay`` (e.g. ``{"drop": 0.05, "delay_ms": 5, "seed": 1}``)
    to put a fault-injecting relay between simulator and autopilot (its report joins the summary).
    ``link`` "pty": the HIL link is a serial line instead of UDP, two pseudo-terminals joined by
    ``saucer-sitl relay --pty`` with the wire time of ``baud`` (and ``usb_frame_ms``) emulated;
    each process opens its end as a serial device (:mod:`sitl.serial_link`). Real time refuses
    a rate the line cannot carry (:func:`sitl.serial_link.check_serial_rate`, exit 2).
    """
    if link not in ("udp", "pty"):
        raise ValueError(f"link {link!r}: udp or pty")
    if link == "pty" and realtime:
        from sitl.serial_link import check_serial_rate

        check_serial_rate(baud, sc.rate_hz, speed)
    out = Path(out_dir) if out_dir else Path(tempfile.mkdtemp(prefix="saucer-run-"))
    out.mkdir(parents=True, exist_ok=True)
    port = free_udp_port()
    common = ["--rate", repr(sc.rate_hz), "--duration", repr(sc.duration_s)]
    if scenario_file:
        common += ["--scenario", scenario_file]
    py = [sys.executable, "-m", "scripts.cli"]
    ap_cmd = py + ["autopilot", "--hil", f"udpin:127.0.0.1:{port}", "--controller",
                   params.kind.name.lower(), "--out", str(out), "--idle-exit", "30"] + common
    sim_cmd = py + ["sim", "--hil", f"udpout:127.0.0.1:{port}", "--out", str(out),
                    "--timeout", repr(timeout_s)] + common
    if child_args:
        if "--rerun" in child_args and "--recording-id" not in child_args:
            child_args = [*child_args, "--recording-id", str(uuid.uuid4())]
        ap_cmd += child_args
        sim_cmd += child_args
    ap_cmd += autopilot_args or []
    relay_cmd = None
    pty_fds: list[int] = []     # the pty pairs' fds: masters to the relay, slaves held till the end
    if link == "pty":
        from scripts.relay import open_pty_pair

        (ma, sa, pa), (mb, sb, pb) = open_pty_pair(), open_pty_pair()
        pty_fds = [ma, sa, mb, sb]
        relay_cmd = py + ["relay", "--pty-fds", f"{ma},{mb}", "--baud", str(baud),
                          "--usb-frame-ms", repr(usb_frame_ms), "--jitter-order", "fifo",
                          "--report", str(out / "relay_report.json")]
        for k, v in (relay or {}).items():
            relay_cmd += [f"--{k.replace('_', '-')}", str(v)]
        ap_cmd[ap_cmd.index(f"udpin:127.0.0.1:{port}")] = f"{pb},{baud}"
        sim_cmd[sim_cmd.index(f"udpout:127.0.0.1:{port}")] = f"{pa},{baud}"
    elif relay is not None:
        rport = free_udp_port()
        relay_cmd = py + ["relay", "--listen", f"127.0.0.1:{rport}", "--target", f"127.0.0.1:{port}",
                          "--report", str(out / "relay_report.json")]
        for k, v in relay.items():
            relay_cmd += [f"--{k.replace('_', '-')}", str(v)]
        sim_cmd[sim_cmd.index(f"udpout:127.0.0.1:{port}")] = f"udpout:127.0.0.1:{rport}"
    if realtime:
        sim_cmd += ["--real-time", "--speed", repr(speed)]
        ap_cmd += ["--no-lockstep-flag"]
    env = dict(os.environ, **(extra_env or {}))
    others_env = {k: v for k, v in env.items() if k != KEY_ENV}   # the signing key is the autopilot's only
    cpu, pinning = resolve_pin(pin_cpu, realtime)
    want_nice = resolve_nice(nice, realtime) if hasattr(os, "setpriority") else None
    pin = cpu is not None and hasattr(os, "sched_setaffinity")

    def pre():  # runs in the child before exec
        if pin:
            os.sched_setaffinity(0, {cpu})
        if want_nice is not None:
            _set_nice(want_nice)
    procs: list[subprocess.Popen] = []
    priority = "nice ?"
    status = 0
    t0 = time.perf_counter()
    bar, followers = (Progress(sc.duration_s) if progress else None), []
    pipe = {"stderr": subprocess.PIPE, "text": True, "bufsize": 1} if bar else {}
    try:
        ap = subprocess.Popen(ap_cmd, env=env, preexec_fn=pre, **pipe)
        procs.append(ap)
        if relay_cmd:
            procs.append(subprocess.Popen(relay_cmd, env=others_env, preexec_fn=pre,
                                          pass_fds=pty_fds[0::2], **pipe))
        sim = subprocess.Popen(sim_cmd, env=others_env, preexec_fn=pre, **pipe)
        procs.append(sim)
        followers = [follow_lines(p.stderr, bar) for p in procs] if bar else []
        priority = _priority_note(want_nice, procs)
        while sim.poll() is None:
            if ap.poll() is not None:
                print(f"launcher: autopilot exited early with status {ap.returncode}", file=sys.stderr)
                status = 1
                sim.wait(timeout=timeout_s + 130)
                break
            time.sleep(0.05)
        if sim.returncode not in (0, None):
            print(f"launcher: simulator exited with status {sim.returncode}", file=sys.stderr)
            status = 1
    except KeyboardInterrupt:
        print("launcher: interrupted; stopping both processes", file=sys.stderr)
        status = 130
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
        for th in followers:
            th.join(timeout=5)
        for fd in pty_fds:
            os.close(fd)
        if bar:
            bar.close()
    wall = time.perf_counter() - t0
    try:
        _, simh = rundir.read_csv(out / "sim.csv")
        _, aph = rundir.read_csv(out / "autopilot.csv")
    except OSError as exc:
        raise LaunchFailed(f"run produced no histories in {out}: {exc}") from None
    ap_t = rundir.read_ap_time(out / "autopilot_time.csv")
    # real time: a lost state is a step the autopilot never answered, so only the simulator's
    # history must be complete; rows are paired on the time of the state each row answers
    i_sim, i_ap = hc.pair_rows(len(simh), len(aph), ap_t, sc.period_us)
    flown = len(simh) if realtime else len(i_sim)
    metrics = tm.compute(simh[i_sim], aph[i_ap], False, sc.duration_s, sc.disturbances.pulse_start_s)
    metrics["diverged"] = bool(metrics["diverged"] or flown < sc.steps or status != 0)
    metrics["sim_seconds"] = len(simh) * sc.period_us * 1e-6     # every step the simulator flew
    import json

    sim_report = json.loads((out / "sim_report.json").read_text()) if (out / "sim_report.json").exists() else {}
    flight_wall = sim_report.get("wall_seconds", wall)
    summary = dict(metrics, wall_seconds=flight_wall, launcher_wall_seconds=wall,
                   real_time_factor=metrics["sim_seconds"] / flight_wall if flight_wall else float("inf"),
                   controller=params.kind.name.lower(), rate_hz=sc.rate_hz, scenario=sc.name,
                   mode="realtime" if realtime else "lockstep", processes=2, sim_report=sim_report,
                   cpu_pinning=pinning, pinned_cpu=cpu, process_priority=priority)
    ap_report = out / "autopilot_report.json"
    if ap_report.exists():
        rep = json.loads(ap_report.read_text())
        summary["autopilot_reply_latency_ms"] = rep.get("reply_latency_ms")
        summary["autopilot_superseded"] = rep.get("superseded")
        summary["autopilot_link"] = rep.get("link")
    summary["link"] = {"kind": link} | ({"baud": baud, "usb_frame_ms": usb_frame_ms} if link == "pty" else {})
    if (relay is not None or link == "pty") and (out / "relay_report.json").exists():
        summary["relay_report"] = json.loads((out / "relay_report.json").read_text())
    if not realtime:       # lockstep: both histories row for row
        simh, aph, ap_t = simh[i_sim], aph[i_ap], None if ap_t is None else ap_t[i_ap]
    rundir.write(out, simh, aph, summary, {"scenario": sc, "controller": params,
                                           "scenario_file": scenario_file}, ap_time_us=ap_t)
    if summary["diverged"] and status == 0:
        status = 1
    return summary, out, status
