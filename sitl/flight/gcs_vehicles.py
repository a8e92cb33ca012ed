"""The two vehicles the ground-station probes are put to (:mod:`sitl.flight.gcs_probe`): ours (``saucer-sitl
fly`` in real time) and PX4 v1.14 SITL on our plant, each a context yielding its endpoints, and
:func:`probe_vehicle`, both probes against one of them."""

from __future__ import annotations

import contextlib
import os
import re
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from sitl.flight.gcs_mavproxy import probe_mavproxy
from sitl.flight.gcs_mavsdk import probe_mavsdk

#: PX4 instances the probe uses (issue 19: the ground-station helper's range; flights take 40-199).
PX4_INSTANCES = range(30, 40)
#: PX4's stock GCS link (etc/init.d-posix/px4-rc.mavlink of v1.14.0): ``mavlink start -x -u
#: PORT -r 4000000 -f`` and these ``mavlink stream -r HZ -s NAME`` lines; its API link is
#: ``mavlink start -x -u PORT -r 4000000 -f -m onboard -o REMOTE``.
PX4_GCS_STREAMS = (("POSITION_TARGET_LOCAL_NED", 50), ("LOCAL_POSITION_NED", 50), ("GLOBAL_POSITION_INT", 50),
                   ("ATTITUDE", 50), ("ATTITUDE_QUATERNION", 50), ("ATTITUDE_TARGET", 50),
                   ("SERVO_OUTPUT_RAW_0", 50), ("RC_CHANNELS", 20), ("OPTICAL_FLOW_RAD", 10))


def _free_udp_port() -> int:
    from sitl.flight.launcher import free_udp_port

    return free_udp_port()


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "scripts.cli", *args]


@contextlib.contextmanager
def our_vehicle(workdir: Path, duration_s: float = 100.0, speed: float = 0.25, env: dict | None = None,
                startup_timeout_s: float = 300.0) -> Iterator[dict]:
    """Our autopilot in flight: ``saucer-sitl fly --real-time --speed 0.25`` of the paper
    scenario with two ground-station links ``--gcs udpin:127.0.0.1:P`` (clients send to P, as
    to PX4's ports); yields the probe's endpoints once simulated time has passed 0.5 s.
    Stopped with SIGTERM.

    A quarter of real time: the ground-station link runs on the wall clock as always, and a
    scheduling stall of the loaded machine costs the law a quarter of it in simulated time (at
    1x, with a load average of 17-38 on two cores, one probe flight diverged at t = 15.7 s with
    a control age p99 of 18 ms, and its ground station went with it)."""
    workdir.mkdir(parents=True, exist_ok=True)
    p_sdk, p_mp = _free_udp_port(), _free_udp_port()
    err = workdir / "fly.err"
    with open(err, "w") as e, open(workdir / "fly.out", "w") as o:
        fly = subprocess.Popen(_cli("fly", "--real-time", "--speed", repr(speed), "--duration", repr(duration_s),
                                    "--out", str(workdir / "run"),
                                    "--gcs", f"udpin:127.0.0.1:{p_sdk}", "--gcs", f"udpin:127.0.0.1:{p_mp}"),
                               stdout=o, stderr=e, env=env, cwd=workdir)
    try:
        t0 = time.monotonic()
        while not [x for x in re.findall(r"t=\s*([0-9.]+)/", err.read_text()) if float(x) > 0.5]:
            if fly.poll() is not None or time.monotonic() - t0 > startup_timeout_s:
                raise RuntimeError(f"our flight did not start: {err.read_text()[-1500:]}")
            time.sleep(0.2)
        yield {"vehicle": "ours", "mavsdk": f"udpout:127.0.0.1:{p_sdk}", "mavproxy": f"udpout:127.0.0.1:{p_mp}",
               "param": "BS_K3", "param_value": 8.5, "mode": "LOITER", "alt_m": 360.0, "params_timeout_s": 60.0,
               "startup_s": round(time.monotonic() - t0, 1)}
    finally:
        if fly.poll() is None:
            fly.terminate()
        try:
            fly.wait(timeout=30)
        except subprocess.TimeoutExpired:
            fly.kill()
            fly.wait(timeout=10)


