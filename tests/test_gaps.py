"""Gaps in the state stream are flown through (issue 10, item 5), in memory on the
simulation clock: the states of 20, 50 and 100 ms windows never reach the autopilot."""

from __future__ import annotations

import dataclasses

import pytest

from autopilot.controller import ControllerParams
from sitl import scenario
from sitl.flight import link_model
from sitl.flight.link_model import LinkFaults
from sitl.flight.memory_link import fly_link

GAPS = ((5.0, 0.020), (30.0, 0.050), (60.0, 0.100))   # (start [s], length [s])


def _outages(monkeypatch, gaps):
    plan = link_model.RelayCore.plan

    def gapped(self, direction, now, *args, **kwargs):
        if direction == link_model.UP and any(t <= now < t + d for t, d in gaps):
            return []
        return plan(self, direction, now, *args, **kwargs)

    monkeypatch.setattr(link_model.RelayCore, "plan", gapped)


@pytest.mark.parametrize("delay_ms", [0.0, 10.0])
def test_gaps_in_the_state_stream_are_flown_through_without_an_elevator_spike(monkeypatch, delay_ms):
    sc = scenario.load()
    p = ControllerParams()
    if delay_ms:
        p = dataclasses.replace(p, link=p.link.replace(delay_ms=2 * delay_ms - 1))
    link = LinkFaults(delay_s=delay_ms * 1e-3)
    clean = fly_link(sc, p, link, link)
    _outages(monkeypatch, GAPS)
    gapped = fly_link(sc, p, link, link)
    assert not gapped["diverged"]
    assert gapped["max_abs_error_after_20s_m"] < 0.2
    # the periods of each gap were stepped through, not jumped or re-initialised
    fs = gapped["autopilot_failsafe"]
    assert fs["reinits"] == 0 and fs["fault"] == "none"
    assert fs["gap_steps"] >= sum(int(d * 1e3) - 1 for _, d in GAPS)
    assert gapped["max_abs_elevator_deg"] <= clean["max_abs_elevator_deg"] + 1e-9
