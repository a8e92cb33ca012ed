"""Turbulence and gusts (sitl.turbulence, issue 21 item 1): the Dryden filters against their
spectra (MIL-F-8785C Table IV), the standard's scale lengths and intensities, seeding, the
1 − cos gust, the plant in moving air, calm air unchanged, scenario keys and campaign
factors, and the paper's law through moderate turbulence."""

import dataclasses
import math

import numpy as np
import pytest
from scipy import integrate, signal

from autopilot.controller import ControllerKind, ControllerParams
from sitl import aircraft as ac
from sitl import history as hc
from sitl import plant, scenario, turbulence
from sitl.campaign.expansion import build_case, case_document
from sitl.campaign.spec import CampaignError, check_factor
from sitl.disturbances import PAPER_SECTION5

V = 20.0
SPAN = 1.6
#: short scale lengths so that a 10⁴ s seeded run holds thousands of correlation times
D = turbulence.DrydenParams(sigma_u_m_s=1.5, sigma_w_m_s=1.2, L_u_m=40.0, L_w_m=20.0)
DT = 0.01
N = 1_000_000


def _phi(d, v, b, omega):
    """One-sided Dryden spectra [(m/s)²/(rad/s), (rad/s)²/(rad/s)] of MIL-F-8785C Table IV."""
    lu, lw = d.L_u_m * omega / v, d.L_w_m * omega / v
    phi_u = d.sigma_u_m_s**2 * 2 * d.L_u_m / (math.pi * v) / (1 + lu**2)
    phi_w = d.sigma_w_m_s**2 * d.L_w_m / (math.pi * v) * (1 + 3 * lw**2) / (1 + lw**2) ** 2
    phi_q = (omega / v) ** 2 / (1 + (4 * b * omega / (math.pi * v)) ** 2) * phi_w
    return phi_u, phi_w, phi_q


@pytest.fixture(scope="module")
def series():
    return turbulence.dryden_series(D, V, SPAN, DT, N, seed=7)


def test_the_filters_stationary_variances_are_the_spectra_integrals():
    A, B, C = turbulence.state_space(D, V, SPAN)
    var = np.diag(C @ turbulence.stationary_covariance(A, B) @ C.T)
    q_int = integrate.quad(lambda w: _phi(D, V, SPAN, w)[2], 0, np.inf, limit=200)[0]
    assert var[0] == pytest.approx(D.sigma_u_m_s**2, rel=1e-9)
    assert var[1] == pytest.approx(D.sigma_w_m_s**2, rel=1e-9)
    assert var[2] == pytest.approx(q_int, rel=1e-6)


def test_seeded_samples_have_the_dryden_variance(series):
    A, B, C = turbulence.state_space(D, V, SPAN)
    want = np.diag(C @ turbulence.stationary_covariance(A, B) @ C.T)
    got = series.var(axis=0)
    assert np.all(np.abs(got / want - 1) < 0.04), got / want
    assert np.all(np.abs(series.mean(axis=0)) < 0.05 * np.sqrt(want))


def _sampled_psd(f):
    """One-sided PSD per Hz of the process sampled exactly at 1/DT: 2π Φ(2π f) folded
    (aliased) from every |f + k/DT| (q_g falls only as 1/ω², so its folding shows below the
    corner: about 10 % at 0.02 Hz here)."""
    fs = 1 / DT
    total = 0.0
    for k in range(-200, 201):
        total = total + np.stack(_phi(D, V, SPAN, 2 * np.pi * np.abs(f + k * fs)), axis=1)
    return 2 * np.pi * total


@pytest.mark.parametrize("band", [(0.01, 0.04), (1.0, 5.0)], ids=["low", "high"])
def test_seeded_samples_have_the_dryden_spectrum(series, band):
    """Welch PSD (one-sided, per Hz) against the Dryden form, averaged over a band below the
    corners (f_u = V/(2π L_u) = 0.08 Hz, f_w = 0.16 Hz) and one well above them."""
    f, p = signal.welch(series, fs=1 / DT, nperseg=2**15, axis=0)
    sel = (f >= band[0]) & (f <= band[1])
    ratio = p[sel].mean(axis=0) / _sampled_psd(f[sel]).mean(axis=0)
    assert np.all(np.abs(ratio - 1) < 0.1), ratio


