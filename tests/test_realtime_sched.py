"""The processes' scheduling (issue 20 item 3, ``fly --sched``): a real-time flight's
autopilot and simulator run SCHED_FIFO once warmed up when the kernel permits it (and say
what they got when not), the simulator then waking on a timerfd; lockstep never does, and a
FIFO process that stops blocking is dropped back to SCHED_OTHER by its watchdog. Behaviour
only: what the scheduling does to the reply latency is measured by ``tests/reply_latency.py``
(docs/real-time.md)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import cli

from sitl.link.wait import FIFO_PRIORITY

pytestmark = pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux scheduling policies")


def fifo_permitted() -> bool:
    """Whether this machine lets a process of ours take SCHED_FIFO (root or CAP_SYS_NICE, and an
    RT budget): asked of a child, so that this process keeps its policy."""
    probe = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"
    return subprocess.run([sys.executable, "-c", probe], capture_output=True, timeout=30).returncode == 0


def children(pid: int) -> list[int]:
    """Every descendant of ``pid`` (``/proc/*/task/*/children``)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        try:
            tasks = os.listdir(f"/proc/{p}/task")
        except OSError:
            continue
        for t in tasks:
            try:
                kids = [int(k) for k in Path(f"/proc/{p}/task/{t}/children").read_text().split()]
            except OSError:
                continue
            out += kids
            todo += kids
    return out


def policies_while_running(fly: subprocess.Popen) -> dict[str, set[int]]:
    """Poll the scheduling policy of the flight's autopilot and simulator until it ends:
    {"autopilot": {policies seen}, "sim": {...}}."""
    seen: dict[str, set[int]] = {"autopilot": set(), "sim": set()}
    while fly.poll() is None:
        for pid in children(fly.pid):
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
                role = next((r for r in seen if r.encode() in cmd), None)
                if role is not None:
                    seen[role].add(os.sched_getscheduler(pid))
            except OSError:    # gone meanwhile
                pass
        time.sleep(0.05)
    return seen


def fly_watched(env, *args: str) -> tuple[int, dict, str, str]:
    """``saucer-sitl fly --no-gcs --json --quiet ARGS``, its children's policies watched while it
    flies (:func:`policies_while_running`): (status, policies seen, stdout, stderr); always reaped."""
    fly = subprocess.Popen(cli("fly", "--no-gcs", "--json", "--quiet", *args), stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True, env=env)
    try:
        seen = policies_while_running(fly)
        stdout, stderr = fly.communicate(timeout=300)
    finally:
        if fly.poll() is None:
            fly.kill()
            fly.wait(timeout=30)
    return fly.returncode, seen, stdout, stderr


@pytest.mark.e2e
def test_a_real_time_flights_autopilot_runs_sched_fifo_when_permitted_and_says_so(tmp_path, env):
    out = tmp_path / "run"
    returncode, seen, stdout, stderr = fly_watched(env, "--real-time", "--duration", "4", "--out", str(out))
    assert returncode == 0, stderr[-3000:]
    summary = json.loads(stdout)
    report = json.loads((out / "autopilot_report.json").read_text())
    sched, sim_sched = summary["process_scheduling"], summary["sim_scheduling"]
    assert sched == report["scheduling"] and sim_sched == summary["sim_report"]["scheduling"]
    assert os.SCHED_OTHER in seen["autopilot"]    # while it warms up (a first run's compile is not FIFO)
    if fifo_permitted():
        fifo = {"policy": "fifo", "priority": FIFO_PRIORITY, "nice": -10, "demoted": 0}
        assert sched == fifo and sim_sched == fifo | {"timerfd": True}, (sched, sim_sched)
        assert os.SCHED_FIFO in seen["autopilot"] and os.SCHED_FIFO in seen["sim"], seen
        assert f"autopilot: scheduling SCHED_FIFO {FIFO_PRIORITY}" in stderr
        assert f"sim: scheduling SCHED_FIFO {FIFO_PRIORITY}" in stderr
        assert f"autopilot SCHED_FIFO {FIFO_PRIORITY}, simulator SCHED_FIFO {FIFO_PRIORITY}" in stderr   # headline
    else:
        assert sched["policy"] == sim_sched["policy"] == "other" and "refused" in sched["note"], sched
        assert not sim_sched["timerfd"] and os.SCHED_FIFO not in seen["autopilot"] | seen["sim"]
        assert "autopilot: scheduling nice" in stderr


