"""The campaign's fast path (forked pool workers, the compiled loop, metrics computed once)
flies a corner exactly as ``saucer-sitl fly --in-process`` does (issue 20 item 5)."""

from __future__ import annotations

import json
import subprocess

import pytest
import tomli_w
from conftest import cli

from sitl import campaign as cp

CORNER = """
[campaign]
name = "one-corner"
scenario = "paper_section5.toml"
mode = "in-process"
histories = "none"

[grid]
controller = ["eso", "acfb"]
signs = [[1, -1, 1, -1, 1, -1]]
duration_s = 2.0
"""


@pytest.mark.e2e
def test_pool_campaign_metrics_equal_fly_in_process(tmp_path):
    path = tmp_path / "corner.toml"
    path.write_text(CORNER)
    c = cp.load_campaign(str(path))
    r = cp.run_campaign(c, tmp_path / "camp", workers=2, report=False)
    assert r["flown"] == 2 and r["status_counts"]["ok"] == 2 and "local processes" in r["executor"]
    # where the time went: every flight's loop, metrics and envelope accounted for
    t = r["timing"]
    assert t["flights_loop_cpu_s"] > 0 and t["flights_cpu_s"] >= t["flights_loop_cpu_s"]
    rows = [json.loads(x) for x in (tmp_path / "camp" / "results.jsonl").read_text().splitlines()]
    assert len(rows) == 2
    for row in rows:
        case = next(k for k in cp.plan(c) if k.case_id == row["case_id"])
        law = case.factors["controller"]
        scen = tmp_path / f"{law}.toml"
        scen.write_text(tomli_w.dumps(cp.case_document(c.scenario_doc, case.factors)))
        out = subprocess.run(cli("fly", "--in-process", "--scenario", str(scen), "--controller", law, "--json",
                                 "--quiet", "--no-gcs", "--out", str(tmp_path / f"fly-{law}")),
                             capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        fly = json.loads(out.stdout)
        m = fly.get("metrics", fly)
        common = [k for k in row["metrics"] if k in m]
        assert len(common) >= 20, sorted(m)
        # bit for bit: JSON floats round-trip exactly (NaN compared as text)
        assert {k: json.dumps(m[k]) for k in common} == {k: json.dumps(row["metrics"][k]) for k in common}, law
        assert m["sim_seconds"] == pytest.approx(2.0, abs=1e-3)
