"""Campaigns with PX4 (issue 19): the ``autopilot`` factor, its case ids, and a small campaign
that flies two real PX4 SITL instances at once and leaves nothing behind.

The flight test is skipped only when the PX4 directory is absent (``$SAUCER_PX4_DIR``, else
``../shared/px4-sitl-v1.14.0`` beside the repository; CI has it).
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from sitl import campaign as cp
from sitl.campaign.expansion import px4_params
from sitl.px4 import instance as px4i


def _held_by_a_live_flight(n: int, looks: int = 3, gap_s: float = 0.2) -> bool:
    """PX4 instance ``n``'s claim lock (sitl.px4.instance) is held by a live process now, at
    each of ``looks`` looks: the suite's other worker may fly PX4 on the instance a finished
    case released. A lock these cases left behind is free (their processes are gone), and a
    claimer opens the file just before it locks it, hence the looks."""
    import fcntl
    import os
    import time

    for k in range(looks):
        try:
            fd = os.open(f"/tmp/saucer-px4-{n}.lock", os.O_RDWR)
        except FileNotFoundError:
            return False
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pass                                   # held
        else:
            fcntl.flock(fd, fcntl.LOCK_UN)
            return False
        finally:
            os.close(fd)
        if k + 1 < looks:
            time.sleep(gap_s)
    return True

PX4_DIR = px4i.default_px4_dir()
BASE = {"campaign": {"name": "x"}, "grid": {"controller": ["eso"], "signs": [[1] * 6, [-1] * 6]}}


def _ids(doc: dict) -> list[str]:
    return [k.case_id for k in cp.expand(cp.from_dict(doc, "<test>"))]


def _with_grid(**grid) -> dict:
    return {"campaign": BASE["campaign"], "grid": {**BASE["grid"], **grid}}


def test_autopilot_axis_ids_ours_unchanged_px4_distinct():
    plain = _ids(BASE)
    ours = _ids(_with_grid(autopilot="ours"))
    px4 = _ids(_with_grid(autopilot="px4"))
    both = cp.plan(cp.from_dict({"campaign": BASE["campaign"],
                                 "grid": {"autopilot": ["ours", "px4"], **BASE["grid"]}}, "<test>"))
    assert ours == plain                               # an "ours" case keeps the id it had
    assert len(set(px4)) == 2 and not set(px4) & set(plain)   # resume never takes one for the other
    assert [k.case_id for k in both] == plain + px4
    assert [k.factors.get("autopilot") for k in both] == ["ours", "ours", "px4", "px4"]
    assert "controller" not in both[2].factors and both[0].factors["controller"] == "eso"


def test_the_controller_axis_does_not_multiply_px4_cases():
    cases = cp.plan(cp.from_dict({"campaign": {"name": "x"},
                                  "grid": {"autopilot": ["ours", "px4"], "controller": ["eso", "acfb", "pid"],
                                           "signs": [[1] * 6, [-1] * 6]}}, "<test>"))
    assert [k.factors.get("autopilot") for k in cases].count("px4") == 2
    assert [k.index for k in cases] == list(range(len(cases))) and len(cases) == 8


def test_px4_factors_are_px4_parameters_and_misuse_is_an_error():
    c = cp.from_dict(_with_grid(autopilot="px4", px4={"FW_T_ALT_TC": [2.0, 5.0]}), "<test>")
    cases = cp.plan(c)
    assert [px4_params(k.factors) for k in cases] == [{"FW_T_ALT_TC": 2.0}, {"FW_T_ALT_TC": 5.0}] * 2
    assert len({k.case_id for k in cases}) == 4
    with pytest.raises(cp.CampaignError, match="need autopilot"):
        cp.plan(cp.from_dict(_with_grid(px4={"FW_T_ALT_TC": 2.0}), "<test>"))
    with pytest.raises(cp.CampaignError, match="do not apply to autopilot"):
        cp.plan(cp.from_dict(_with_grid(autopilot="px4", param={"ESO_W0": 20.0}), "<test>"))
    with pytest.raises(cp.CampaignError, match="autopilot must be one of ours, px4"):
        cp.from_dict(_with_grid(autopilot="ardupilot"), "<test>")


def test_duration_override_gives_cases_ids_of_their_own():
    c = cp.from_dict(_with_grid(autopilot="px4", duration_s=100.0), "<test>")
    short = cp.with_duration(c, 3.0)
    assert [k.factors["duration_s"] for k in cp.plan(short)] == [3.0, 3.0]
    assert not {k.case_id for k in cp.plan(short)} & {k.case_id for k in cp.plan(c)}
    with pytest.raises(cp.CampaignError, match="must be > 0"):
        cp.with_duration(c, 0.0)


def test_shipped_corners64_px4_is_the_64_corners_flown_by_both():
    c = cp.load_campaign("corners64-px4")
    cases = cp.plan(c)
    px4 = [k for k in cases if k.factors.get("autopilot") == "px4"]
    ours = [k for k in cases if k.factors.get("autopilot") == "ours"]
    assert len(px4) == len(ours) == 64
    assert {tuple(k.factors["signs"]) for k in px4} == {tuple(k.factors["signs"]) for k in ours}
    assert c.scenario_doc["scenario"]["duration_s"] == 100.0 and "duration_s" not in cases[0].factors
    # the paper law's cases are corners64's own (one result serves both campaigns)
    eso = [k.case_id for k in cp.plan(cp.load_campaign("corners64")) if k.factors["controller"] == "eso"]
    assert [k.case_id for k in ours] == eso


@pytest.mark.e2e
@pytest.mark.skipif(not (PX4_DIR / "bin" / "px4").exists(),
                    reason=f"PX4 SITL not found at {PX4_DIR} (set $SAUCER_PX4_DIR)")
def test_two_workers_fly_two_px4_at_once_and_leave_nothing(tmp_path):
    doc = {"campaign": {"name": "px4-two", "histories": "all"},
           "grid": {"autopilot": "px4", "signs": [[1] * 6, [-1] * 6], "duration_s": 4.0}}
    c = cp.from_dict(doc, "<test>")
    ids = [k.case_id for k in cp.plan(c)]
    r = cp.run_campaign(c, tmp_path / "c", workers=2, report=True)
    assert r["status_counts"]["ok"] == 2, r["failed"]
    assert r["autopilots"] == ["px4"] and r["px4_dir"] == str(PX4_DIR.resolve())
    rows = [x for x in cp.Store(tmp_path / "c").rows()]
    assert {x["autopilot"] for x in rows} == {"px4"} and {x["protocol"] for x in rows} == {"sensors"}
    m = [x["metrics"] for x in rows]
    assert all(x["px4_mode"] == "AUTO.LOITER" and x["sim_seconds"] == pytest.approx(4.0, abs=0.01) for x in m)
    instances = {x["px4_instance"] for x in m}
    assert len(instances) == 2, instances
    # two PX4s at once: each case records its PX4's lifetime (started, stopped by us) on the wall
    # clock; the two lifetimes overlap (a pgrep sampler thread starved while the pool forked)
    alive = [x["px4_alive_unix"] for x in m]
    assert all(a[0] is not None and a[1] is not None and a[0] < a[1] for a in alive), alive
    assert max(a[0] for a in alive) < min(a[1] for a in alive), alive
    # nothing left: no PX4 or simulator of these cases, no socket, lock or instance lock, no case dir
    for i in ids:
        assert not subprocess.run(["pgrep", "-f", f"saucer-case-{i}"], capture_output=True).stdout
        assert not list(Path("/tmp").glob(f"saucer-case-{i}-*"))
    for n in instances:
        if _held_by_a_live_flight(n):   # another test's PX4, in the other worker, took it since
            continue
        assert not any(p.exists() for p in px4i.instance_paths(n))
        assert not Path(f"/tmp/saucer-px4-{n}.lock").exists()
    # the report groups them as px4, and a case's history is a run directory `report` draws
    assert "| px4 | 2 (0) |" in (tmp_path / "c" / "report" / "report.md").read_text()
    from telemetry import report

    res = report.make_report([tmp_path / "c" / "histories" / ids[0]], tmp_path / "rep")
    assert "## Comparison" in res["summary_md"].read_text()
