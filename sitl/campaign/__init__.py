"""Campaigns: Monte Carlo and sweep runs of many SITL flights (issue 7).

    saucer-sitl campaign corners64                  64 sign corners × eso/acfb/pid, with report
    saucer-sitl campaign my.toml --out DIR          resumes when DIR holds part of the results
    saucer-sitl campaign corners64 --scheduler tcp://10.0.0.5:8786    on a Dask cluster
    saucer-sitl campaign corners64 --list           the expanded cases; nothing is flown
    saucer-sitl campaign --bench                    flights/min on 1 vs 2 workers, one run

Campaign file (TOML; shipped ones in ``sitl/campaign/files/``, named without ``.toml``)::

    [campaign]
    name = "example"
    scenario = "paper_section5.toml"   # path relative to this file, or a shipped scenario
    seed = 2020                        # random draws: numpy Generator per (seed, draw, factor)
    mode = "in-process"                # or "two-process": both processes over UDP, lockstep
    histories = "none"                 # per-case time histories kept: none | failed | all
    envelope_bucket_s = 0.2            # time resolution of the stored per-case envelopes [s]

    [grid]                             # Cartesian product, in the order written
    controller = ["eso", "acfb", "pid"]
    signs = "corners"                  # the 64 sign corners (order sitl.aircraft.COEFFICIENTS)
    duration_s = 100.0                 # a scalar: the same for every case
    [grid.pulse]
    moment_Nm = { linspace = [0.0, 20.0, 5] }

    [random]
    draws = 20                         # every grid point flies draws 0..19; draw d is the same
    coef = { uniform = [-0.15, 0.15] } # for all grid points (common random numbers); "coef"
    [random.initial]                   # draws each of the six coefficients on its own
    alpha_deg = { normal = [3.41, 0.3] }   # also: { choice = [...] }; signs = "corners"

Factors a case may set. All but ``autopilot``, ``controller``, ``coef.*``, ``param.*`` and
``px4.*`` edit the scenario document, which :func:`sitl.scenario.from_dict` then validates, so units are the
scenario file's:

    autopilot                       ours (default) | px4: who flies the case. "px4" is a real PX4
                                    SITL on our plant (fly --autopilot px4, docs/px4.md): raw sensors
                                    at 250 Hz in lockstep whatever the mode, protocol and rate_hz, its
                                    own PX4 instance per case (two workers: two PX4s at once). A px4
                                    case has no controller (the controller axis does not multiply
                                    px4 cases) and takes no coef.* or param.*; an "ours" case has
                                    the id it had before the factor existed
    controller                      eso | acfb | pid | package.module:Name (a law of one's own,
                                    docs/own-controller.md; ``campaign --controller`` replaces the axis)
    rate_hz, duration_s             control rate [Hz], flight length [s]
    uncertainty                     magnitude of the sign corners (0.15 = ±15 %)
    signs                           six of -1/0/+1 (true = nominal·(1 + sign·uncertainty))
    coef.<C>                        relative deviation of coefficient C from nominal [-]
                                    (0.1 = +10 %; overrides ``signs`` for C; in-process only)
    initial.<h_m|mu_deg|alpha_deg|q_deg_s>
    pulse.<start_s|duration_s|moment_Nm>
    turbulence.intensity            off | light | moderate | severe (sitl.turbulence, MIL-F-8785C)
    turbulence.seed                 seed of the turbulence noise (an integer)
    turbulence.<altitude_m|sigma_u_m_s|sigma_w_m_s|L_u_m|L_w_m|span_m>   overrides [m, m/s]
    wind.<along_track_m_s|up_m_s>   steady wind [m/s] (+ tailwind, + updraft)
    disturbance.<mu|q>.<i>.<amplitude|decay_per_s|omega_rad_s|phase_rad>   term i
    disturbance.<mu|q>.scale        every amplitude of that loop multiplied [-]
    param.<NAME>                    controller parameter by MAVLink name (two-process too: the
                                    launcher hands the resolved parameters to the autopilot child)
    px4.<NAME>                      PX4 parameter after our airframe's (fly --px4-param NAME=VALUE)

A case is a pure function of its definition; its id is a hash of the base scenario
document, its factors, the mode and the envelope bucket. Campaign directory (``--out``,
default ``./campaign-<name>``)::

    campaign.json        the campaign as expanded: definition and every case with its id
    results.jsonl        append-only resume log: one JSON row per finished case, fsync'ed per
                         case; a torn last line (crash) is dropped and that case re-flown
    envelopes/<id>.npz   min/max of h − h_d [m] and δ1 [deg] per time bucket (written first)
    histories/<id>/      run directory (telemetry.rundir) when histories are kept
    results.csv          the tidy table, one row per case (and results.parquet with pyarrow)
    report/              telemetry.campaign_report: report.md, report.json, envelope PNGs

Executors: local processes (all cores by default; forked after one warm-up so the numba
kernels are compiled once), or the workers of a Dask scheduler (``distributed``; each
worker needs this package installed, and compiles the kernels on its first case). Both
run the same pure function per case, so results are identical bit for bit (tested).

Modules: :mod:`~sitl.campaign.spec` (the file: schema, loading, validation),
:mod:`~sitl.campaign.expansion` (cases, ids, each case's scenario and gains),
:mod:`~sitl.campaign.case` (one case flown in a worker), :mod:`~sitl.campaign.store`
(the directory), :mod:`~sitl.campaign.executors` (serial, process pool, Dask),
:mod:`~sitl.campaign.interrupt`, :mod:`~sitl.campaign.runner` and
:mod:`~sitl.campaign.bench`; the report is :mod:`telemetry.campaign_report`.
"""

from sitl.campaign.bench import bench
from sitl.campaign.case import CaseSpec, code_digest, envelope, fly_case, write_history
from sitl.campaign.executors import DaskExecutor, PoolExecutor, SerialExecutor
from sitl.campaign.expansion import build_case, case_document, case_id, expand, plan
from sitl.campaign.interrupt import InterruptGuard
from sitl.campaign.runner import CampaignProgress, default_out, run_campaign
from sitl.campaign.spec import (
    AUTOPILOTS,
    COEFFICIENTS,
    CONTROLLERS,
    TIMING_FIELDS,
    Campaign,
    CampaignError,
    Case,
    Draw,
    Histories,
    Mode,
    Status,
    check_factor,
    format_value,
    from_dict,
    load_campaign,
    with_controllers,
    with_duration,
)
from sitl.campaign.store import Store, table_row

__all__ = [
    "bench", "CaseSpec", "code_digest", "envelope", "fly_case", "write_history", "DaskExecutor",
    "PoolExecutor", "SerialExecutor", "build_case", "case_document", "case_id", "expand", "plan",
    "InterruptGuard", "CampaignProgress", "default_out", "run_campaign", "AUTOPILOTS",
    "COEFFICIENTS", "CONTROLLERS", "Campaign",
    "CampaignError", "Case", "Draw", "Histories", "Mode", "Status", "TIMING_FIELDS", "check_factor",
    "format_value", "from_dict", "load_campaign", "with_controllers", "with_duration", "Store", "table_row",
]