@contextlib.contextmanager
def px4_vehicle(workdir: Path, px4_dir: str | os.PathLike | None = None, env: dict | None = None,
                startup_timeout_s: float = 240.0) -> Iterator[dict]:
    """PX4 v1.14 SITL on our simulator, with PX4's own two ground-station links.

    Our plant is PX4's simulator (``saucer-sitl sim --px4-sitl``, real time, HIL_SENSOR +
    HIL_GPS: the plant is held in level trim flight at the scenario's start until PX4 arms);
    PX4 runs in a fresh working directory on a free instance of :data:`PX4_INSTANCES` with the
    saucer's airframe (:func:`sitl.px4.instance.prepare`, :func:`~sitl.px4.instance.start`).
    Once EKF2 reports "Ready for takeoff", PX4's stock GCS link (normal mode,
    :data:`PX4_GCS_STREAMS`) and API link (onboard mode) are started with
    ``px4-mavlink --instance N start … -o PORT`` (then ``boot_complete``, which a link started
    after rcS needs before it sends anything), sending to ports of ours instead of 14550/14540+N.
    PX4 is stopped first (``px4-shutdown``), then the simulator."""
    from sitl.flight.px4_flight import SENSOR_RATE_HZ
    from sitl.px4 import instance as px4i

    workdir.mkdir(parents=True, exist_ok=True)
    d = px4i.resolve_px4_dir(px4_dir)
    claim = None
    for n in PX4_INSTANCES:
        with contextlib.suppress(px4i.Px4Error):
            claim = px4i.claim_instance(n)
            break
    if claim is None:
        raise RuntimeError(f"no free PX4 instance in {PX4_INSTANCES}")
    n = claim.number
    sim_err = workdir / "sim.err"
    px4 = None
    try:
        wd = px4i.prepare(d, workdir / "px4")
    except BaseException:
        claim.release()
        raise
    # the simulator's command line as fly --autopilot px4 builds it (sitl/flight/px4_flight.py),
    # in real time and with time to spare: the probe, not the scenario, decides when it ends
    with open(sim_err, "w") as e, open(workdir / "sim.out", "w") as o:
        sim = subprocess.Popen(_cli("sim", "--px4-sitl", "--px4-instance", str(n), "--px4-dir", str(wd.romfs),
                                    "--px4-autostart", str(px4i.SAUCER_AIRFRAME), "--sensor-rate",
                                    repr(SENSOR_RATE_HZ), "--real-time", "--duration", "600",
                                    "--startup-timeout", "600", "--out", str(workdir / "run")),
                               stdout=o, stderr=e, env=env, cwd=workdir)
    try:
        t0 = time.monotonic()
        while "listening on tcpin" not in sim_err.read_text():
            if sim.poll() is not None or time.monotonic() - t0 > startup_timeout_s:
                raise RuntimeError(f"our simulator did not listen: {sim_err.read_text()[-1500:]}")
            time.sleep(0.1)
        px4 = px4i.start(d, wd, claim, _free_udp_port(), speed_factor=1.0)
        while "Ready for takeoff" not in px4.console_path.read_text(errors="replace"):
            if px4.proc.poll() is not None or time.monotonic() - t0 > startup_timeout_s:
                raise RuntimeError(f"PX4 not ready: {px4.console_path.read_text(errors='replace')[-1500:]}")
            time.sleep(0.2)
        l_gcs, r_gcs, l_api, r_api = (_free_udp_port() for _ in range(4))
        client = wd.bindir / "px4-mavlink"

        def mavlink(*args: str) -> None:
            r = subprocess.run([str(client), "--instance", str(n), *args], capture_output=True, text=True,
                               timeout=20, cwd=workdir / "px4")
            if r.returncode != 0:
                raise RuntimeError(f"px4-mavlink {' '.join(args)}: exit {r.returncode} {r.stdout[-300:]}")

        mavlink("start", "-x", "-u", str(l_gcs), "-o", str(r_gcs), "-r", "4000000", "-f")
        for name, hz in PX4_GCS_STREAMS:
            mavlink("stream", "-r", str(hz), "-s", name, "-u", str(l_gcs))
        mavlink("start", "-x", "-u", str(l_api), "-o", str(r_api), "-r", "4000000", "-f", "-m", "onboard")
        mavlink("boot_complete")
        yield {"vehicle": "px4", "instance": n, "mavsdk": f"udpin:127.0.0.1:{r_api}",
               "mavproxy": f"udpin:127.0.0.1:{r_gcs}", "param": "FW_AIRSPD_TRIM", "param_value": 22.0,
               "params_timeout_s": 20.0, "mode": "LOITER", "alt_m": 360.0, "startup_s": round(time.monotonic() - t0, 1)}
    finally:
        try:
            if px4 is not None:
                px4.stop()                     # PX4 first: it spins if its simulator goes first
            else:
                claim.release()
        finally:
            if sim.poll() is None:
                sim.terminate()
            try:
                sim.wait(timeout=30)
            except subprocess.TimeoutExpired:
                sim.kill()
                sim.wait(timeout=10)


def probe_vehicle(v: dict, workdir: Path, env: dict | None = None) -> dict:
    """:func:`probe` with the endpoints and choices a vehicle context yields (PX4's 1000-odd
    parameters are not waited for: 20 s, then the probe goes on and fetches its one)."""
    res: dict[str, Any] = {"vehicle": {k: v[k] for k in v if k not in ("mavsdk", "mavproxy")}}

    def run_mavsdk():
        res["mavsdk"] = probe_mavsdk(v["mavsdk"], workdir / "mavsdk", param=v["param"], param_value=v["param_value"],
                                     env=env)

    th = threading.Thread(target=run_mavsdk)
    th.start()
    try:
        res["mavproxy"] = probe_mavproxy(v["mavproxy"], workdir / "mavproxy", param=v["param"],
                                         param_value=v["param_value"], mode=v["mode"], alt_m=v["alt_m"], env=env,
                                         params_timeout_s=v["params_timeout_s"])
    finally:
        th.join()
    return res