def test_same_seed_same_samples_other_seed_other():
    a = turbulence.dryden_series(D, V, SPAN, 1e-3, 5000, seed=3)
    b = turbulence.dryden_series(D, V, SPAN, 1e-3, 5000, seed=3)
    c = turbulence.dryden_series(D, V, SPAN, 1e-3, 5000, seed=4)
    assert np.array_equal(a, b) and not np.allclose(a, c)


def test_scale_lengths_and_intensities_of_the_standard():
    ft = turbulence.FT
    # low altitude (MIL-F-8785C §3.7.3.4): h = 500 ft, W20 = 30 kt (moderate)
    d = turbulence.dryden_params("moderate", 500 * ft)
    k = 0.177 + 0.000823 * 500
    assert d.L_w_m == pytest.approx(500 * ft)
    assert d.L_u_m == pytest.approx(500 / k**1.2 * ft)
    assert d.sigma_w_m_s == pytest.approx(0.1 * 30 * turbulence.KT)
    assert d.sigma_u_m_s == pytest.approx(d.sigma_w_m_s / k**0.4)
    # W20 = 15 / 45 kt for light / severe
    assert turbulence.dryden_params("light", 500 * ft).sigma_w_m_s == pytest.approx(0.1 * 15 * turbulence.KT)
    assert turbulence.dryden_params("severe", 500 * ft).sigma_w_m_s == pytest.approx(0.1 * 45 * turbulence.KT)
    # medium/high altitude (Fig. 7 at 10⁻³, 7500 ft: 10.1 ft/s; L_u = 2 L_w = 1750 ft)
    d = turbulence.dryden_params("moderate", 7500 * ft)
    assert d.sigma_u_m_s == d.sigma_w_m_s == pytest.approx(10.1 * ft)
    assert (d.L_u_m, d.L_w_m) == pytest.approx((1750 * ft, 875 * ft))
    # 1000-2000 ft: linear between the two models, continuous at both ends
    lo, mid, hi = (turbulence.dryden_params("severe", h * ft) for h in (1000, 1500, 2000))
    assert lo.L_w_m == pytest.approx(1000 * ft) and hi.L_w_m == pytest.approx(875 * ft)
    assert mid.sigma_w_m_s == pytest.approx((lo.sigma_w_m_s + hi.sigma_w_m_s) / 2)
    with pytest.raises(ValueError):
        turbulence.dryden_params("off", 100.0)


def test_discrete_gust_is_the_one_minus_cosine_of_the_standard():
    g = turbulence.Gust(t_s=2.0, length_m=40.0, up_m_s=3.0)
    t = 2.0 + np.array([-1.0, 0.0, 1.0, 2.0, 3.0, 10.0])   # x = V (t − t0): d_m = 40 m is 2 s at 20 m/s
    assert g.shape(t, V) == pytest.approx([0.0, 0.0, 0.5, 1.0, 1.0, 1.0])
    x = np.linspace(0, 40, 9)
    assert g.shape(2.0 + x / V, V) == pytest.approx(0.5 * (1 - np.cos(np.pi * x / 40)))
    held = turbulence.Gust(t_s=2.0, length_m=40.0, up_m_s=3.0, hold_s=1.0)
    # up over 2 s, held 1 s, released over 2 s
    assert held.shape(2.0 + np.array([2.0, 3.0, 4.0, 5.0, 9.0]), V) == pytest.approx([1, 1, 0.5, 0, 0])
    w = turbulence.Wind(gusts=(held,), along_track_m_s=1.0)
    s = w.samples(V, 2.0, 100.0, 0.5, 20)
    assert s[8, turbulence.W_G] == pytest.approx(-3.0)       # updraft: w_g (+ down) negative
    assert np.all(s[:, turbulence.U_G] == 1.0) and np.all(s[:, turbulence.Q_G] == 0.0)


