"""Fly a scenario through two OS processes over MAVLink/UDP (the product's main job).

Starts ``saucer-sitl autopilot`` and ``saucer-sitl sim`` as child processes on free
loopback ports, waits for the simulator to finish, stops the autopilot, merges both time
histories into one run directory with metrics and the configuration used, and returns the
exit status (1 when a process failed or the flight diverged).

The HIL link (:mod:`sitl.link.hil_link`): the launcher chooses both ends, so each child is told
the one peer it may hear (the simulator sends from a port chosen here; with a relay, the
autopilot hears the relay's upstream port, also chosen here), and signs the link with a
fresh random 32-byte key per flight. The key reaches each child through its own inherited
pipe (``pass_fds``; the child reads it to the end and closes it): it is on no command line,
in no environment (``/proc/PID/environ`` lasts the whole process and is inherited by
grandchildren such as a rerun viewer) and in no file of the run directory.

Stopping: each child runs in its own process group and dies with the launcher
(``PR_SET_PDEATHSIG``, Linux). SIGINT or SIGTERM to the launcher, or a child that exits
before the simulator has finished (the message names it and how it ended), stops every
child at once: SIGTERM to each group, SIGKILL to what is left after
:data:`STOP_GRACE_S`; every child is reaped. The run directory is kept as the children left
it, with one line saying what was flown, which child ended how (one killed outright by a
signal is named) and what was kept (:mod:`sitl.flight.stopped`); the status is 128 + the
signal (130, 143), resp. 1.
"""

from __future__ import annotations

import ctypes
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from autopilot.controller import ControllerParams
from sitl import numba_cache
from sitl.flight.stopped import exit_reason, stopped_summary
from sitl.flight.wait_probe import resolve_wait
from sitl.link.serial_link import hil_step_bytes
from sitl.link.signing import KEY_ENV
from sitl.link.wait import Wait, resolve_sched
from sitl.scenario import Scenario
from telemetry import history as hc
from telemetry import metrics as tm
from telemetry import rundir
from telemetry.progress import Progress, follow_lines

#: How many ports below the kernel's ephemeral range :func:`free_udp_port` picks from.
CHOSEN_PORTS = 12000
_EPHEMERAL_RANGE = Path("/proc/sys/net/ipv4/ip_local_port_range")


def _chosen_port_range() -> tuple[int, int]:
    """[lo, hi) under Linux's ephemeral range (``ip_local_port_range``), or (0, 0) where it
    cannot be read or leaves no room above 1024."""
    try:
        first = int(_EPHEMERAL_RANGE.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 0, 0
    lo = max(1024, first - CHOSEN_PORTS)
    return (lo, first) if first - lo >= 1000 else (0, 0)


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port free on ``host`` now, for a process started later (seconds later, after its
    warm-up) to bind. Picked at random under the kernel's ephemeral range where it has one: a
    port the kernel assigned (bind to 0) was free only until the next socket anyone bound to
    port 0 (a ground-station link, another test's process) drew it, which took the simulator's
    port once in a CI run (EADDRINUSE, 2026-12-25). Elsewhere, the kernel's pick."""
    lo, hi = _chosen_port_range()
    rng = random.SystemRandom()
    for _ in range(64 if hi > lo else 0):
        port = rng.randrange(lo, hi)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind((host, port))
            except OSError:          # taken: another
                continue
            return port
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class LaunchFailed(RuntimeError):
    pass


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM reached the launcher (``signum`` says which)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum

    def __reduce__(self):
        # pickled by signum (a campaign worker sends it back to the runner): the default
        # would rebuild it from the signal's name
        return type(self), (self.signum,)


#: How long children get to write what they flew after SIGTERM before SIGKILL [s] (they take
#: ~0.1 s for a short flight; the issue's bound for the whole stop is 1 s).
STOP_GRACE_S = 0.6
_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when the launcher dies (Linux; elsewhere nothing)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass


def _key_pipe(key_hex: bytes) -> int:
    """The read end of a pipe holding ``key_hex`` (written and closed here: 64 bytes fit any pipe)."""
    r, w = os.pipe()
    try:
        os.write(w, key_hex)
    finally:
        os.close(w)
    return r


def stop_children(procs: list[subprocess.Popen], grace_s: float = STOP_GRACE_S) -> list[subprocess.Popen]:
    """SIGTERM every child's process group, SIGKILL what is left after ``grace_s``; reap all.
    Returns the children it had to SIGKILL."""
    for p in procs:
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGTERM)
            except (ProcessLookupError, PermissionError):
                p.terminate()
    deadline = time.monotonic() + grace_s
    for p in procs:
        try:
            p.wait(timeout=max(deadline - time.monotonic(), 0.0))
        except subprocess.TimeoutExpired:
            pass
    forced = [p for p in procs if p.poll() is None]
    for p in procs:
        try:
            os.killpg(p.pid, signal.SIGKILL)   # the group too: nothing it started may outlive it
        except (ProcessLookupError, PermissionError):
            pass
        if p.poll() is None:
            p.kill()
        p.wait(timeout=5)
    return forced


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
    sitl/flight/bench.py). Real time is not pinned: there both may have work at the same tick,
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


