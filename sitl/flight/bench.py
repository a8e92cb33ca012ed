"""Benchmarks, measured side by side in one run (the machine is shared and noisy).

    saucer-sitl bench                     in-process byte path vs compiled loop, per-step
                                          breakdown, two-process lockstep over UDP (fly's
                                          default, --wait auto's choice; pinned to one CPU,
                                          blocking; left to the scheduler; spinning on two
                                          CPUs) with each core's share, and the transport
                                          alone (ping-pong through both shells), the same way
    saucer-sitl bench --what udp --pin    also with both processes pinned to CPU 0
    saucer-sitl bench --what stream       the byte-stream receive path (serial links: parser,
                                          then the core) beside the UDP path (the core alone)
    saucer-sitl bench --what signing      two-process lockstep with the HIL link signed (fly's
                                          default) and unsigned, interleaved, and the cost of
                                          signing and verifying one frame

    saucer-sitl bench --what cache        the cores in memory with a hand-over's disturbance
                                          between two calls (sitl/flight/bench_cache.py)
    saucer-sitl bench --what floor        the floor: a C blocking UDP ping-pong of two processes
                                          (sitl/flight/bench_floor.py); with udp / transport,
                                          each figure over it

Each figure is the median of ``--repeat`` runs; ratios are taken within the same run.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import statistics
import sys
import tempfile
import time
import timeit
from pathlib import Path

import numpy as np

WHAT = ("floor", "inprocess", "breakdown", "stream", "udp", "signing", "acceptance", "transport", "telemetry", "laws",
        "cache")
#: CPU placements and waiting policies of the two processes compared side by side (name,
#: launcher ``pin_cpu``, ``wait``): fly's default (``--wait auto``: the faster of the two below
#: by a start-up ping-pong, sitl/flight/wait_probe.py), blocking with both on the idlest CPU,
#: left to the scheduler, and spinning on two CPUs.
PLACEMENTS = (("default (wait auto)", "auto", "auto"), ("block, one CPU", "auto", "block"),
              ("scheduler", None, "block"), ("spin, two CPUs", "auto", "spin"))
#: The name of fly's default among :data:`PLACEMENTS`.
DEFAULT_PLACEMENT = PLACEMENTS[0][0]


def bench_inprocess(sc, repeat: int) -> dict:
    from sitl.flight.in_process import fly, fly_compiled

    fly(dataclasses.replace(sc, duration_s=0.01))      # compile outside the timing
    fly_compiled(dataclasses.replace(sc, duration_s=0.01))
    frames, compiled = [], []
    for _ in range(repeat):                             # interleaved: same machine state
        frames.append(fly(sc).wall_seconds)
        compiled.append(fly_compiled(sc).wall_seconds)
    f, c = statistics.median(frames), statistics.median(compiled)
    return {"sim_seconds": sc.duration_s, "mavlink_frames_wall_s": f, "mavlink_frames_rtf": sc.duration_s / f,
            "compiled_wall_s": c, "compiled_rtf": sc.duration_s / c, "frames_over_compiled": f / c,
            "frames_us_per_step": f / sc.steps * 1e6}


def bench_breakdown(sc, n: int = 20000) -> dict:
    """Per-step cost of the byte path in memory, µs (median of 5 timeit runs).

    Parts, each timed as its own compiled call (so each carries a call's overhead): codec
    (frame and parse both messages, validation included), wire conversions, controller
    (estimator, law, guard), plant (one RK4 period, truth, sensing). As the cores run them:
    the two compiled decodes, the simulator's step kernel (actuators, plant, sensing, frame)
    and the autopilot's (measurement, command, law, guard, frame), and the Python glue of both
    cores around them (whole core step minus those four calls)."""
    from autopilot.controller import ControllerParams
    from autopilot.core import AutopilotCore
    from sitl.link import hil
    from sitl.simulator import SimulatorCore, sim_advance, sim_sense, sim_take_and_fly

    sim = SimulatorCore(sc)
    ap = AutopilotCore(ControllerParams(), sc)
    for _ in range(200):
        sim.receive(ap.receive(sim.state_frame()))
    frame = sim.state_frame()
    reply = ap.receive(frame)
    _, t_us, v = hil.decode_state(frame, hil.SIM_SYSID, hil.SIM_COMPID)
    _, _, c = hil.decode_controls(reply, hil.AUTOPILOT_SYSID, hil.AUTOPILOT_COMPID)
    fields = sim_sense(sim.t_us, sim.x, sim.u, sim.p, sim.w, sim.pn, sim.geo)
    m = hil.state_measurement(v)
    row, buf = np.zeros(sim.history.shape[1]), np.empty(hil.FRAME_MAX, np.uint8)
    x, u, s_est, s_ctrl = sim.x.copy(), sim.u.copy(), ap.s_est.copy(), ap.s_ctrl.copy()

    def t(fn) -> float:
        return statistics.median(timeit.repeat(fn, number=n, repeat=5)) / n * 1e6

    dec = (t(lambda: hil.decode_state(frame, hil.SIM_SYSID, hil.SIM_COMPID))
           + t(lambda: hil.decode_controls(reply, hil.AUTOPILOT_SYSID, hil.AUTOPILOT_COMPID)))
    codec = dec + (t(lambda: hil.state_frame_into(buf, fields, 0, 1, 200))
                   + t(lambda: hil.controls_frame_into(buf, t_us, c, 160, 1, 0, 1, 1)))
    conv = (t(lambda: hil.state_measurement(v))
            + t(lambda: hil.controls_to_actuators(c, sim.cmap)))
    guarded_compute, autopilot_step = ap.law.kernels.guarded_compute, ap.law.kernels.autopilot_step
    controller = t(lambda: guarded_compute(ap.pc, ap.s_est, ap.s_ctrl, m, 450.0, ap.u_fixed,
                                           ap.cmap, ap.period_s, ap._ring, 0, 0))
    plant = (t(lambda: sim_advance(sim.t_us, sim.x, sim.u, sim.p, sim.w, sim.pn, sim.period_us, sim.h_max_s))
             + t(lambda: sim_sense(sim.t_us, sim.x, sim.u, sim.p, sim.w, sim.pn, sim.geo)))
    ids = sim._ids.copy()            # [k, sysid, compid, flags] and the signing words (no key)
    copies = t(lambda: (x.copy(), s_est.copy(), s_ctrl.copy()))
    sim_kernel = t(lambda: sim_take_and_fly(x.copy(), u, c, sim.cmap, sim.p, sim.w, sim.pn, sim.geo,
                                            sim.period_us, sim.h_max_s, row, buf, ids)) - copies / 3
    ap_kernel = t(lambda: autopilot_step(ap.pc, s_est.copy(), s_ctrl.copy(), v, 0.3, ap.cmds, ap.h0,
                                         math.nan, ap.u_fixed, ap.cmap, ap.period_s, buf, t_us, 0,
                                         ap._wire, ap._ring, 0, 0)) - copies * 2 / 3
    long = dataclasses.replace(sc, duration_s=max(sc.duration_s, 10 * n * sc.period_us * 1e-6))
    sim2, ap2 = SimulatorCore(long), AutopilotCore(ControllerParams(), long)
    whole = t(lambda: sim2.receive(ap2.receive(sim2.state_frame())))
    return {"codec_us": codec, "wire_conversions_us": conv, "controller_us": controller, "plant_us": plant,
            "decode_x2_us": dec, "sim_kernel_us": sim_kernel, "autopilot_kernel_us": ap_kernel,
            "glue_us": whole - dec - sim_kernel - ap_kernel, "cores_step_us": whole}


def _python_twin(params):
    """``params`` flying its law's plain-Python twin (the numba functions' ``py_func``)."""
    import autopilot.law as al

    law = params.flying_law()
    twin = dataclasses.replace(law, name=f"{law.name} (plain Python)", step=law.step.py_func,
                               init=getattr(law.init, "py_func", law.init))
    al._LOADED[twin.name] = twin
    return dataclasses.replace(params, custom=twin.name, gains=params.gains if params.custom else None,
                               fly_custom=True) if params.custom else None


def bench_laws(sc, laws: list[str], repeat: int, n: int = 5000) -> dict:
    """Per-step cost [µs] of each law's compiled control step (:mod:`autopilot.kernels`:
    measurement to framed reply, estimator, reference, law and guard) beside the paper law's,
    and of a law of one's own as plain Python (its numba functions' ``py_func``): the best of
    ``repeat`` rounds (the laws interleaved within each) of ``n`` calls, after 300 steps of the
    scenario (so every block is initialised), as the core calls it."""
    from autopilot.controller import ControllerParams
    from autopilot.core import AutopilotCore
    from sitl.link import hil
    from sitl.simulator import SimulatorCore

    cases = {"eso": ControllerParams()}
    for name in laws:
        cases[name] = ControllerParams.for_controller(name)
        twin = _python_twin(cases[name]) if cases[name].flying_law().compiled else None
        if twin is not None:
            cases[twin.controller] = twin
    calls = {}
    for name, params in cases.items():
        sim, ap = SimulatorCore(sc), AutopilotCore(params, sc)
        for _ in range(300):
            sim.receive(ap.receive(sim.state_frame()))
        _, t_us, v = hil.decode_state(sim.state_frame(), hil.SIM_SYSID, hil.SIM_COMPID)
        k, buf, s_est, s_ctrl = ap.law.kernels, np.empty(hil.FRAME_MAX, np.uint8), ap.s_est.copy(), ap.s_ctrl.copy()
        calls[name] = (lambda k=k, ap=ap, buf=buf, s_est=s_est, s_ctrl=s_ctrl, t_us=t_us, v=v: k.autopilot_step(
            ap.pc, s_est, s_ctrl, v, 0.3, ap.cmds, ap.h0, math.nan, ap.u_fixed, ap.cmap, ap.period_s, buf, t_us,
            0, ap._wire, ap._ring, 0, 0))
    best = {name: math.inf for name in calls}
    for _ in range(repeat):
        for name, fn in calls.items():
            m = n // 20 if "plain Python" in name else n
            best[name] = min(best[name], timeit.timeit(fn, number=m) / m * 1e6)
    return {name: {"step_us": us, "over_eso": us / best["eso"]} for name, us in best.items()}


def bench_stream(sc, repeat: int, steps: int = 5000) -> dict:
    """Per-frame cost of the byte-stream receive path (:class:`sitl.link.stream.StreamParser`, then
    the core) beside the UDP path (the core's receive alone), in memory, interleaved runs.

    The traffic is a lockstep flight's own frames (HIL_STATE 68 bytes, HIL_ACTUATOR_CONTROLS
    93). Parser alone: one frame per read (a datagram-like read), 16-byte reads (a USB serial
    driver's chunks at low load) and one read of the whole flight. Core: the autopilot's
    receive of each new state (the UDP path's receive, law step included). Loop: both cores
    exchanging the frames per step, as :func:`sitl.flight.in_process.fly`, directly and through one
    parser per direction; the difference is the stream path's cost of the step's two frames."""
    from autopilot.controller import ControllerParams
    from autopilot.core import AutopilotCore
    from sitl.link.stream import StreamParser
    from sitl.simulator import SimulatorCore

    sc = dataclasses.replace(sc, duration_s=steps * sc.period_us * 1e-6)
    sim, ap = SimulatorCore(sc), AutopilotCore(ControllerParams(), sc)
    states, replies = [], []
    while not sim.done:
        states.append(sim.state_frame())
        replies.append(ap.receive(states[-1]))
        sim.receive(replies[-1])
    frames = [f for pair in zip(states, replies, strict=True) for f in pair]
    wire = b"".join(frames)
    chunks16 = [wire[i:i + 16] for i in range(0, len(wire), 16)]
    n = len(frames)

    def parse(reads) -> float:
        p = StreamParser()
        t0 = time.perf_counter()
        got = sum(len(p.feed(r)) for r in reads)
        dt = time.perf_counter() - t0
        assert got == n, "the stream parser lost frames of a clean flight"
        return dt / n * 1e6

    def core() -> float:
        a = AutopilotCore(ControllerParams(), sc)
        t0 = time.perf_counter()
        for f in states:
            a.receive(f)
        return (time.perf_counter() - t0) / len(states) * 1e6

    def loop(stream: bool) -> float:
        s, a = SimulatorCore(sc), AutopilotCore(ControllerParams(), sc)
        pa, ps = StreamParser(), StreamParser()
        t0 = time.perf_counter()
        if stream:
            while not s.done:
                for g in pa.feed(s.state_frame()):
                    r = a.receive(g)
                for g in ps.feed(r):
                    s.receive(g)
        else:
            while not s.done:
                s.receive(a.receive(s.state_frame()))
        return (time.perf_counter() - t0) / s.k * 1e6

    StreamParser().feed(wire[:200])                      # compile outside the timing
    runs = {k: [] for k in ("frame_reads", "reads_16_bytes", "one_read", "core_receive", "loop_udp", "loop_stream")}
    for _ in range(repeat):                              # interleaved: same machine state
        runs["frame_reads"].append(parse(frames))
        runs["reads_16_bytes"].append(parse(chunks16))
        runs["one_read"].append(parse([wire]))
        runs["core_receive"].append(core())
        runs["loop_udp"].append(loop(False))
        runs["loop_stream"].append(loop(True))
    r = {f"{k}_us": statistics.median(v) for k, v in runs.items()}
    r["parser_over_core_receive"] = r["frame_reads_us"] / r["core_receive_us"]
    r["loop_stream_over_udp"] = r["loop_stream_us"] / r["loop_udp_us"]
    r["frames"] = n
    return r


def bench_udp(sc, repeat: int, placements) -> dict:
    """Lockstep flights through the two real processes (``saucer-sitl fly``'s launcher), per
    CPU placement. Each process times its core (receive + state_frame, resp. receive); the
    rest of the wall time per step is shell, transport and scheduling."""
    import json

    from autopilot.controller import ControllerParams
    from sitl.flight.launcher import fly_two_process

    runs = {name: [] for name, *_ in placements}
    for _ in range(repeat):                             # interleaved: same machine state
        for name, pin, wait in placements:
            with tempfile.TemporaryDirectory() as d:
                summary, _, status = fly_two_process(sc, ControllerParams(), None, d, pin_cpu=pin, wait=wait)
                ap_rep = json.loads((Path(d) / "autopilot_report.json").read_text())
            if status != 0:
                raise RuntimeError(f"two-process run failed ({name})")
            runs[name].append((summary["wall_seconds"], summary["sim_report"]["core_seconds"],
                               ap_rep["core_seconds"], summary["cpu_pinning"], summary["wait_policy"],
                               summary["wait"]["cpus"]))
    out = {}
    for name, rs in runs.items():
        walls, sim_core, ap_core, pinnings, policies, cpus = zip(*rs, strict=True)
        w = statistics.median(walls)
        us = 1e6 / sc.steps
        sc_us, ac_us = statistics.median(sim_core) * us, statistics.median(ap_core) * us
        out[name] = {"wall_s": w, "rtf": sc.duration_s / w, "steps_per_s": sc.steps / w,
                     "us_per_step": w * us, "sim_core_us": sc_us, "autopilot_core_us": ac_us,
                     "shell_transport_us": w * us - sc_us - ac_us, "placement": pinnings[-1],
                     "wait_policy": "/".join(sorted(set(policies))),
                     "floor_placement": floor_placement(cpus[-1], policies[-1])}
    return out


def floor_placement(cpus: dict, policy: str = "block") -> str:
    """The floor's placement (sitl/flight/bench_floor.py) a two-process run is compared with:
    both on one CPU, one on each of two (blocking, or both spinning), or the scheduler's."""
    a, b = cpus["simulator"], cpus["autopilot"]
    if a is None or b is None:
        return "scheduler"
    return "one CPU" if a == b else ("two CPUs, spin" if policy == "spin" else "two CPUs")


def bench_signing(sc, repeat: int, n: int = 20000) -> dict:
    """Signed vs unsigned HIL link: lockstep flights through the two real processes
    (default placement), 2 × repeat − 1 adjacent pairs (:func:`sitl.flight.bench_acceptance.rounds`;
    the order alternated), signed over unsigned wall the median of the pairs' ratios (the same
    command's flights differ by up to 2x from one launch to the next, against the few µs a step
    signing costs); and per frame [µs], what a side adds for one frame it
    sends and one it receives. Sending: the step kernel signs the frame it framed
    (:func:`sitl.link.sign_kernel.seal_into`, timed here through its dispatcher: in the
    processes it runs inside the step's compiled call, without one), then
    :meth:`sitl.link.hil_link.HilLinkGuard.seal` passes it on (``guard_seal``: is it newer
    than what was sent); a frame sent again, or framed in Python, is filled by the guard
    (``fill``, one hash from Python). Receiving: ``accept`` of a guard attached to its core
    (peer, then signature and stream in one compiled call:
    :func:`sitl.link.sign_kernel.verify_frame`; the frame goes to the signed core as it came)
    and, for comparison, of one checking in Python (:meth:`sitl.link.signing.Signing.check`),
    against ``accept`` unsigned (peer only)."""
    import json
    import os

    from autopilot.controller import ControllerParams
    from sitl.flight.bench_acceptance import rounds
    from sitl.flight.launcher import fly_two_process
    from sitl.flight.wait_probe import resolve_wait
    from sitl.link import hil, sign_kernel
    from sitl.link.hil_link import HilLinkGuard
    from sitl.link.serial_link import hil_step_bytes
    from sitl.link.signing import Signing

    state, _ = _wire_frames()
    room = hil.encode_hil_state(hil.decode(state).fields, 0, hil.SIM_SYSID, hil.SIM_COMPID, hil.IFLAG_SIGNED)
    peer = ("127.0.0.1", 9)
    key = os.urandom(32)
    tx, rx = HilLinkGuard(peer, Signing(key), signed_core=True), HilLinkGuard(peer, Signing(key), signed_core=True)
    plain = HilLinkGuard(peer)

    def t(fn) -> float:
        return statistics.median(timeit.repeat(fn, number=n, repeat=5)) / n * 1e6

    seal_us = t(lambda: tx.seal(room, 0.0))          # the guard's fill (no core attached)
    words = np.concatenate([np.zeros(4, np.int64), sign_kernel.sig_words(key, 0)])
    buf = np.frombuffer(room, np.uint8).copy()
    kernel_us = t(lambda: sign_kernel.seal_into(buf, buf.size, words))
    frames = []
    for _ in range(5 * n + 10):                        # kernel-signed, each newer than the last
        sign_kernel.seal_into(buf, buf.size, words)
        frames.append(buf.tobytes())
    attached = HilLinkGuard(peer, Signing(key), signed_core=True)
    attached.attach_core(np.zeros(sign_kernel.SIG_WORDS, np.int64))
    fresh = iter(frames)
    guard_seal_us = t(lambda: attached.seal(next(fresh), 0.0))
    sealed = [tx.seal(room, 0.0) for _ in range(5 * n + 10)]   # fresh timestamps: none is a replay
    it = iter(sealed)
    accept_us = t(lambda: rx.accept(next(it), peer, 0.0))
    checker = HilLinkGuard(peer, Signing(key), signed_core=True)     # attached: the compiled check
    checker.attach_core(np.zeros(sign_kernel.SIG_WORDS, np.int64))
    it = iter(sealed)
    checker.accept(next(it), peer, 0.0)                # the first frame of a stream: in Python
    check_us = t(lambda: checker.accept(next(it), peer, 0.0))
    plain_us = t(lambda: plain.accept(state, peer, 0.0))
    runs: dict[str, list] = {"signed": [], "unsigned": []}
    # fly's default placement, chosen once (--wait auto's probe) so both fly the same policy
    sizes = hil_step_bytes(True)
    policy = resolve_wait("auto", "auto", False, (sizes["state"], sizes["controls"])).policy.value
    for i in range(rounds(repeat)):                     # adjacent pairs, the order alternated
        for name in (("signed", "unsigned") if i % 2 == 0 else ("unsigned", "signed")):
            with tempfile.TemporaryDirectory() as d:
                summary, _, status = fly_two_process(sc, ControllerParams(), None, d, hil_signing=name == "signed",
                                                     wait=policy)
                ap_rep = json.loads((Path(d) / "autopilot_report.json").read_text())
            if status != 0 or ap_rep["hil_link"]["signed"] != (name == "signed"):
                raise RuntimeError(f"two-process run failed ({name})")
            runs[name].append(summary["wall_seconds"])
    ratios = sorted(a / b for a, b in zip(runs["signed"], runs["unsigned"], strict=True))
    out = {"wait_policy": policy, "sha_ni": sign_kernel.HAS_SHA_NI, "kernel_seal_us_per_frame": kernel_us,
           "guard_seal_us_per_frame": guard_seal_us, "fill_us_per_frame": seal_us,
           "accept_signed_us_per_frame": check_us, "accept_signed_python_us_per_frame": accept_us,
           "accept_unsigned_us_per_frame": plain_us,
           # two frames a step, each signed in its kernel, passed by its guard and accepted
           "added_us_per_step": 2 * (kernel_us + guard_seal_us + check_us - plain_us)}
    for name, walls in runs.items():
        w = statistics.median(walls)
        out[name] = {"wall_s": w, "rtf": sc.duration_s / w, "us_per_step": w / sc.steps * 1e6}
    out["signed_over_unsigned_wall"] = statistics.median(ratios)
    out["pair_ratios"] = ratios
    out["signed_over_unsigned_median_walls"] = out["signed"]["wall_s"] / out["unsigned"]["wall_s"]
    return out


# ------------------------------------------------------------- transport alone (ping-pong)

def _echo_sim_core(frame: bytes, steps: int):
    """A SimulatorCore for the real SimulatorShell that does no work: it sends ``frame`` each
    step and takes any datagram as the reply. A subclass, so every attribute the shell reads
    (counters, reports, protocol) is the real core's and cannot drift from it."""
    from sitl.scenario import load
    from sitl.simulator import SimulatorCore

    class EchoSimCore(SimulatorCore):
        def state_frame(self) -> bytes:
            return frame

        def frames(self) -> list[bytes]:
            return [frame]

        def receive(self, data: bytes, now: float | None = None) -> None:
            self.k += 1
            self.replies += 1
            self._send_due = not self.done      # the next "state" goes out (the core's shape)

    sc = load()
    return EchoSimCore(dataclasses.replace(sc, duration_s=steps * sc.period_us * 1e-6))


class _EchoAutopilotCore:
    """Stands in for AutopilotCore in the real AutopilotShell: answers every datagram."""

    def __init__(self, reply: bytes) -> None:
        from autopilot.controller import ControllerParams

        self.reply, self.params, self.period_us, self.last_drop = reply, ControllerParams(), 1000, None
        self.last_time_usec = -1     # the shell's progress line reads it (never due here)
        # the reader asks after each reply (TIMESYNC in real time): without it every reply raised
        # AttributeError after its sendto, and the loop logged a traceback per round trip (~0.5 ms
        # of each round trip, measured: 590 -> 95 µs at load 7)
        self.lockstep = True

    def receive(self, data: bytes, now=None) -> bytes:
        return self.reply

    def handle_timer(self, now):
        return None

    def pop_events(self) -> list:
        return []


def _wire_frames() -> tuple[bytes, bytes]:
    """A HIL_STATE and a HIL_ACTUATOR_CONTROLS of the sizes a flight sends (68 and 93 bytes)."""
    from sitl.link import hil

    state = (5_000_000, 0.0, 0.03, 0.0, 0.0, 0.01, 0.0, 473977420, 85455940, 400_000, 3000, 0, -10,
             -20, 0, -1000)
    controls = [-0.02, 0.0, 0.0, 0.5] + [0.0] * 12
    return (hil.encode_hil_state(state, 0, hil.SIM_SYSID, hil.SIM_COMPID),
            hil.encode_hil_actuator_controls(5_000_000, controls, hil.MODE_ARMED_HIL, hil.FLAG_LOCKSTEP,
                                             0, hil.AUTOPILOT_SYSID, hil.AUTOPILOT_COMPID))


def pingpong_child(role: str, port: int, steps: int, wait: str = "block") -> None:
    """One side of the transport ping-pong: the real process shell around an echo core."""
    import asyncio

    from sitl.link import endpoints
    from sitl.link.wait import Wait

    endpoints.install_event_loop_policy()
    state, reply = _wire_frames()
    if role == "sim":
        from sitl.process import SimulatorShell

        shell = SimulatorShell(_echo_sim_core(state, steps), endpoints.parse(f"udpout:127.0.0.1:{port}"),
                               timeout_s=10.0, progress_s=1e9, wait=Wait(wait))
        asyncio.run(shell.run())
        print(f"{shell.wall_s!r}", flush=True)
    else:
        from autopilot.process import AutopilotShell

        shell = AutopilotShell(_EchoAutopilotCore(reply), endpoints.parse(f"udpin:127.0.0.1:{port}"), wait=Wait(wait))
        asyncio.run(shell.run())


def bench_transport(steps: int, repeat: int, placements) -> dict:
    """µs per lockstep round trip through both process shells with echo cores: the share of
    a UDP step that is transport, event loop and shell code, measured on its own."""
    import os
    import signal
    import subprocess

    from sitl.flight.launcher import free_udp_port
    from sitl.flight.wait_probe import resolve_wait

    state, reply = _wire_frames()
    runs = {name: [] for name, *_ in placements}
    for _ in range(repeat):                             # interleaved: same machine state
        for name, pin, wait in placements:
            plan = resolve_wait(wait, pin, False, (len(state), len(reply)))
            pinning = plan.pinning

            def pre_on(c):
                return (lambda: os.sched_setaffinity(0, {c})) if c is not None else None
            port = free_udp_port()
            code = ("import sys; from sitl.flight.bench import pingpong_child; "
                    "pingpong_child(sys.argv[1], {}, {}, {!r})")
            ap_err = tempfile.TemporaryFile()
            ap = subprocess.Popen([sys.executable, "-c", code.format(port, steps, plan.policy.value), "autopilot"],
                                  stderr=ap_err, preexec_fn=pre_on(plan.ap_cpu))
            try:
                r = subprocess.run([sys.executable, "-c", code.format(port, steps, plan.policy.value), "sim"],
                                   capture_output=True, text=True, preexec_fn=pre_on(plan.sim_cpu), timeout=120)
            finally:
                ap.send_signal(signal.SIGTERM)
                ap.wait(timeout=30)
                ap_err.seek(0)
                ap_log = ap_err.read().decode(errors="replace")
                ap_err.close()
            if r.returncode != 0:
                raise RuntimeError(f"ping-pong failed ({name}): {r.stderr[-500:]}")
            if "Traceback" in ap_log or "Traceback" in r.stderr:   # a stand-in core drifted from the shell
                raise RuntimeError(f"ping-pong raised in a shell ({name}): {(ap_log + r.stderr)[-800:]}")
            runs[name].append((float(r.stdout.strip().splitlines()[-1]), pinning, plan))
    out = {}
    for name, rs in runs.items():
        walls, pinnings, plans = zip(*rs, strict=True)
        w = statistics.median(walls)
        out[name] = {"us_per_round_trip": w / steps * 1e6, "round_trips_per_s": steps / w, "placement": pinnings[-1],
                     "wait_policy": "/".join(sorted({p.policy.value for p in plans})),
                     "floor_placement": floor_placement({"simulator": plans[-1].sim_cpu,
                                                         "autopilot": plans[-1].ap_cpu}, plans[-1].policy.value)}
    return out


def bench_telemetry(sc, repeat: int) -> dict:
    from sitl.flight.in_process import fly
    from telemetry import rerun_stream

    off, on = [], []
    with tempfile.TemporaryDirectory() as d:
        opts = argparse.Namespace(rerun="save", rrd=f"{d}/bench.rrd", recording_id="bench")
        for _ in range(repeat):
            off.append(fly(sc).wall_seconds)
            on.append(fly(sc, sim_taps=rerun_stream.taps_factory("sim", opts),
                          ap_taps=rerun_stream.taps_factory("autopilot", opts)).wall_seconds)
    a, b = statistics.median(off), statistics.median(on)
    return {"off_rtf": sc.duration_s / a, "on_rtf": sc.duration_s / b, "on_over_off_wall": b / a}


