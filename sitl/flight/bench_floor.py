"""The C floor of a lockstep step: a blocking UDP ping-pong of two processes, measured in the
same ``saucer-sitl bench`` run as the figures it is the floor of (issue 20).

Two processes (``fork``), two loopback UDP sockets connected to each other; the parent sends a
frame of the simulator's size and blocks in ``recv`` for a frame of the autopilot's size, which
the child sends as soon as its blocking ``recv`` returns: one lockstep hand-over each way with
nothing else, what a step of ``saucer-sitl fly`` cannot beat. Compiled at bench time with the
system's C compiler (``cc -O2``, a few milliseconds); without one, the same ping-pong in Python
(``os.fork`` and blocking ``socket.recv``), whose interpreter cost per round trip is then part
of the floor (``"kind": "python"`` in the result: ~4 µs more per round trip here, measured
beside the C one).

Placements, side by side: both processes on one CPU (what ``fly`` does in lockstep, ``--pin-cpu
auto``), one on each of two CPUs (when two may be used), and left to the scheduler.
"""

from __future__ import annotations

import os
import shutil
import socket
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

C_SOURCE = r"""
#define _GNU_SOURCE
#include <arpa/inet.h>
#include <errno.h>
#include <sched.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

static int flags;   /* MSG_DONTWAIT: spin on the socket instead of blocking in recv */

static ssize_t rx(int fd, char *buf, size_t len) {
    ssize_t r;
    while ((r = recv(fd, buf, len, flags)) < 0 && errno == EAGAIN) {}
    return r;
}

static void pin(int cpu) {
    if (cpu < 0) return;
    cpu_set_t s; CPU_ZERO(&s); CPU_SET(cpu, &s);
    sched_setaffinity(0, sizeof s, &s);
}

int main(int argc, char **argv) {
    if (argc != 7) { fprintf(stderr, "usage: floor N SIZE_AB SIZE_BA CPU_A CPU_B SPIN\n"); return 2; }
    long n = atol(argv[1]); int sab = atoi(argv[2]), sba = atoi(argv[3]);
    int ca = atoi(argv[4]), cb = atoi(argv[5]);
    flags = atoi(argv[6]) ? MSG_DONTWAIT : 0;
    int a = socket(AF_INET, SOCK_DGRAM, 0), b = socket(AF_INET, SOCK_DGRAM, 0);
    struct sockaddr_in sa = {0}, sb = {0}; socklen_t l = sizeof sa;
    sa.sin_family = sb.sin_family = AF_INET;
    sa.sin_addr.s_addr = sb.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    if (bind(a, (struct sockaddr *)&sa, sizeof sa) || bind(b, (struct sockaddr *)&sb, sizeof sb)) return 1;
    getsockname(a, (struct sockaddr *)&sa, &l); l = sizeof sb; getsockname(b, (struct sockaddr *)&sb, &l);
    if (connect(a, (struct sockaddr *)&sb, sizeof sb) || connect(b, (struct sockaddr *)&sa, sizeof sa)) return 1;
    char buf[2048]; memset(buf, 0x55, sizeof buf);
    pid_t pid = fork();
    if (pid == 0) {
        pin(cb);
        for (long i = 0; i < n; i++) { if (rx(b, buf, sizeof buf) < 0) _exit(1); send(b, buf, sba, 0); }
        _exit(0);
    }
    pin(ca);
    for (int i = 0; i < 1000; i++) { send(a, buf, sab, 0); rx(a, buf, sizeof buf); }   /* warm */
    struct timespec t0, t1; clock_gettime(CLOCK_MONOTONIC, &t0);
    for (long i = 0; i < n - 1000; i++) { send(a, buf, sab, 0); if (rx(a, buf, sizeof buf) < 0) return 1; }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    int st; waitpid(pid, &st, 0);
    printf("%.9f\n", (t1.tv_sec - t0.tv_sec) + 1e-9 * (t1.tv_nsec - t0.tv_nsec));
    return 0;
}
"""

WARM = 1000


