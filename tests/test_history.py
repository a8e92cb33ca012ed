"""Pairing the simulator's and the autopilot's rows of one flight; the column tables (names, units)."""

import numpy as np

from autopilot import signals as sig
from telemetry import history as hc
from telemetry.history import pair_rows

P = 1000


def test_lockstep_rows_pair_index_for_index():
    i_sim, i_ap = pair_rows(5, 5, np.arange(5) * P, P)
    assert i_sim.tolist() == i_ap.tolist() == [0, 1, 2, 3, 4]


def test_lost_states_pair_on_time_not_on_index():
    # real time: states 2 and 3 never reached the autopilot; its 4th row answers step 4
    t = np.array([0, 1, 4, 5]) * P
    i_sim, i_ap = pair_rows(6, 4, t, P)
    assert i_sim.tolist() == [0, 1, 4, 5] and i_ap.tolist() == [0, 1, 2, 3]


def test_repeated_off_grid_and_unknown_times_are_left_out():
    # a repeated state, a time off the control grid, and a time past the simulator's history
    t = np.array([0, 1000, 1000, 1500, 2000, 9000])
    i_sim, i_ap = pair_rows(3, 6, t, P)
    assert i_sim.tolist() == [0, 1, 2] and i_ap.tolist() == [0, 1, 4]


def test_without_times_rows_pair_by_index_up_to_the_shorter():
    i_sim, i_ap = pair_rows(4, 3, None, P)
    assert i_sim.tolist() == i_ap.tolist() == [0, 1, 2]


#: the unit a column's name ends in (AeroSandbox's habit: the unit in the name where it is not SI-obvious)
SUFFIX_UNITS = (("_rad_s2", "rad/s^2"), ("_rad_s", "rad/s"), ("_m_s", "m/s"), ("_rad", "rad"), ("_m", "m"),
                ("_s", "s"))


def test_each_column_unit_agrees_with_its_name():
    for table in (hc.SIM_TABLE, sig.COLUMNS):
        for name, unit in table:
            want = next((u for suffix, u in SUFFIX_UNITS if name.endswith(suffix)), "1")
            assert unit == want, (name, unit)
    assert hc.SIM_COLUMNS == tuple(n for n, _ in hc.SIM_TABLE) and len(set(hc.SIM_COLUMNS)) == hc.N_SIM
    assert sig.NAMES == tuple(n for n, _ in sig.COLUMNS) and len(set(sig.NAMES)) == sig.N_OUT