def _catch_stop_signals() -> dict | None:
    """SIGINT and SIGTERM raise :class:`Interrupted` (main thread only; elsewhere None)."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def raise_(signum, frame):
        # one stop per flight: a second signal (Ctrl-C to a campaign reaches its workers, and
        # the campaign runner then sends them SIGTERM) raising again inside the except block
        # skipped the stop's set-up and turned it into the slow end-of-flight path (measured)
        _ignore_stop_signals({signal.SIGINT: None, signal.SIGTERM: None})
        raise Interrupted(signum)
    return {s: signal.signal(s, raise_) for s in (signal.SIGINT, signal.SIGTERM)}


def _swallow(signum, frame) -> None:
    """A stop signal while stopping: nothing more to do. A Python handler rather than SIG_IGN:
    a signal caught just before the switch to SIG_IGN is reported by Python as "Signal 15
    ignored due to race condition" with a traceback (seen when a campaign stops)."""


def _ignore_stop_signals(handlers: dict | None) -> None:
    if handlers is not None:
        for s in handlers:
            signal.signal(s, _swallow)


def _restore_signals(handlers: dict | None) -> None:
    if handlers is not None:
        for s, h in handlers.items():
            signal.signal(s, h)


def _param_file_args(params: ControllerParams, out: Path) -> list[str]:
    """The autopilot child flies exactly the parameters resolved here, not only their kind:
    the changed ones go into ``out/params.parm`` (``NAME VALUE``, float64 repr: exact), which
    the child loads at start (``--param-file``; also where MAV_CMD_PREFLIGHT_STORAGE writes).
    So ``config.json`` records what flew."""
    from autopilot.ground_station import apply_param_file, format_param_file

    defaults = params.defaults()
    if params == defaults:
        return []
    text = format_param_file(params, defaults)
    if apply_param_file(defaults, text) != params:
        raise LaunchFailed("the controller parameters do not round-trip through a parameter file")
    path = out / "params.parm"
    path.write_text(text)
    return ["--param-file", str(path)]