@pytest.mark.e2e
def test_sched_nice_and_lockstep_never_run_fifo(tmp_path, env):
    for args in (("--real-time", "--sched", "nice"), ()):   # asked not to; lockstep with the default auto
        out = tmp_path / f"run{len(args)}"
        returncode, seen, stdout, stderr = fly_watched(env, "--duration", "20" if not args else "3",
                                                       "--out", str(out), *args)
        assert returncode == 0, stderr[-3000:]
        assert seen["autopilot"] == {os.SCHED_OTHER} and seen["sim"] <= {os.SCHED_OTHER}, (args, seen)
        summary = json.loads(stdout)
        if args:
            assert summary["process_scheduling"]["policy"] == summary["sim_scheduling"]["policy"] == "other"
            assert not summary["sim_scheduling"]["timerfd"] and "SCHED_FIFO" not in stderr
        else:
            assert summary["process_scheduling"] is None and summary["sim_scheduling"] is None
            assert summary["mode"] == "lockstep"


def test_fifo_is_refused_in_lockstep_with_exit_2(env):
    r = subprocess.run(cli("fly", "--sched", "fifo", "--duration", "1", "--no-gcs"), capture_output=True, text=True,
                       env=env, timeout=120)
    assert r.returncode == 2 and "--sched fifo is for real time" in r.stderr, r.stderr
    r = subprocess.run(cli("autopilot", "--fifo", "10", "--no-gcs"), capture_output=True, text=True, env=env,
                       timeout=120)
    assert r.returncode == 2 and "--fifo is for real time" in r.stderr, r.stderr
    r = subprocess.run(cli("sim", "--fifo", "10"), capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 2 and "--fifo is for real time" in r.stderr, r.stderr


WATCHDOG = r"""
import os, sys, time
from sitl.link.wait import set_fifo, sched_now
got = set_fifo(1, "spinner")
print(got["policy"], flush=True)
t_end = time.thread_time() + 1.0            # a second of CPU without blocking, unless demoted first
while time.thread_time() < t_end and sched_now()["policy"] == "fifo":
    pass
print(sched_now()["policy"], flush=True)
"""


@pytest.mark.skipif(not fifo_permitted(), reason="SCHED_FIFO not permitted here")
def test_a_fifo_process_that_stops_blocking_is_dropped_to_sched_other(env):
    r = subprocess.run([sys.executable, "-c", WATCHDOG], capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["fifo", "other"], (r.stdout, r.stderr)
    assert "spinner: warning: ran 200 ms of CPU without blocking at SCHED_FIFO: back to SCHED_OTHER" in r.stderr


def test_the_deadline_timer_fires_at_its_time_and_not_once_cancelled():
    import asyncio

    from sitl.link.deadline import open_deadline_timer

    async def main():
        loop = asyncio.get_running_loop()
        timer = open_deadline_timer(loop)
        assert timer is not None
        try:
            t = time.perf_counter() + 0.002
            fut = loop.create_future()
            timer.arm(t, fut)
            assert await asyncio.wait_for(fut, 5) is True and time.perf_counter() >= t   # never early
            cancelled = loop.create_future()
            timer.arm(time.perf_counter() + 0.002, cancelled).cancel()
            await asyncio.sleep(0.02)
            assert not cancelled.done()
            late, soon = loop.create_future(), loop.create_future()   # re-armed sooner: the old arming is gone
            timer.arm(time.perf_counter() + 10.0, late)
            timer.arm(time.perf_counter() + 0.002, soon)
            assert await asyncio.wait_for(soon, 5) is True and not late.done()
        finally:
            timer.close()

    asyncio.run(main())