def compile_floor(workdir: Path) -> Path | None:
    """The C ping-pong built in ``workdir`` (None without a C compiler, or if it fails)."""
    cc = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if cc is None:
        return None
    src, exe = workdir / "floor.c", workdir / "floor"
    src.write_text(C_SOURCE)
    r = subprocess.run([cc, "-O2", "-o", str(exe), str(src)], capture_output=True, text=True, timeout=60)
    return exe if r.returncode == 0 and exe.exists() else None


def _python_pingpong(n: int, size_ab: int, size_ba: int, cpu_a: int, cpu_b: int) -> float:
    """The same ping-pong in Python: wall seconds for ``n - WARM`` round trips."""
    a, b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    a.bind(("127.0.0.1", 0))
    b.bind(("127.0.0.1", 0))
    a.connect(b.getsockname())
    b.connect(a.getsockname())
    pa, pb = b"\x55" * size_ab, b"\x55" * size_ba
    pid = os.fork()
    if pid == 0:                                     # pragma: no cover - the child
        try:
            if cpu_b >= 0:
                os.sched_setaffinity(0, {cpu_b})
            for _ in range(n):
                b.recv(2048)
                b.send(pb)
        finally:
            os._exit(0)
    try:
        old = os.sched_getaffinity(0)
        if cpu_a >= 0:
            os.sched_setaffinity(0, {cpu_a})
        for _ in range(WARM):
            a.send(pa)
            a.recv(2048)
        t0 = time.perf_counter()
        for _ in range(n - WARM):
            a.send(pa)
            a.recv(2048)
        w = time.perf_counter() - t0
        os.sched_setaffinity(0, old)
    finally:
        os.waitpid(pid, 0)
        a.close()
        b.close()
    return w


def placements() -> list[tuple[str, int, int]]:
    """(name, parent CPU, child CPU) compared, -1 = not pinned; "spin" in a name: both poll
    a non-blocking socket instead of blocking (``--wait spin``'s floor; C only)."""
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    out = [("one CPU", cpus[0], cpus[0])] if cpus else []
    if len(cpus) >= 2:
        out += [("two CPUs", cpus[0], cpus[1]), ("two CPUs, spin", cpus[0], cpus[1])]
    return out + [("scheduler", -1, -1)]


def bench_floor(size_ab: int, size_ba: int, repeat: int, n: int = 50_000, python_too: bool = False) -> dict:
    """Round trips per second and µs per round trip of the blocking UDP ping-pong, per
    placement, median of ``repeat`` interleaved runs. ``size_ab``/``size_ba``: the frames'
    sizes [bytes] (the simulator's state frame, the autopilot's reply)."""
    with tempfile.TemporaryDirectory() as d:
        exe = compile_floor(Path(d))
        kinds = (["c"] if exe is not None else []) + (["python"] if exe is None or python_too else [])
        runs: dict[tuple[str, str], list[float]] = {}
        for _ in range(repeat):
            for kind in kinds:
                for name, ca, cb in placements():
                    if kind == "python" and "spin" in name:
                        continue
                    if kind == "c":
                        r = subprocess.run([str(exe), str(n), str(size_ab), str(size_ba), str(ca), str(cb),
                                            str(int("spin" in name))],
                                           capture_output=True, text=True, timeout=120)
                        if r.returncode != 0:
                            raise RuntimeError(f"C floor failed ({name}): {r.stderr[-300:]}")
                        w = float(r.stdout.strip())
                    else:
                        w = _python_pingpong(n, size_ab, size_ba, ca, cb)
                    runs.setdefault((kind, name), []).append(w)
    out: dict = {"frame_bytes": [size_ab, size_ba], "round_trips": n - WARM}
    for (kind, name), ws in runs.items():
        w = statistics.median(ws)
        out.setdefault(kind, {})[name] = {"us_per_round_trip": w / (n - WARM) * 1e6,
                                          "round_trips_per_s": (n - WARM) / w}
    out["kind"] = "c" if "c" in out else "python"
    return out


__all__ = ["bench_floor", "compile_floor", "placements", "C_SOURCE"]
