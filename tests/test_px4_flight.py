"""A real PX4 v1.14 SITL flies our plant (``fly --autopilot px4``), end to end, lockstep.

Skipped only when the PX4 directory is absent (``$SAUCER_PX4_DIR``, else
``../shared/px4-sitl-v1.14.0`` beside the repository; CI has it).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sitl.px4 import instance as px4i

PX4_DIR = px4i.default_px4_dir()
pytestmark = [pytest.mark.e2e,
              pytest.mark.skipif(not (PX4_DIR / "bin" / "px4").exists(),
                                 reason=f"PX4 SITL not found at {PX4_DIR} (set $SAUCER_PX4_DIR)")]
ROOT = Path(__file__).resolve().parents[1]

#: Measured bands (docs/px4.md, "Figures"): what PX4's TECS does on the paper scenario
#: (measured 7.4-8.0 m for t > 30 s: the undamped 0.5 rad/s d_mu sine at 0.3 rad/s is beyond
#: TECS's altitude loop; 12 m leaves room for a loaded machine's different arming time).
ALT_BAND_AFTER_30S_M = 12.0
#: EKF2 altitude about its mean (baro-referenced height; measured 0.1 m) and the mean itself
#: (EKF2's origin altitude is one GPS fix: within 3 sigma of our 3.18 m vertical noise).
EKF_ALT_ABOUT_MEAN_MAX_M = 0.5
EKF_ALT_OFFSET_MAX_M = 3 * 3.18
EKF_PITCH_MAX_DEG = 1.0


def _px4_processes(workdir: Path) -> list[str]:
    out = subprocess.run(["pgrep", "-af", str(workdir)], capture_output=True, text=True).stdout
    return [ln for ln in out.splitlines() if "/px4" in ln and "pgrep" not in ln]


def test_px4_flies_60s_armed_in_mode_with_ekf2_agreeing(tmp_path):
    from sitl import scenario
    from sitl.flight import px4_flight

    sc = dataclasses.replace(scenario.load(None), duration_s=60.0)
    summary, out, status = px4_flight.fly_px4(sc, None, str(tmp_path / "run"))
    px = summary["px4"]
    assert status == 0, summary.get("stopped")
    assert not summary["diverged"] and summary["sim_seconds"] == pytest.approx(60.0, abs=0.01)
    assert px["armed_after_s"] is not None and px["aligned_after_s"] < px["armed_after_s"]
    assert px["mode"] == "AUTO.LOITER"                      # Hold, after the DO_REPOSITION
    events = json.loads((out / "gcs_events.json").read_text())["events"]
    sent = [e for e in events if e["event"] == "sent" and e["what"] == "DO_REPOSITION"]
    assert sent and sent[0]["altitude_m"] == 450.0
    turns = json.loads((out / "sim_report.json").read_text())["gcs"]    # the simulator ran the GCS
    assert turns["lockstep_turns"] and turns["turns"] > 500 and turns["pings"] > 0, turns
    from pymavlink import mavutil

    tlog, senders = mavutil.mavlink_connection(str(out / "gcs.tlog")), set()
    while (m := tlog.recv_match()) is not None:
        senders.add(m.get_srcSystem())
    assert {255, summary["px4"]["instance"] + 1} <= senders        # a tlog both ways
    assert Path(px["ulog"]).stat().st_size > 100_000 and (out / "px4" / "console.log").exists()
    ekf = px["ekf2"]
    assert ekf["altitude_about_mean_m"]["max_abs"] < EKF_ALT_ABOUT_MEAN_MAX_M, ekf
    assert abs(ekf["altitude_m"]["mean"]) < EKF_ALT_OFFSET_MAX_M, ekf
    assert ekf["pitch_deg"]["max_abs"] < EKF_PITCH_MAX_DEG, ekf
    from telemetry import history as hc
    from telemetry import rundir

    r = rundir.read(out)
    from autopilot import signals as sig

    t = r["sim"][:, hc.C_T]
    err = r["sim"][:, hc.C_H] - r["ap"][:, sig.H_D]
    assert abs(err[t > 30.0]).max() < ALT_BAND_AFTER_30S_M
    assert abs(r["sim"][t > 40.0, hc.C_H] - 450.0).max() < ALT_BAND_AFTER_30S_M   # it climbed to 450 m
    assert not _px4_processes(out)
    n = px["instance"]
    assert not any(p.exists() for p in px4i.instance_paths(n))


@pytest.mark.parametrize("sig_", [signal.SIGTERM, signal.SIGINT])
def test_signal_to_fly_mid_flight_leaves_nothing(tmp_path, sig_):
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([sys.executable, "-m", "scripts.cli", "fly", "--autopilot", "px4", "--out", str(out),
                          "--json", "--quiet"], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, process_group=0)
    console = out / "px4" / "console.log"
    deadline = time.monotonic() + 240
    try:
        while time.monotonic() < deadline and p.poll() is None:
            if console.exists() and "Armed by external command" in console.read_text(errors="replace"):
                break
            time.sleep(0.1)
        assert p.poll() is None, p.communicate()
        assert "Armed" in console.read_text(errors="replace"), "PX4 never armed"
        time.sleep(1.0)                         # mid-flight
        n = int(re.search(r" -i (\d+) ", (out / "px4" / "command.txt").read_text()).group(1))
        p.send_signal(sig_)
        stdout, stderr = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    assert p.returncode == 128 + sig_, stderr[-2000:]
    assert json.loads(stdout)["interrupted"] == sig_.name
    assert not _px4_processes(out)
    assert not any(q.exists() for q in px4i.instance_paths(n))
    assert not Path(f"/tmp/saucer-px4-{n}.lock").exists()
    sims = subprocess.run(["pgrep", "-af", "--", f"--px4-sitl --px4-instance {n} "], capture_output=True, text=True)
    assert not [ln for ln in sims.stdout.splitlines() if str(out) in ln], sims.stdout     # the simulator too