def fly_two_process(sc: Scenario, params: ControllerParams, scenario_file: str | None,
                    out_dir: str | None, *, realtime: bool = False, speed: float = 1.0,
                    timeout_s: float = 10.0, pin_cpu: int | str | None = "auto",
                    nice: int | str | None = "auto",
                    extra_env: dict | None = None, child_args: list[str] | None = None,
                    autopilot_args: list[str] | None = None, progress: bool = False,
                    relay: dict | None = None, hil_signing: bool = True,
                    reraise: bool = True, link: str = "udp", baud: int = 921600,
                    usb_frame_ms: float = 0.0, stop_grace_s: float = STOP_GRACE_S,
                    stop_event=None, restart_autopilot: int | None = None,
                    kill_autopilot_at_s: float | None = None,
                    peer_timeout_s: float | None = None, autopilot_standby: bool = False,
                    replug_serial: tuple[float, float] | tuple[float, float, str] | None = None,
                    wait: str = "block", sched: str = "auto") -> tuple[dict, Path, int]:
    """Run both processes; returns (summary metrics, run dir, exit status).

    ``pin_cpu``: a CPU number, ``"auto"`` (lockstep: pin both to the idlest CPU; real time:
    not pinned) or None / ``"none"`` (left to the scheduler); see :func:`resolve_pin`. The
    choice is in the summary (``cpu_pinning``). ``nice``: niceness of every child, ``"auto"``
    (:func:`resolve_nice`) or None; what they got is in the summary (``process_priority``).
    ``wait``: lockstep's waiting policy, block, spin or auto (:func:`sitl.flight.wait_probe.resolve_wait`
    decides it with the placement; the summary's ``wait_policy`` and ``wait`` say what flew and why).

    ``sched``: the autopilot's scheduling, auto / fifo / nice (:func:`sitl.link.wait.resolve_sched`;
    what it got is the summary's ``process_scheduling``).

    ``child_args`` go to both children as given, ``autopilot_args`` to the autopilot only (e.g.
    ``--gcs URL``, ``--signing-key-file PATH``); ``$SAUCER_SITL_SIGNING_KEY`` reaches the
    autopilot only. One rerun recording for both takes ``--rerun MODE --recording-id ID`` in
    ``child_args`` (``scripts/fly.py`` generates the id). ``progress``: a progress bar from the children's stderr.
    ``relay``: options of ``saucer-sitl relay`` (e.g. ``{"drop": 0.05, "delay_ms": 5, "seed": 1}``)
    to put a fault-injecting relay between simulator and autopilot (its report joins the summary).
    ``hil_signing``: sign the HIL link with a fresh key (module docstring). SIGINT / SIGTERM
    (from the main thread) stop the flight; then :class:`Interrupted` is raised again once
    every child is reaped (a campaign stops submitting), or with ``reraise`` False the summary
    says what was flown (``summary["interrupted"]`` names the signal) and the status is 128 + it.
    ``link`` "pty": the HIL link is a serial line instead of UDP, two pseudo-terminals joined by
    ``saucer-sitl relay --pty`` with the wire time of ``baud`` (and ``usb_frame_ms``) emulated;
    each process opens its end as a serial device (:mod:`sitl.link.serial_link`; one peer, the
    other end of the line). Real time refuses a rate the line cannot carry
    (:func:`sitl.link.serial_link.check_serial_rate`, exit 2). ``stop_grace_s``: how long a stopped
    flight's children get to write what they flew before SIGKILL (0: killed at once, for a
    caller that discards a stopped flight's run directory, as a campaign does).
    ``stop_event`` (``is_set()``: a threading or multiprocessing Event): once set, the flight
    stops as on SIGTERM (a campaign's worker, which the runner does not signal).
    ``restart_autopilot``: an autopilot child that ends before the simulator is started again
    (same command line and HIL port, the flight's key through a new pipe) up to this many
    times, and one beyond them is left to the simulator's peer timeout; None: it stops the
    flight (:mod:`sitl.flight.restarts`). ``kill_autopilot_at_s``: fault injection, the first
    autopilot SIGKILLs itself at this simulated time (``autopilot --crash-at``).
    ``peer_timeout_s``: the real-time simulator's ``--peer-timeout``. ``autopilot_standby``
    (with restarts): the next life is started ahead as a warm spare (``autopilot
    --standby-fd``: imported, kernels loaded, warmed up) and told to fly when the last one dies,
    so the gap is the launcher's poll and the spare's socket, not a process start.
    ``replug_serial`` (at_s, down_s[, end]), ``link`` "pty": the relay unplugs the simulator's
    end (or with ``end`` "autopilot" the autopilot's, a flight controller's USB) at about
    ``at_s`` of the flight and plugs a new pty in ``down_s`` later (a USB replug); that end's
    device is then ``RUN_DIR/sim-serial`` (``RUN_DIR/autopilot-serial``), a symlink the relay
    keeps current.
    """
    if link not in ("udp", "pty"):
        raise ValueError(f"link {link!r}: udp or pty")
    if link == "pty" and realtime:
        from sitl.link.serial_link import check_serial_rate

        check_serial_rate(baud, sc.rate_hz, speed, signed=hil_signing)
    out = Path(out_dir) if out_dir else Path(tempfile.mkdtemp(prefix="saucer-run-"))
    out.mkdir(parents=True, exist_ok=True)
    port = free_udp_port()
    sim_port = free_udp_port()        # the simulator sends from here: the autopilot hears only it
    common = ["--rate", repr(sc.rate_hz), "--duration", repr(sc.duration_s)]
    if scenario_file:
        common += ["--scenario", scenario_file]
    py = [sys.executable, "-m", "scripts.cli"]
    # The HIL link of each child, decided before either command line is written: UDP (the
    # autopilot binds the port, the simulator sends to it, or to a relay between them) or a
    # serial line (two pseudo-terminals joined by a relay).
    ap_hil, sim_hil = f"udpin:127.0.0.1:{port}", f"udpout:127.0.0.1:{port}"
    relay_cmd = None
    pty_fds: list[int] = []     # the pty pairs' fds: masters to the relay, slaves held till the end
    ap_peer = sim_port
    relay_opts = [a for k, v in (relay or {}).items() for a in (f"--{k.replace('_', '-')}", str(v))]
    if link == "pty":
        from sitl.flight.relay import open_pty_pair

        (ma, sa, pa), (mb, sb, pb) = open_pty_pair(), open_pty_pair()
        pty_fds = [ma, sa, mb, sb]
        relay_cmd = py + ["relay", "--pty-fds", f"{ma},{mb}", "--baud", str(baud),
                          "--usb-frame-ms", repr(usb_frame_ms), "--jitter-order", "fifo",
                          "--report", str(out / "relay_report.json")] + relay_opts
        ap_hil, sim_hil = f"{pb},{baud}", f"{pa},{baud}"
        if replug_serial is not None:     # a stable name for the unplugged end, as /dev/serial/by-id/…
            at_s, down_s, *end = replug_serial
            board = end == ["autopilot"]
            link_path = out / ("autopilot-serial" if board else "sim-serial")
            link_path.unlink(missing_ok=True)
            link_path.symlink_to(pb if board else pa)
            relay_cmd += ["--replug-at", repr(at_s), "--replug-down", repr(down_s), "--replug-link", str(link_path),
                          "--replug-end", "autopilot" if board else "simulator"]
            if board:
                ap_hil = f"{link_path},{baud}"
            else:
                sim_hil = f"{link_path},{baud}"
        ap_peer = None                    # a serial line has one other end: each side binds it
    elif relay is not None:
        rport, ap_peer = free_udp_port(), free_udp_port()   # the relay's listen and upstream ports
        relay_cmd = py + ["relay", "--listen", f"127.0.0.1:{rport}", "--target", f"127.0.0.1:{port}",
                          "--upstream-port", str(ap_peer), "--report", str(out / "relay_report.json")] + relay_opts
        sim_hil = f"udpout:127.0.0.1:{rport}"
    ap_cmd = py + ["autopilot", "--hil", ap_hil, "--controller",
                   params.controller, "--out", str(out), "--idle-exit", "30"] + common
    sim_cmd = py + ["sim", "--hil", sim_hil, "--out", str(out),
                    "--timeout", repr(timeout_s), "--hil-local-port", str(sim_port)] + common
    ap_cmd += _param_file_args(params, out)
    ap_cmd += child_args or []
    sim_cmd += child_args or []
    ap_cmd += autopilot_args or []
    if ap_peer is not None:
        ap_cmd += ["--hil-peer", f"127.0.0.1:{ap_peer}"]   # the simulator's own peer is its udpout target
    if realtime:
        sim_cmd += ["--real-time", "--speed", repr(speed)]
        ap_cmd += ["--no-lockstep-flag"]
    if peer_timeout_s is not None:
        sim_cmd += ["--peer-timeout", repr(peer_timeout_s)]
    env = dict(os.environ, **(extra_env or {}))
    others_env = {k: v for k, v in env.items() if k != KEY_ENV}   # the signing key is the autopilot's only
    sizes = hil_step_bytes(hil_signing)
    plan = resolve_wait(wait, pin_cpu, realtime, (sizes["state"], sizes["controls"]), relayed=relay_cmd is not None)
    if plan.policy is Wait.SPIN:        # block is the children's default: their command lines stay
        sim_cmd += ["--wait", "spin"]
        ap_cmd += ["--wait", "spin"]
    # auto is fly's default: real time blocks without a word, a lockstep flight says what it chose
    if Wait(wait) is Wait.SPIN or (Wait(wait) is Wait.AUTO and not realtime):
        print(f"launcher: --wait {Wait(wait).value}: {plan.note}; {plan.pinning}", file=sys.stderr, flush=True)
    cpu, pinning = (plan.sim_cpu if plan.sim_cpu == plan.ap_cpu else None), plan.pinning
    fifo = resolve_sched(sched, realtime)   # taken once warmed up (a first run's compiles stay SCHED_OTHER)
    ap_cmd += ["--fifo", str(fifo["autopilot"])] if "autopilot" in fifo else []
    sim_cmd += ["--fifo", str(fifo["sim"])] if "sim" in fifo else []
    first_ap_cmd = ap_cmd + (["--crash-at", repr(kill_autopilot_at_s)] if kill_autopilot_at_s is not None else [])
    want_nice = resolve_nice(nice, realtime) if hasattr(os, "setpriority") else None
    can_pin = hasattr(os, "sched_setaffinity")

    key_hex = os.urandom(32).hex().encode() if hil_signing else None

    def pre_on(cpu_: int | None):
        def pre():  # runs in the child before exec
            _die_with_parent()
            if can_pin and cpu_ is not None:
                os.sched_setaffinity(0, {cpu_})
            if want_nice is not None:
                _set_nice(want_nice)
        return pre
    procs: list[subprocess.Popen] = []
    names: dict[int, str] = {}
    priority = "nice ?"
    status = 0
    interrupted: str | None = None
    early: subprocess.Popen | None = None
    killed: list[subprocess.Popen] = []   # children that died by a signal we did not send
    forced: list[subprocess.Popen] = []
    t0 = time.perf_counter()
    bar, followers = (Progress(sc.duration_s) if progress else None), []
    pipe = {"stderr": subprocess.PIPE, "text": True, "bufsize": 1} if bar else {}
    handlers = _catch_stop_signals()

    def start(name: str, cmd: list[str], env_: dict, signed: bool = True,
              keep_fds: tuple[int, ...] = (), cpu_: int | None = None) -> subprocess.Popen:
        fds: tuple[int, ...] = ()
        if name != "relay" and can_pin and cpu_ is not None:   # pinned once compiled: a first run's
            cmd, cpu_ = [*cmd, "--cpu", str(cpu_)], None         # two compiles on two CPUs, not one
        if key_hex is not None and signed:
            fds = (_key_pipe(key_hex),)
            cmd = [*cmd, "--hil-key-fd", str(fds[0])]
        try:
            p = subprocess.Popen(cmd, env=env_, preexec_fn=pre_on(cpu_), process_group=0, pass_fds=fds + keep_fds,
                                 **pipe)
        finally:
            for fd in fds:
                os.close(fd)
        procs.append(p)
        names[p.pid] = name
        return p
    # a first run: each process says what it compiles, once, and where the cache is
    lives = None
    if restart_autopilot is not None:
        from sitl.flight.restarts import AutopilotLives

        lives = AutopilotLives(out, restart_autopilot, autopilot_standby,
                               lambda name, fds=(): start(name, ap_cmd + (["--standby-fd", str(fds[0])] if fds else []),
                                                          env, keep_fds=fds, cpu_=plan.ap_cpu),
                               (lambda p: followers.append(follow_lines(p.stderr, bar))) if bar else None,
                               names, cold=numba_cache.is_cold())
    try:
        start("autopilot", first_ap_cmd, env, cpu_=plan.ap_cpu)
        if relay_cmd:
            start("relay", relay_cmd, others_env, signed=False, keep_fds=tuple(pty_fds[0::2]), cpu_=plan.sim_cpu)
            if replug_serial is not None:   # the relay's master of that end must be the only one: closing it unplugs
                os.close(pty_fds.pop(2 if replug_serial[2:] == ("autopilot",) else 0))
        sim = start("simulator", sim_cmd, others_env, cpu_=plan.sim_cpu)
        followers = [follow_lines(p.stderr, bar) for p in procs] if bar else []
        priority = _priority_note(want_nice, procs)
        while sim.poll() is None:
            if stop_event is not None and stop_event.is_set():
                raise Interrupted(signal.SIGTERM)
            early = next((p for p in procs if p is not sim and p.poll() is not None), None)
            if lives is not None and early is not None and lives.ended(early, procs, time.perf_counter() - t0):
                early = None   # an autopilot life or its spare ended: restarted, or left to the peer timeout
                continue
            if lives is not None:
                lives.poll()
            if early is not None:
                if early.returncode >= 0:   # killed by a signal: the stop's one line says so
                    print(f"launcher: {names[early.pid]} ended early ({exit_reason(early.returncode)}) while "
                          f"the simulator was still flying: stopping the flight", file=sys.stderr, flush=True)
                status = 1
                break
            time.sleep(0.02)
        if sim.returncode is not None and sim.returncode < 0:   # killed outright (OOM killer, kill -9)
            early = sim
            status = 1
        elif sim.returncode not in (0, None):
            print(f"launcher: simulator ended ({exit_reason(sim.returncode)})", file=sys.stderr, flush=True)
            status = 1
        killed = [p for p in procs if p.poll() is not None and p.returncode < 0]   # before we stop any
    except KeyboardInterrupt as exc:
        signum = exc.signum if isinstance(exc, Interrupted) else signal.SIGINT
        interrupted = signal.Signals(signum).name
        print(f"launcher: {interrupted}: stopping every process", file=sys.stderr, flush=True)
        status = 128 + signum
    finally:
        _ignore_stop_signals(handlers)     # a second Ctrl-C must not cut the clean-up short
        if lives is not None:
            lives.close()                  # end of file on the spare's go pipe: it exits 0
        try:
            if status != 0:
                forced = stop_children(procs, stop_grace_s)   # at once: nobody waits for the other side's timeout
            else:
                for p in reversed(procs):  # the flight is over: the autopilot writes what it flew
                    if p.poll() is None:
                        p.send_signal(signal.SIGTERM)
                forced = stop_children(procs, grace_s=30.0)
            # a child killed outright while the others were being stopped (kill -9 of both)
            killed += [p for p in procs if p not in killed and p not in forced and p.returncode is not None
                       and p.returncode < 0 and p.returncode != -signal.SIGTERM]
            for th in followers:
                th.join(timeout=5)
            for fd in pty_fds:
                os.close(fd)
            if bar:
                bar.close()
        finally:
            _restore_signals(handlers)
    wall = time.perf_counter() - t0
    config = {"scenario": sc, "controller": params, "scenario_file": scenario_file}
    if interrupted is not None or early is not None or rundir.missing_histories(out):
        summary = stopped_summary(out, sc, interrupted, early, names, wall, config, killed)
        if interrupted is not None and reraise:
            raise Interrupted(status - 128)
        return summary, out, status or 1
    _, simh = rundir.read_sim(out)
    if lives is not None and lives.lives:
        from sitl.flight.restarts import joined_autopilot

        aph, ap_t = joined_autopilot(out, lives.archived)
    else:
        _, aph, ap_t = rundir.read_autopilot(out)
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
                   controller=params.controller, rate_hz=sc.rate_hz, scenario=sc.name,
                   mode="realtime" if realtime else "lockstep", processes=2, sim_report=sim_report,
                   cpu_pinning=pinning, pinned_cpu=cpu, process_priority=priority, wait_policy=plan.policy.value,
                   wait=plan.report(Wait(wait)),
                   hil_signed=key_hex is not None, interrupted=interrupted)
    ap_report = out / "autopilot_report.json"
    if ap_report.exists():
        rep = json.loads(ap_report.read_text())
        if "sensor_health" in rep:
            (out / "failures.json").write_text(json.dumps(
                {"injected": sim_report.get("failures"), "detected": rep["sensor_health"]}, indent=2) + "\n")
        summary["autopilot_reply_latency_ms"] = rep.get("reply_latency_ms")
        summary["autopilot_superseded"] = rep.get("superseded")
        summary["process_scheduling"] = rep.get("scheduling")
        summary["sim_scheduling"] = sim_report.get("scheduling")
        summary["autopilot_link"] = rep.get("link")
    summary["link"] = {"kind": link} | ({"baud": baud, "usb_frame_ms": usb_frame_ms} if link == "pty" else {})
    if realtime:   # what the simulator flew through without its peer (sitl.peer_gaps)
        from sitl.flight.restarts import reconnections

        summary["peer_gaps"] = reconnections(sim_report.get("peer_gaps", []), simh[i_sim], aph[i_ap])
        summary["peer_gaps_open"] = [g for g in sim_report.get("peer_gaps", []) if g.get("open")]
        after = [g["max_abs_error_after_m"] for g in summary["peer_gaps"]]
        summary["max_abs_error_after_reconnect_m"] = max(after) if after else None
        if sim_report.get("error"):
            summary["sim_error"] = sim_report["error"]
    if restart_autopilot is not None:
        summary["autopilot_lives"] = lives.lives
    if (relay is not None or link == "pty") and (out / "relay_report.json").exists():
        summary["relay_report"] = json.loads((out / "relay_report.json").read_text())
    # every row paired (pair_rows keeps rows in order), both files consolidated by the children
    whole = (len(i_sim) == len(simh) and len(i_ap) == len(aph) and (out / rundir.SIM_FILE).is_file()
             and (out / rundir.AP_FILE).is_file() and not (lives and lives.lives))
    if whole:              # the children's files are the histories already: not written again
        rundir.write_facts(out, summary, config)
    else:
        if not realtime:   # lockstep: both histories row for row
            simh, aph, ap_t = simh[i_sim], aph[i_ap], None if ap_t is None else ap_t[i_ap]
        rundir.write(out, simh, aph, summary, config, ap_time_us=ap_t)
    if summary["diverged"] and status == 0:
        status = 1
    return summary, out, status