def test_calm_air_is_the_plant_of_before_to_the_bit():
    sc = scenario.load()
    assert sc.wind.calm
    assert np.array_equal(sc.plant_w(), sc.disturbances.to_array())
    rng = np.random.default_rng(1)
    p = sc.aircraft.to_array()
    for _ in range(200):
        x = rng.normal(size=ac.N_STATE) * 0.3
        u = rng.normal(size=ac.N_INPUT) * 0.2
        a = ac.derivatives(0.3, x, u, p, 0.1, -0.2)
        b = ac.derivatives_in_wind(0.3, x, u, p, 0.1, -0.2, 0.0, 0.0, 0.0)
        assert np.array_equal(a.view(np.uint64), b.view(np.uint64))


def test_the_plant_feels_the_wind():
    p = ac.AircraftParams().to_array()
    x = plant.initial_state(100.0, 0.0, ac.ALPHA0_RAD, 0.0)
    u = np.zeros(ac.N_INPUT)
    calm = ac.derivatives(0.0, x, u, p, 0.0, 0.0)
    # a 1 m/s updraft raises α by atan(1/V): lift and nose-down moment grow as C_Lα, C_mα say
    up = ac.derivatives_in_wind(0.0, x, u, p, 0.0, 0.0, 0.0, -1.0, 0.0)
    da = math.atan2(1.0, p[ac.P_V])
    lift, moment = ac.air_loads(p, math.hypot(p[ac.P_V], 1.0), ac.ALPHA0_RAD + da, 0.0, 0, 0, 0)
    assert up[ac.MU] - calm[ac.MU] > 0 and up[ac.Q] < calm[ac.Q]
    assert up[ac.Q] == pytest.approx(moment / p[ac.P_IY])
    m, v = p[ac.P_M], p[ac.P_V]
    assert up[ac.MU] == pytest.approx((lift * math.cos(da) - m * p[ac.P_G]) / (m * v))
    # a headwind (u_g < 0) raises q̄; the kinematics keep V
    head = ac.derivatives_in_wind(0.0, x, u, p, 0.0, 0.0, -2.0, 0.0, 0.0)
    assert head[ac.MU] > calm[ac.MU] and head[ac.H] == calm[ac.H] and head[ac.TRACK] == calm[ac.TRACK]
    # a pitch-rate gust is seen as −q_g of aerodynamic rate (C_mq < 0: q_g > 0 pitches up)
    qg = ac.derivatives_in_wind(0.0, x, u, p, 0.0, 0.0, 0.0, 0.0, 0.1)
    assert qg[ac.Q] > calm[ac.Q]


def _doc(**tables):
    return {"scenario": {"duration_s": 2.0}, "commands": [{"t_s": 0.0, "altitude_m": 360.0}], **tables}


def test_scenario_keys_and_the_wind_in_w():
    sc = scenario.from_dict(_doc(turbulence={"intensity": "moderate", "seed": 5, "L_w_m": 100.0},
                                 wind={"along_track_m_s": -3.0, "up_m_s": 0.5},
                                 gust=[{"t_s": 1.0, "length_m": 10.0, "up_m_s": 2.0}]))
    assert sc.wind.intensity == "moderate" and sc.wind.seed == 5 and sc.wind.dryden(sc.h0_m).L_w_m == 100.0
    w = sc.plant_w()
    n0 = sc.disturbances.to_array().size
    assert w.size == n0 + 2 + 3 * (sc.steps + 2) and w[n0] == sc.steps + 2 and w[n0 + 1] == 1e-3
    table = w[n0 + 2:].reshape(-1, 3)
    for k in (0, 17, 1500):
        assert plant.wind_at(w, k * 1e-3) == tuple(table[k])
    mid = plant.wind_at(w, 17.5e-3)
    assert mid == pytest.approx(tuple((table[17] + table[18]) / 2), rel=1e-12)
    again = scenario.from_dict(_doc(turbulence={"intensity": "moderate", "seed": 5, "L_w_m": 100.0},
                                    wind={"along_track_m_s": -3.0, "up_m_s": 0.5},
                                    gust=[{"t_s": 1.0, "length_m": 10.0, "up_m_s": 2.0}]))
    assert np.array_equal(again.plant_w(), w)
    for bad in ({"turbulence": {"intensity": "strong"}}, {"turbulence": {"seed": -1}},
                {"turbulence": {"sigma": 1.0}}, {"wind": {"north": 1.0}}, {"gust": [{"t_s": 1.0}]},
                {"gust": [{"t_s": 1.0, "length_m": 0.0}]}, {"turbulence": {"L_u_m": 0.0}}):
        with pytest.raises(scenario.ScenarioError):
            scenario.from_dict(_doc(**bad))


def test_campaign_factors_over_intensity_and_seed():
    assert check_factor("turbulence.intensity", "Severe", "grid") == "severe"
    assert check_factor("turbulence.seed", 3, "grid") == 3
    assert check_factor("turbulence.sigma_w_m_s", 2, "grid") == 2.0
    assert check_factor("wind.along_track_m_s", -4, "grid") == -4.0
    for name, v in (("turbulence.intensity", "gale"), ("turbulence.seed", 1.5), ("turbulence.foo", 1.0)):
        with pytest.raises(CampaignError):
            check_factor(name, v, "grid")
    doc = case_document(_doc(), {"turbulence.intensity": "light", "turbulence.seed": 9,
                                 "wind.up_m_s": 1.0})
    assert doc["turbulence"] == {"intensity": "light", "seed": 9} and doc["wind"] == {"up_m_s": 1.0}
    sc, _ = build_case(_doc(), {"turbulence.intensity": "light", "turbulence.seed": 9})
    assert sc.wind.intensity == "light" and sc.wind.seed == 9


@pytest.fixture(scope="module")
def rough():
    return scenario.load(scenario.resources.files("sitl.scenarios") / "paper_section5_turbulence.toml")


def test_history_records_the_wind_and_calm_records_zeros(rough):
    from sitl.flight.in_process import fly_compiled

    assert rough.wind.intensity == "moderate" and rough.disturbances == PAPER_SECTION5
    short = dataclasses.replace(rough, duration_s=3.0)
    sim = fly_compiled(short, ControllerParams(kind=ControllerKind.ACFB)).sim
    w = short.plant_w()
    for k in (0, 1234, 2999):
        assert tuple(sim[k, [hc.C_U_G, hc.C_W_G, hc.C_Q_G]]) == plant.wind_at(w, sim[k, hc.C_T])
    calm = fly_compiled(dataclasses.replace(short, wind=turbulence.Wind()), ControllerParams(kind=ControllerKind.ACFB))
    assert not np.any(calm.sim[:, [hc.C_U_G, hc.C_W_G, hc.C_Q_G]])
    assert not np.array_equal(calm.sim[:, hc.C_H], sim[:, hc.C_H])


@pytest.mark.parametrize("intensity, kind, band", [
    ("light", "ESO", (0.03, 0.02)),        # measured 0.007 / 0.006 m (seed 1)
    ("moderate", "ACFB", (0.3, 0.1)),      # measured 0.185 / 0.051 m
    ("moderate", "PID", (1.5, 0.5)),       # measured 0.991 / 0.305 m
])
def test_flights_through_turbulence_stay_in_the_band_measured(rough, intensity, kind, band):
    """The shipped scenario (seed 1, the 80 s updraft gust), 100 s in the compiled loop: max
    |e| and max |e| after 20 s below about 1.5-4× what docs/turbulence.md measured. (The
    paper's law does not survive moderate turbulence: docs/turbulence.md.)"""
    from sitl.flight.in_process import fly_compiled

    sc = dataclasses.replace(rough, wind=dataclasses.replace(rough.wind, intensity=intensity))
    m = fly_compiled(sc, ControllerParams(kind=ControllerKind[kind])).metrics
    assert not m["diverged"] and m["sim_seconds"] == pytest.approx(100.0)
    assert m["max_abs_error_m"] < band[0] and m["max_abs_error_after_20s_m"] < band[1]


def test_the_wind_round_trips_through_a_run_directory_config():
    """replay rebuilds the scenario from config.json (telemetry.rundir): the wind comes back."""
    from telemetry import rundir

    wind = turbulence.Wind(intensity="severe", seed=4, L_w_m=80.0, up_m_s=0.5,
                           gusts=(turbulence.Gust(1.0, 10.0, up_m_s=1.0), turbulence.Gust(2.0, 5.0, 1.0, hold_s=1.0)))
    sc = dataclasses.replace(scenario.load(), wind=wind)
    back = rundir.from_jsonable(scenario.Scenario, rundir.jsonable(sc))
    assert back == sc and np.array_equal(back.plant_w(), sc.plant_w())
