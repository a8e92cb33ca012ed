"""Campaigns: Monte Carlo and sweep runs of many SITL flights (issue 7).

    saucer-sitl campaign corners64                  64 sign corners × eso/acfb/pid, with report
    saucer-sitl campaign my.toml --out DIR          resumes when DIR holds part of the results
    saucer-sitl campaign corners64 --scheduler tcp://10.0.0.5:8786    on a Dask cluster
    saucer-sitl campaign corners64 --list           the expanded cases; nothing is flown
    saucer-sitl campaign --bench                    flights/min on 1 vs 2 workers, one run

Campaign file (TOML; shipped ones in ``sitl/campaigns/``, named without ``.toml``)::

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

Factors a case may set. All but ``controller``, ``coef.*`` and ``param.*`` edit the
scenario document, which :func:`sitl.scenario.from_dict` then validates, so units are the
scenario file's:

    controller                      eso | acfb | pid
    rate_hz, duration_s             control rate [Hz], flight length [s]
    uncertainty                     magnitude of the sign corners (0.15 = ±15 %)
    signs                           six of -1/0/+1 (true = nominal·(1 + sign·uncertainty))
    coef.<C>                        relative deviation of coefficient C from nominal [-]
                                    (0.1 = +10 %; overrides ``signs`` for C; in-process only)
    initial.<h_m|mu_deg|alpha_deg|q_deg_s>
    pulse.<start_s|duration_s|moment_Nm>
    disturbance.<mu|q>.<i>.<amplitude|decay_per_s|omega_rad_s|phase_rad>   term i
    disturbance.<mu|q>.scale        every amplitude of that loop multiplied [-]
    param.<NAME>                    controller parameter by MAVLink name (two-process too: the
                                    launcher hands the resolved parameters to the autopilot child)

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
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import enum
import functools
import hashlib
import itertools
import json
import math
import os
import shutil
import signal
import sys
import tempfile
import time
import traceback
import zlib
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures import as_completed as _futures_as_completed
from concurrent.futures import wait as _futures_wait
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

# sitl.aircraft.COEFFICIENTS, spelled here so the CLI parser does not import numba kernels;
# checked against the source of truth in build_case().
COEFFICIENTS = ("C_L0", "C_Lalpha_per_deg", "C_m0", "C_malpha_per_deg", "C_mq", "C_mdelta_e_per_deg")
CONTROLLERS = ("eso", "acfb", "pid")
SHIPPED = "sitl.campaigns"
R2D = 180.0 / math.pi

_INITIAL = ("h_m", "mu_deg", "alpha_deg", "q_deg_s")
_PULSE = ("start_s", "duration_s", "moment_Nm")
_SINE = ("amplitude", "decay_per_s", "omega_rad_s", "phase_rad")
_LOOPS = ("mu", "q")
_DISTRIBUTIONS = ("uniform", "normal", "choice")
#: Row fields that describe how a case ran, not what it gave (left out of bit comparisons).
TIMING_FIELDS = ("wall_seconds", "code_digest")


class CampaignError(ValueError):
    """The campaign file, its cases or the campaign directory are unusable (exit status 2)."""


class Mode(str, enum.Enum):
    IN_PROCESS = "in-process"       # scripts.flight.fly_compiled (bit-identical to the byte path)
    TWO_PROCESS = "two-process"     # scripts.launcher.fly_two_process: two processes over UDP


class Histories(str, enum.Enum):
    NONE = "none"
    FAILED = "failed"
    ALL = "all"


class Status(str, enum.Enum):
    OK = "ok"                # flew the whole duration
    DIVERGED = "diverged"    # stopped at the divergence bounds (scripts.flight)
    ERROR = "error"          # raised; not a finished case: flown again on resume


# ----------------------------------------------------------------------------- the file

@dataclass(frozen=True)
class Draw:
    """One random factor: ``kind`` uniform [lo, hi] | normal [mean, sd] | choice [values] | corner."""

    kind: str
    args: tuple = ()

    def sample(self, rng: np.random.Generator):
        if self.kind == "uniform":
            return float(rng.uniform(self.args[0], self.args[1]))
        if self.kind == "normal":
            return float(rng.normal(self.args[0], self.args[1]))
        if self.kind == "choice":
            return self.args[int(rng.integers(len(self.args)))]
        return [int(s) for s in rng.choice((1, -1), size=len(COEFFICIENTS))]   # corner


@dataclass(frozen=True, eq=False)
class Campaign:
    """A parsed campaign file (see the module docstring)."""

    name: str
    description: str
    source: str
    scenario_doc: dict          # the base scenario document (parsed TOML; read-only)
    scenario_source: str
    seed: int
    mode: Mode
    histories: Histories
    bucket_s: float
    grid: tuple                 # ((factor, (value, ...)), ...) in file order
    draws: int
    random: tuple               # ((factor, Draw), ...) in file order


@dataclass(frozen=True, eq=False)
class Case:
    index: int
    case_id: str
    factors: dict               # factor -> JSON value (str, int, float or list of int)

    def label(self, names=None) -> str:
        names = list(self.factors) if names is None else names
        return " ".join(f"{n}={format_value(self.factors[n])}" for n in names if n in self.factors)


def format_value(v) -> str:
    if isinstance(v, list):
        return "".join("+" if s > 0 else ("-" if s < 0 else "0") for s in v)
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def check_factor(name: str, value, where: str):
    """The factor's value normalised (numbers as float); CampaignError names what is wrong."""
    head, _, rest = name.partition(".")
    if name == "controller":
        if not isinstance(value, str) or value.lower() not in CONTROLLERS:
            raise CampaignError(f"{where}: controller must be one of {', '.join(CONTROLLERS)}, got {value!r}")
        return value.lower()
    if name == "signs":
        if (not isinstance(value, list) or len(value) != len(COEFFICIENTS)
                or any(isinstance(s, bool) or s not in (-1, 0, 1) for s in value)):
            raise CampaignError(f"{where}: signs must be six of -1, 0, 1 (order {', '.join(COEFFICIENTS)}) "
                                f"or \"corners\", got {value!r}")
        return [int(s) for s in value]
    if name == "draw":
        return int(value)
    parts = rest.split(".")
    known = (name in ("rate_hz", "duration_s", "uncertainty")
             or (head == "coef" and rest in COEFFICIENTS)
             or (head == "initial" and rest in _INITIAL)
             or (head == "pulse" and rest in _PULSE)
             or (head == "disturbance" and len(parts) == 2 and parts[0] in _LOOPS and parts[1] == "scale")
             or (head == "disturbance" and len(parts) == 3 and parts[0] in _LOOPS and parts[1].isdigit()
                 and parts[2] in _SINE)
             or (head == "param" and len(parts) == 1 and rest != ""))
    if not known:
        raise CampaignError(
            f"{where}: unknown factor {name!r}; factors are controller, rate_hz, duration_s, uncertainty, "
            f"signs, coef.<{'|'.join(COEFFICIENTS)}>, initial.<{'|'.join(_INITIAL)}>, "
            f"pulse.<{'|'.join(_PULSE)}>, disturbance.<mu|q>.<i>.<{'|'.join(_SINE)}>, "
            "disturbance.<mu|q>.scale, param.<MAVLink name>")
    if not _is_number(value) or not math.isfinite(value):
        raise CampaignError(f"{where}: {name} must be a finite number, got {value!r}")
    return float(value)


def _flatten(table: dict, prefix: str, is_leaf) -> list[tuple[str, Any]]:
    out = []
    for k, v in table.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict) and not is_leaf(v):
            out += _flatten(v, name + ".", is_leaf)
        else:
            out.append((name, v))
    return out


def _axis(name: str, v, where: str) -> tuple:
    w = f"{where}.{name}"
    if name == "signs" and v == "corners":
        vals = [list(s) for s in itertools.product((1, -1), repeat=len(COEFFICIENTS))]
    elif name == "signs" and not (isinstance(v, list) and v and all(isinstance(x, list) for x in v)):
        vals = [v]
    elif isinstance(v, dict):
        lin = v.get("linspace")
        if set(v) != {"linspace"} or not (isinstance(lin, list) and len(lin) == 3 and all(map(_is_number, lin))
                                          and float(lin[2]).is_integer() and lin[2] >= 1):
            raise CampaignError(f"{w}: a table value must be {{ linspace = [first, last, count] }}, got {v!r}")
        vals = [float(x) for x in np.linspace(float(lin[0]), float(lin[1]), int(lin[2]))]
    elif isinstance(v, list):
        if not v:
            raise CampaignError(f"{w}: empty list of values")
        vals = v
    else:
        vals = [v]
    return tuple(check_factor(name, x, w) for x in vals)


def _draw(name: str, v, where: str) -> Draw:
    w = f"{where}.{name}"
    if name == "signs" and v == "corners":
        return Draw("corner")
    if not (isinstance(v, dict) and len(v) == 1 and next(iter(v)) in _DISTRIBUTIONS):
        raise CampaignError(f"{w}: a random factor is {{ uniform = [lo, hi] }}, {{ normal = [mean, sd] }} "
                            f"or {{ choice = [values] }} (signs: \"corners\"), got {v!r}")
    kind, args = next(iter(v.items()))
    if not isinstance(args, list) or not args:
        raise CampaignError(f"{w}.{kind} must be a non-empty list")
    if kind == "choice":
        return Draw(kind, tuple(check_factor(name, a, w) for a in args))
    if len(args) != 2 or not all(_is_number(a) and math.isfinite(a) for a in args):
        raise CampaignError(f"{w}.{kind} must be two finite numbers, got {args!r}")
    lo, hi = float(args[0]), float(args[1])
    if (kind == "uniform" and not lo <= hi) or (kind == "normal" and hi < 0):
        raise CampaignError(f"{w}.{kind}: need lo <= hi (uniform) or sd >= 0 (normal), got {args!r}")
    check_factor(name, lo, w)
    return Draw(kind, (lo, hi))


def _check_keys(d: dict, allowed: set, where: str) -> None:
    extra = set(d) - allowed
    if extra:
        raise CampaignError(f"{where}: unknown key(s) {sorted(extra)}; allowed: {sorted(allowed)}")


def _shipped_names() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files(SHIPPED).iterdir() if p.name.endswith(".toml"))


def _read_campaign_text(spec: str) -> tuple[str, str, Path | None]:
    """(text, source, directory for relative paths) of a campaign path or shipped name."""
    p = Path(spec)
    if p.is_file():
        try:
            return p.read_text(), str(p), p.resolve().parent
        except OSError as exc:
            raise CampaignError(f"cannot read campaign {p}: {exc.strerror}") from None
    name = spec[:-5] if spec.endswith(".toml") else spec
    if "/" not in name and os.sep not in name and name in _shipped_names():
        return resources.files(SHIPPED).joinpath(f"{name}.toml").read_text(), f"<package>/{name}.toml", None
    raise CampaignError(f"no campaign file {spec!r} and no shipped campaign of that name "
                        f"(shipped: {', '.join(_shipped_names())})")


def _scenario_doc(ref: str | None, base_dir: Path | None) -> tuple[dict, str]:
    from sitl import scenario as scn

    if ref is None:
        ref = scn.DEFAULT_SCENARIO
    p = Path(ref)
    if not p.is_absolute() and base_dir is not None:
        p = base_dir / p
    if p.is_file():
        text, source = p.read_text(), str(p)
    elif "/" not in ref and resources.files("sitl.scenarios").joinpath(ref).is_file():
        text, source = resources.files("sitl.scenarios").joinpath(ref).read_text(), f"<package>/{ref}"
    else:
        raise CampaignError(f"campaign.scenario: no scenario file {ref!r} (relative to the campaign file) "
                            "and no shipped scenario of that name")
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CampaignError(f"{source}: not valid TOML: {exc}") from None
    scn.from_dict(doc, source)      # validates the base scenario (ScenarioError: exit 2)
    return doc, source


def load_campaign(spec: str) -> Campaign:
    """Parse and check a campaign file (path, or the name of a shipped campaign)."""
    text, source, base_dir = _read_campaign_text(spec)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CampaignError(f"{source}: not valid TOML: {exc}") from None
    return from_dict(doc, source, base_dir)


def from_dict(doc: dict, source: str = "<dict>", base_dir: Path | None = None) -> Campaign:
    _check_keys(doc, {"campaign", "grid", "random"}, source)
    for k in ("campaign", "grid", "random"):
        if not isinstance(doc.get(k, {}), dict):
            raise CampaignError(f"{source}: [{k}] must be a table")
    meta = doc.get("campaign", {})
    _check_keys(meta, {"name", "description", "scenario", "seed", "mode", "histories", "envelope_bucket_s"},
                f"{source}: [campaign]")

    def get(key, default, kind):
        v = meta.get(key, default)
        if kind is int and (isinstance(v, bool) or not isinstance(v, int)):
            raise CampaignError(f"{source}: campaign.{key} must be an integer, got {v!r}")
        if kind is float and (not _is_number(v) or not math.isfinite(v)):
            raise CampaignError(f"{source}: campaign.{key} must be a number, got {v!r}")
        if kind is str and not isinstance(v, str):
            raise CampaignError(f"{source}: campaign.{key} must be a string, got {v!r}")
        return kind(v)

    name = get("name", Path(source).stem, str)
    if not name or any(c in name for c in "/\\") or name.startswith("."):
        raise CampaignError(f"{source}: campaign.name {name!r} must be a plain name (used for the directory)")
    seed = get("seed", 0, int)
    if seed < 0:
        raise CampaignError(f"{source}: campaign.seed must be >= 0, got {seed}")
    try:
        mode = Mode(get("mode", Mode.IN_PROCESS.value, str))
        histories = Histories(get("histories", Histories.NONE.value, str))
    except ValueError as exc:
        raise CampaignError(f"{source}: {exc} (mode: in-process | two-process; "
                            "histories: none | failed | all)") from None
    bucket_s = get("envelope_bucket_s", 0.2, float)
    if not 1e-3 <= bucket_s <= 1e3:
        raise CampaignError(f"{source}: campaign.envelope_bucket_s must be in [0.001, 1000] s, got {bucket_s}")
    scenario_ref = meta.get("scenario")
    if scenario_ref is not None and not isinstance(scenario_ref, str):
        raise CampaignError(f"{source}: campaign.scenario must be a file name")
    scenario_doc, scenario_source = _scenario_doc(scenario_ref, base_dir)

    grid = tuple((n, _axis(n, v, "grid"))
                 for n, v in _flatten(doc.get("grid", {}), "", lambda d: set(d) == {"linspace"}))
    rnd = dict(doc.get("random", {}))
    draws = rnd.pop("draws", 0)
    if isinstance(draws, bool) or not isinstance(draws, int) or draws < 0:
        raise CampaignError(f"{source}: random.draws must be an integer >= 0, got {draws!r}")
    random = []
    for n, v in _flatten(rnd, "", lambda d: len(d) == 1 and next(iter(d)) in _DISTRIBUTIONS):
        names = [f"coef.{c}" for c in COEFFICIENTS] if n == "coef" else [n]
        random += [(m, _draw(m, v, "random")) for m in names]
    names = [n for n, _ in grid] + [n for n, _ in random]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise CampaignError(f"{source}: factor(s) {dup} set more than once (grid and random)")
    if random and not draws:
        raise CampaignError(f"{source}: random factors given but random.draws = 0")
    if draws and not random:
        raise CampaignError(f"{source}: random.draws = {draws} but no random factor to draw")
    return Campaign(name=name, description=get("description", "", str), source=source,
                    scenario_doc=scenario_doc, scenario_source=scenario_source, seed=seed, mode=mode,
                    histories=histories, bucket_s=bucket_s, grid=grid, draws=draws, random=tuple(random))


def case_id(scenario_doc: dict, factors: dict, mode: Mode, bucket_s: float) -> str:
    """Stable id: SHA-256 of the canonical JSON of everything that determines the result."""
    blob = json.dumps({"scenario": scenario_doc, "factors": factors, "mode": Mode(mode).value,
                       "envelope_bucket_s": bucket_s}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def expand(c: Campaign) -> list[Case]:
    """Every case: the grid's product (first axis outermost) × draws 0..draws-1 (innermost).

    Draw d of factor f comes from ``numpy.random.default_rng([seed, d, crc32(f)])``: the same
    for every grid point and independent of the other factors listed.
    """
    names = [n for n, _ in c.grid]
    cases: list[Case] = []
    seen: dict[str, int] = {}
    for combo in itertools.product(*(vals for _, vals in c.grid)):
        for d in (range(c.draws) if c.draws else (None,)):
            f = copy.deepcopy(dict(zip(names, combo, strict=True)))
            if d is not None:
                f["draw"] = d
                for name, draw in c.random:
                    f[name] = draw.sample(np.random.default_rng([c.seed, d, zlib.crc32(name.encode())]))
            cid = case_id(c.scenario_doc, f, c.mode, c.bucket_s)
            if cid in seen:
                raise CampaignError(f"{c.source}: cases {seen[cid]} and {len(cases)} are the same flight "
                                    f"({Case(0, cid, f).label()})")
            seen[cid] = len(cases)
            cases.append(Case(len(cases), cid, f))
    return cases


# ----------------------------------------------------------------------------- one case

def case_document(base: dict, factors: dict) -> dict:
    """The scenario document of a case: the base document with the factors written in."""
    doc = copy.deepcopy(base)
    scales = []
    for name, v in factors.items():
        head, _, rest = name.partition(".")
        if name in ("controller", "draw") or head in ("coef", "param"):
            continue
        if name in ("rate_hz", "duration_s"):
            doc.setdefault("scenario", {})[name] = v
        elif name == "uncertainty":
            doc.setdefault("uncertainty", {})["magnitude"] = v
        elif name == "signs":
            doc.setdefault("uncertainty", {})["signs"] = dict(zip(COEFFICIENTS, v, strict=True))
        elif head == "initial":
            doc.setdefault("initial", {})[rest] = v
        elif head == "pulse":
            doc.setdefault("disturbance", {}).setdefault("pulse", {})[rest] = v
        elif head == "disturbance":
            loop, _, what = rest.partition(".")
            if what == "scale":
                scales.append((loop, v))
                continue
            i, _, key = what.partition(".")
            terms = doc.setdefault("disturbance", {}).get(loop, [])
            if int(i) >= len(terms):
                raise CampaignError(f"factor {name}: the scenario has {len(terms)} disturbance.{loop} term(s)")
            terms[int(i)][key] = v
    for loop, s in scales:          # after the per-term edits
        for term in doc.get("disturbance", {}).get(loop, []):
            term["amplitude"] = term.get("amplitude", 0.0) * s
    return doc


def build_case(base: dict, factors: dict, source: str = "<campaign case>"):
    """(Scenario, ControllerParams) of a case; ScenarioError/ParameterError when invalid."""
    from autopilot.controller import ControllerKind, ControllerParams
    from sitl import aircraft
    from sitl import scenario as scn

    assert aircraft.COEFFICIENTS == COEFFICIENTS
    sc = scn.from_dict(case_document(base, factors), source)
    coef = {k[5:]: v for k, v in factors.items() if k.startswith("coef.")}
    if coef:
        true = sc.aircraft.replace(**{c: getattr(sc.nominal, c) * (1.0 + d) for c, d in coef.items()})
        sc = dataclasses.replace(sc, aircraft=true)
    params = ControllerParams(kind=ControllerKind.parse(factors.get("controller", "eso")))
    for k, v in factors.items():
        if k.startswith("param."):
            params = params.with_parameter(k[6:], v)
    return sc, params


def plan(c: Campaign) -> list[Case]:
    """Expanded cases, each built once here so a bad value stops the campaign before it flies."""
    from sitl.parameters import ParameterError
    from sitl.scenario import ScenarioError

    cases = expand(c)
    for case in cases:
        if c.mode is Mode.TWO_PROCESS:
            bad = [n for n in case.factors if n.startswith("coef.")]
            if bad:
                raise CampaignError(f"case {case.index}: factor(s) {bad} cannot be flown two-process yet "
                                    "(the scenario file has only sign corners); use mode = \"in-process\"")
        try:
            build_case(c.scenario_doc, case.factors)
        except (ScenarioError, ParameterError, CampaignError) as exc:
            raise CampaignError(f"case {case.index} ({case.label()}): {exc}") from None
    return cases


@dataclass(frozen=True)
class CaseSpec:
    """Everything a worker needs to fly one case (picklable, small)."""

    case: Case
    scenario_doc: dict
    mode: str
    bucket_s: float
    histories: str
    history_dir: str | None     # the worker writes kept histories here; None: it returns them


_FLIGHT_CODE = ("sitl", "autopilot", "scripts/flight.py", "scripts/launcher.py", "telemetry/metrics.py",
                "telemetry/history.py")


@functools.cache
def code_digest() -> str:
    """SHA-1 (12 hex) of the flight code this process runs: recorded with every result."""
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha1()
    for part in _FLIGHT_CODE:
        p = root / part
        for f in sorted(p.glob("*.py")) if p.is_dir() else [p]:
            h.update(f.name.encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:12]


def envelope(sim: np.ndarray, ap: np.ndarray, bucket_s: float) -> dict[str, np.ndarray]:
    """Per time bucket [k·bucket_s, (k+1)·bucket_s): min/max of h − h_d [m] and δ1 [deg]."""
    from autopilot import signals as sig
    from telemetry import history as hc

    n = min(len(sim), len(ap))
    t = sim[:n, hc.C_T]
    e = sim[:n, hc.C_H] - ap[:n, sig.H_D]
    d1 = sim[:n, hc.C_D1] * R2D
    b = np.floor(t / bucket_s + 1e-9).astype(np.int64) if n else np.zeros(0, np.int64)
    size = int(b[-1]) + 1 if n else 0
    out = {k: np.full(size, np.nan) for k in ("e_min_m", "e_max_m", "d1_min_deg", "d1_max_deg")}
    if n:
        starts = np.flatnonzero(np.r_[True, b[1:] != b[:-1]])
        idx = b[starts]
        out["e_min_m"][idx] = np.minimum.reduceat(e, starts)
        out["e_max_m"][idx] = np.maximum.reduceat(e, starts)
        out["d1_min_deg"][idx] = np.minimum.reduceat(d1, starts)
        out["d1_max_deg"][idx] = np.maximum.reduceat(d1, starts)
    out["bucket_s"] = np.array(bucket_s)
    return out


def _fly_two_process(spec: CaseSpec, sc, params):
    import tomli_w

    from scripts import launcher
    from telemetry import rundir

    doc = case_document(spec.scenario_doc, spec.case.factors)
    text = tomli_w.dumps(doc)
    if tomllib.loads(text) != doc:      # the child processes must load exactly this scenario
        raise RuntimeError("case scenario does not round-trip through TOML")
    with tempfile.TemporaryDirectory(prefix=f"saucer-case-{spec.case.case_id}-") as tmp:
        path = Path(tmp) / "scenario.toml"
        path.write_text(text)
        # not pinned: cases run in parallel, and each would pick the same "idlest" CPU. A
        # stopped case is flown again on resume and its run directory is this temporary one:
        # its children have nothing to write, so a stop kills them at once (measured: two
        # flights writing 10 s of histories each at once took the launchers 0.7 s of the 1 s)
        summary, out, _ = launcher.fly_two_process(sc, params, str(path), str(Path(tmp) / "run"),
                                                   pin_cpu=None, stop_grace_s=0.0,
                                                   stop_event=_worker_stop_event)
        _, sim = rundir.read_sim(out)
        _, ap, _ = rundir.read_autopilot(out)
    return sim, ap, bool(summary["diverged"])


def fly_case(spec: CaseSpec) -> dict:
    """Fly one case (in a worker). Never raises for the case's own failures: they are rows."""
    from telemetry import metrics as tm

    t0 = time.perf_counter()
    res: dict = {"case_id": spec.case.case_id, "index": spec.case.index, "metrics": {}, "envelope": None,
                 "error": None, "histories": None, "code_digest": code_digest()}
    sim = ap = None
    try:
        sc, params = build_case(spec.scenario_doc, spec.case.factors, f"<case {spec.case.case_id}>")
        if spec.mode == Mode.TWO_PROCESS.value:
            sim, ap, div = _fly_two_process(spec, sc, params)
        else:
            from scripts.flight import fly_compiled

            r = fly_compiled(sc, params)
            sim, ap, div = r.sim, r.ap, bool(r.metrics["diverged"])
        n = min(len(sim), len(ap))
        sim, ap = sim[:n], ap[:n]
        res["metrics"] = tm.compute(sim, ap, div, sc.duration_s, sc.disturbances.pulse_start_s)
        res["envelope"] = envelope(sim, ap, spec.bucket_s)
        res["status"] = Status.DIVERGED.value if div else Status.OK.value
    except Exception as exc:  # noqa: BLE001 - a failing case is a result of the campaign, not its end
        tb = traceback.format_exception(type(exc), exc, exc.__traceback__)
        res["status"] = Status.ERROR.value
        res["error"] = f"{type(exc).__name__}: {exc} | {''.join(tb[-3:]).strip()[-600:]}"
    keep = spec.histories == Histories.ALL.value or (spec.histories == Histories.FAILED.value
                                                     and res["status"] != Status.OK.value)
    if keep and sim is not None:
        if spec.history_dir:
            write_history(Path(spec.history_dir), spec.case, sim, ap, res["metrics"])
            res["history_written"] = True
        else:
            res["histories"] = (sim, ap)
    res["wall_seconds"] = time.perf_counter() - t0
    return res


def write_history(hist_dir: Path, case: Case, sim, ap, metrics: dict) -> Path:
    """histories/<id>/ as a run directory (telemetry.rundir), renamed into place when complete."""
    from telemetry import rundir

    final = hist_dir / case.case_id
    part = hist_dir / f"{case.case_id}.partial-{os.getpid()}"
    rundir.write(part, sim, ap, metrics, {"case": {"index": case.index, "case_id": case.case_id,
                                                   "factors": case.factors}})
    if final.exists():
        shutil.rmtree(final)
    os.replace(part, final)
    return final


# ----------------------------------------------------------------------------- the store

def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class Store:
    """A campaign directory (layout in the module docstring); one runner at a time (flock)."""

    RESULTS = "results.jsonl"

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self._lock = None
        self.dropped_torn_line = False
        self.skipped_lines = 0

    def __enter__(self) -> Store:
        if self.root.exists() and not self.root.is_dir():
            raise CampaignError(f"campaign directory {self.root} exists and is not a directory")
        (self.root / "envelopes").mkdir(parents=True, exist_ok=True)
        self._lock = open(self.root / ".lock", "w")
        try:
            import fcntl

            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except ImportError:  # pragma: no cover - no flock (Windows): one runner is on trust
            pass
        except OSError:
            self._lock.close()
            raise CampaignError(f"another campaign runner is using {self.root}") from None
        return self

    def __exit__(self, *exc) -> None:
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    def clear(self) -> None:
        for name in (self.RESULTS, "results.csv", "results.parquet", "campaign.json"):
            (self.root / name).unlink(missing_ok=True)
        for d in ("envelopes", "histories", "report"):
            shutil.rmtree(self.root / d, ignore_errors=True)
        (self.root / "envelopes").mkdir(parents=True, exist_ok=True)

    def rows(self) -> list[dict]:
        """Every row of the log in order; a torn last line (crash mid-write) is cut off."""
        path = self.root / self.RESULTS
        if not path.exists():
            return []
        data = path.read_bytes()
        if data and not data.endswith(b"\n"):
            cut = data.rfind(b"\n") + 1
            with open(path, "r+b") as f:
                f.truncate(cut)
            data = data[:cut]
            self.dropped_torn_line = True
        rows = []
        for line in data.splitlines():
            try:
                rows.append(json.loads(line))
            except ValueError:
                self.skipped_lines += 1
        return rows

    def finished(self, ids: set[str]) -> dict[str, dict]:
        """case id -> its last row, for cases of this campaign that finished (ok or diverged)."""
        out: dict[str, dict] = {}
        for r in self.rows():
            cid = r.get("case_id")
            if cid in ids:
                if r.get("status") in (Status.OK.value, Status.DIVERGED.value):
                    out[cid] = r
                else:
                    out.pop(cid, None)
        return out

    def append(self, row: dict) -> None:
        line = (json.dumps(row, sort_keys=True) + "\n").encode()
        with open(self.root / self.RESULTS, "ab") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())

    def envelope_path(self, cid: str) -> Path:
        return self.root / "envelopes" / f"{cid}.npz"

    def write_envelope(self, cid: str, env: dict) -> None:
        import io

        buf = io.BytesIO()
        np.savez(buf, **env)
        _atomic_write(self.envelope_path(cid), buf.getvalue())

    def read_envelope(self, cid: str) -> dict | None:
        p = self.envelope_path(cid)
        if not p.exists():
            return None
        with np.load(p) as z:
            return {k: z[k] for k in z.files}

    def write_json(self, name: str, obj) -> Path:
        p = self.root / name
        _atomic_write(p, (json.dumps(obj, indent=1, sort_keys=False) + "\n").encode())
        return p

    def write_table(self, rows: list[dict]) -> dict[str, Path]:
        """results.csv (and results.parquet when pyarrow is importable): one row per case."""
        import csv
        import io

        flat = [table_row(r) for r in rows]
        cols: list[str] = []
        for r in flat:
            cols += [k for k in r if k not in cols]
        lead = ["index", "case_id", "status"]
        tail = ["wall_seconds", "code_digest", "error"]
        cols = lead + [c for c in cols if c not in lead + tail] + [c for c in tail if c in cols]
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
        w.writeheader()
        for r in flat:
            w.writerow({k: ("" if r.get(k) is None else (repr(r[k]) if isinstance(r[k], float) else r[k]))
                        for k in cols})
        out = {"csv": self.root / "results.csv"}
        _atomic_write(out["csv"], buf.getvalue().encode())
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError:  # pragma: no cover - CSV is the table; Parquet is a convenience
            return out
        tmp = self.root / f".results.parquet.tmp-{os.getpid()}"
        pq.write_table(pa.Table.from_pylist([{k: r.get(k) for k in cols} for r in flat]), tmp)
        os.replace(tmp, self.root / "results.parquet")
        out["parquet"] = self.root / "results.parquet"
        return out


def table_row(row: dict) -> dict:
    """A log row flattened for the tidy table (signs as a +/-/0 string, metrics as columns)."""
    out = {"index": row["index"], "case_id": row["case_id"], "status": row["status"]}
    for k, v in row.get("factors", {}).items():
        out[k] = format_value(v) if isinstance(v, list) else v
    for k, v in row.get("metrics", {}).items():
        out[k] = v
    out["wall_seconds"] = row.get("wall_seconds")
    out["code_digest"] = row.get("code_digest")
    out["error"] = row.get("error")
    return out


# ----------------------------------------------------------------------------- executors

def _warm_up() -> None:
    """Compile (or load from the disk cache) the flight kernels in this process."""
    from scripts.flight import fly_compiled
    from sitl import scenario

    fly_compiled(dataclasses.replace(scenario.load(), duration_s=0.01))


#: A stopping campaign waits this long for the flights its workers were flying to end [s]:
#: a two-process flight's launcher kills both children within a poll (20 ms) of the stop
#: event; an in-process flight is one compiled call and ends when it ends.
STOP_WAIT_S = 5.0

# In a worker process: the campaign's stop event (set by the runner when it stops).
_worker_stop_event = None


def _worker_init(warm: bool, stop_event=None) -> None:
    global _worker_stop_event
    _worker_stop_event = stop_event
    signal.signal(signal.SIGINT, signal.SIG_IGN)    # Ctrl-C is the parent's to handle
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if warm:
        _warm_up()


def _fly_in_worker(fn, arg):
    """Run one case in a worker, unless the campaign is stopping: a case the pool had queued
    before the stop (futures in its call queue cannot be cancelled) is refused at once. A
    two-process flight under way watches the same event (its launcher's ``stop_event``).

    Not a signal to the workers: raised from a handler in the middle of an in-process flight's
    compiled call, the interrupt came back as a SystemError row (seen); an in-process flight is
    one compiled call, and is left to finish (and is kept)."""
    if _worker_stop_event is not None and _worker_stop_event.is_set():
        raise KeyboardInterrupt
    return fn(arg)


class SerialExecutor:
    """One worker: each case is flown in this process when its turn comes (debuggable)."""

    description = "this process"

    def __init__(self) -> None:
        self._tasks: list[tuple[Future, Any, Any]] = []

    def submit(self, fn, arg) -> Future:
        f: Future = Future()
        self._tasks.append((f, fn, arg))
        return f

    def as_completed(self, futures):
        for f, fn, arg in self._tasks:
            if f.set_running_or_notify_cancel():
                try:
                    f.set_result(fn(arg))
                except KeyboardInterrupt as exc:   # the stop, mid-flight: the case says so
                    f.set_exception(exc)
                    raise
                yield f

    def cancel(self, futures) -> None:
        for f in futures:
            f.cancel()

    def finished_ok(self, f) -> bool:
        return f.done() and not f.cancelled() and f.exception() is None

    def stopped_mid_flight(self, f) -> bool:
        """``f``'s case was being flown when the stop interrupted it."""
        return f.done() and not f.cancelled() and isinstance(f.exception(), KeyboardInterrupt)

    def close(self) -> None:
        pass


class PoolExecutor(SerialExecutor):
    """Local worker processes (fork after the parent's warm-up where the OS has fork)."""

    def __init__(self, workers: int) -> None:
        import multiprocessing as mp

        fork = "fork" in mp.get_all_start_methods()
        if fork:
            _warm_up()
        ctx = mp.get_context("fork" if fork else "spawn")
        self.stop_event = ctx.Event()
        self._workers: list = []
        self.ex = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init,
                                      initargs=(not fork, self.stop_event))
        self.description = f"{workers} local processes"

    def submit(self, fn, arg):
        return self.ex.submit(_fly_in_worker, fn, arg)

    def as_completed(self, futures):
        return _futures_as_completed(futures)

    def cancel(self, futures) -> None:
        """Stop now: cases not started are cancelled (or refused by the worker, if the pool had
        queued them), and the stop event ends the two-process flights under way (their
        launchers poll it: both children's process groups end within 1 s, the future with
        KeyboardInterrupt). Returns once those futures are done (at most STOP_WAIT_S); a
        flight that finished meanwhile keeps its result."""
        # the pool's own map of its processes (ProcessPoolExecutor has no public one; the
        # executor drops it at shutdown, so it is read first): joined in close()
        self._workers = list((getattr(self.ex, "_processes", None) or {}).values())
        self.stop_event.set()
        self.ex.shutdown(wait=False, cancel_futures=True)
        _futures_wait(futures, timeout=STOP_WAIT_S)

    def close(self) -> None:
        self.ex.shutdown(wait=True, cancel_futures=True)
        for w in self._workers:     # after a stop: the shutdown above no longer waits for them
            w.join(timeout=STOP_WAIT_S)


class DaskExecutor:
    """The workers of a Dask ``distributed`` scheduler (its own scheduling; we only submit)."""

    def __init__(self, address: str, timeout_s: float = 30.0) -> None:
        try:
            from distributed import Client
        except ImportError as exc:  # pragma: no cover - a declared dependency
            raise CampaignError(f"--scheduler needs the 'distributed' package: {exc}") from None
        try:
            self.client = Client(address, timeout=f"{timeout_s}s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise CampaignError(f"cannot connect to the Dask scheduler {address!r}: {exc}") from None
        n = len(self.client.scheduler_info().get("workers", {}))
        self.description = f"Dask scheduler {address} ({n} workers)"

    def submit(self, fn, arg):
        return self.client.submit(fn, arg, key=f"saucer-case-{arg.case.case_id}", pure=False)

    def as_completed(self, futures):
        from distributed import as_completed

        return as_completed(futures)

    def cancel(self, futures) -> None:
        self.client.cancel([f for f in futures if f.status != "finished"])

    def finished_ok(self, f) -> bool:
        return f.status == "finished"

    def stopped_mid_flight(self, f) -> bool:
        return False        # the cluster's workers are not ours to signal: cancelled only

    def close(self) -> None:
        self.client.close()


# ----------------------------------------------------------------------------- running

class ProgressBar:
    """One line on stderr: done/total, rate, ETA, failures (redrawn on a terminal)."""

    def __init__(self, name: str, total: int, resumed: int, stream=None) -> None:
        self.stream = stream or sys.stderr
        self.name, self.total, self.done, self.resumed = name, total, resumed, resumed
        self.failed = 0
        self.t0 = time.monotonic()
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._every = max(1, (total - resumed) // 20)
        self.draw(force=True)

    def update(self, status: str) -> None:
        self.done += 1
        self.failed += status != Status.OK.value
        self.draw()

    def draw(self, force: bool = False) -> None:
        flown = self.done - self.resumed
        if not (self.tty or force or flown % self._every == 0 or self.done == self.total):
            return
        dt = time.monotonic() - self.t0
        rate = flown / dt * 60 if dt > 0 and flown else 0.0
        eta = (self.total - self.done) / (rate / 60) if rate else float("nan")
        width = 30
        fill = int(width * self.done / self.total) if self.total else width
        line = (f"campaign {self.name}: [{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total}"
                + (f" ({self.resumed} resumed)" if self.resumed else "")
                + f"  {rate:.1f} flights/min  ETA {eta:.0f} s" * bool(rate) + f"  failed {self.failed}")
        print(("\r" if self.tty else "") + line, end="" if self.tty else "\n", file=self.stream, flush=True)

    def close(self) -> None:
        if self.tty:
            print(file=self.stream, flush=True)


class InterruptGuard:
    """SIGINT/SIGTERM as KeyboardInterrupt, held while a case's record is being written.

    Blocking the signals with ``pthread_sigmask`` is not enough: Python runs its handler at a
    later bytecode boundary, so a signal caught just before the block raised *inside* it
    (a row appended but not yet counted as recorded, then recorded again). The handler here
    decides when it runs: inside :meth:`critical` it only notes the interrupt, which is raised
    when the block ends. Installed only from the main thread (elsewhere a no-op).
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.depth = 0
        self.pending = False
        self.signum: int | None = None   # the first stop signal caught
        self.stopping = False            # :meth:`stop`: later signals are only noted
        self._previous: dict = {}

    def _handler(self, signum, frame) -> None:
        if self.signum is None:
            self.signum = signum
        if self.stopping:
            return
        if self.depth:
            self.pending = True
        else:
            raise KeyboardInterrupt

    def stop(self, signum: int | None = None) -> None:
        """The campaign is stopping (``signum``: the signal, if another handler caught it, as
        the launcher's does in a flight of this process): a second Ctrl-C must not cut the
        stop short (the finished flights are still to be recorded)."""
        self.stopping = True
        if self.signum is None:
            self.signum = signum if signum is not None else signal.SIGINT

    def __enter__(self) -> InterruptGuard:
        import threading

        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                self._previous[s] = signal.signal(s, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self._previous.items():
            signal.signal(s, h)
        self._previous.clear()

    @contextlib.contextmanager
    def critical(self):
        self.depth += 1
        try:
            yield
        finally:
            self.depth -= 1
            if not self.depth and self.pending:
                self.pending = False
                raise KeyboardInterrupt


def default_out(c: Campaign) -> Path:
    return Path(f"campaign-{c.name}")


def _manifest(c: Campaign, cases: list[Case]) -> dict:
    return {"name": c.name, "description": c.description, "source": c.source,
            "scenario_source": c.scenario_source, "seed": c.seed, "mode": c.mode.value,
            "histories": c.histories.value, "envelope_bucket_s": c.bucket_s, "draws": c.draws,
            "grid": [[n, list(v)] for n, v in c.grid],
            "random": [[n, d.kind, list(d.args)] for n, d in c.random],
            "scenario": c.scenario_doc,
            "cases": [{"index": k.index, "case_id": k.case_id, "factors": k.factors} for k in cases]}


def _pulse(doc: dict, cases: list[Case]):
    """(start, duration) [s] of the pitch-moment pulse when every case has the same one."""
    p = doc.get("disturbance", {}).get("pulse", {})
    seen = {(k.factors.get("pulse.start_s", p.get("start_s", 0.0)),
             k.factors.get("pulse.duration_s", p.get("duration_s", 0.0))) for k in cases
            if k.factors.get("pulse.moment_Nm", p.get("moment_Nm", 0.0))}
    if len(seen) == 1:
        start, duration = seen.pop()
        return (float(start), float(duration)) if duration else None
    return None


def run_campaign(c: Campaign, out_dir: str | Path | None = None, *, workers: int | None = None,
                 scheduler: str | None = None, histories: Histories | None = None,
                 max_cases: int | None = None, fresh: bool = False, progress: bool = False,
                 report: bool = True, cases: list[Case] | None = None) -> dict:
    """Fly every unfinished case of ``c`` and write the table (and the report).

    Resumable: finished cases (in ``out_dir/results.jsonl``) are never flown again. An
    interrupt (SIGINT or SIGTERM, see :class:`InterruptGuard`) stops at once: nothing more is
    submitted, the flights under way are stopped (local workers get SIGTERM; a two-process
    flight's launcher ends both children's process groups within 1 s) and flown again on
    resume, every case finished before is kept, and the table is written; the result has
    ``interrupted``, ``stopped_by`` (the signal), ``stopped_mid_flight`` and ``exit_status``
    (128 + the signal). ``cases`` restricts the run to some of the cases.
    """
    all_cases = plan(c)
    cases = all_cases if cases is None else cases
    out = Path(out_dir) if out_dir is not None else default_out(c)
    hist = histories or c.histories
    with Store(out) as store, InterruptGuard() as guard:
        if fresh:
            store.clear()
        store.write_json("campaign.json", _manifest(c, all_cases))
        ids = {k.case_id for k in cases}
        done = store.finished(ids)
        resumed = len(done)
        stale = sum(1 for r in done.values() if r.get("code_digest") != code_digest())
        todo = [k for k in cases if k.case_id not in done]
        if max_cases is not None:
            todo = todo[:max_cases]
        by_id = {k.case_id: k for k in cases}
        flown: list[str] = []
        stopped: list[str] = []       # cases whose flight the stop cut short (flown again on resume)
        interrupted = False
        bar = ProgressBar(c.name, len(done) + len(todo), resumed) if progress else None
        t0 = time.perf_counter()

        def commit(res: dict) -> None:
            with guard.critical():      # a Ctrl-C lands between two cases, never inside one's record
                _commit(res)

        def _commit(res: dict) -> None:
            case = by_id[res["case_id"]]
            if res["envelope"] is not None:
                store.write_envelope(case.case_id, res["envelope"])
            if res.get("histories") is not None:
                write_history(out / "histories", case, *res["histories"], res["metrics"])
            row = {"case_id": case.case_id, "index": case.index, "campaign": c.name, "mode": c.mode.value,
                   "status": res["status"], "factors": case.factors, "metrics": res["metrics"],
                   "error": res["error"], "wall_seconds": res["wall_seconds"], "code_digest": res["code_digest"]}
            store.append(row)
            if row["status"] != Status.ERROR.value:
                done[case.case_id] = row
            flown.append(case.case_id)
            if bar:
                bar.update(row["status"])

        def failed_future(case: Case, exc: BaseException) -> dict:
            return {"case_id": case.case_id, "envelope": None, "status": Status.ERROR.value, "metrics": {},
                    "error": f"{type(exc).__name__}: {exc}", "wall_seconds": 0.0, "code_digest": code_digest()}

        executor = None
        try:
            if todo:
                if scheduler:
                    executor = DaskExecutor(scheduler)
                else:
                    n = workers or os.cpu_count() or 1
                    n = min(n, len(todo))
                    executor = SerialExecutor() if n == 1 else PoolExecutor(n)
                (out / "histories").mkdir(exist_ok=True)
                local = not scheduler
                specs = {k.case_id: CaseSpec(k, c.scenario_doc, c.mode.value, c.bucket_s, hist.value,
                                             str(out / "histories") if local else None) for k in todo}
                t0 = time.perf_counter()
                futs = {executor.submit(fly_case, s): by_id[cid] for cid, s in specs.items()}
                try:
                    for f in executor.as_completed(list(futs)):
                        try:
                            res = f.result()
                        except Exception as exc:  # noqa: BLE001 - a lost worker: an error row, re-flown later
                            res = failed_future(futs[f], exc)
                        commit(res)
                except KeyboardInterrupt as exc:
                    interrupted = True
                    guard.stop(getattr(exc, "signum", None))
                    executor.cancel(list(futs))
                    recorded = set(flown)     # filled inside commit's deferred-signal block
                    for f, case in futs.items():        # flights that ended meanwhile are kept
                        if case.case_id in recorded:
                            continue
                        if executor.finished_ok(f):
                            commit(f.result())
                        elif executor.stopped_mid_flight(f):
                            stopped.append(case.case_id)
        except KeyboardInterrupt as exc:
            interrupted = True
            guard.stop(getattr(exc, "signum", None))
        finally:
            if executor is not None:
                executor.close()
            if bar:
                bar.close()
        flying_s = time.perf_counter() - t0
        rows = [done[k.case_id] for k in all_cases if k.case_id in done]
        tables = store.write_table(rows)
        counts = {s.value: sum(1 for r in rows if r["status"] == s.value) for s in Status}
        errors = [cid for cid in flown if cid not in done]
        counts[Status.ERROR.value] = len(errors)
        result = {"campaign": c.name, "out_dir": str(out), "mode": c.mode.value,
                  "executor": executor.description if executor else "none (nothing to fly)",
                  "cases": len(all_cases), "selected": len(cases), "finished": len(rows),
                  "resumed": resumed, "flown": len(flown), "flown_ids": flown,
                  "pending": len(cases) - sum(1 for k in cases if k.case_id in done),
                  "status_counts": counts, "interrupted": interrupted,
                  "stopped_by": signal.Signals(guard.signum).name if interrupted else None,
                  "exit_status": 128 + guard.signum if interrupted else None,
                  "stopped_mid_flight": stopped,
                  "failed": [{"index": r["index"], "case_id": r["case_id"], "status": r["status"],
                              "factors": r["factors"]} for r in rows if r["status"] != Status.OK.value]
                  + [{"index": by_id[cid].index, "case_id": cid, "status": Status.ERROR.value,
                      "factors": by_id[cid].factors} for cid in errors],
                  "flying_wall_seconds": flying_s,
                  "flights_per_minute": len(flown) / flying_s * 60 if flown and flying_s > 0 else None,
                  "resumed_from_other_code": stale, "code_digest": code_digest(),
                  "dropped_torn_line": store.dropped_torn_line,
                  "tables": {k: str(v) for k, v in tables.items()}}
        if report and not interrupted and rows:
            from telemetry import campaign_report

            rep = campaign_report.make_report(rows, store.read_envelope, out / "report",
                                              title=f"Campaign {c.name}", description=c.description,
                                              pulse=_pulse(c.scenario_doc, cases))
            result["report"] = {k: (str(v) if isinstance(v, Path) else [str(x) for x in v])
                                for k, v in rep.items() if k != "summary"}
            result["summary"] = rep["summary"]
    return result


# ----------------------------------------------------------------------------- benchmark

def _cpu_seconds() -> float:
    try:
        import resource
    except ImportError:  # pragma: no cover - not POSIX
        return float("nan")
    return sum(u.ru_utime + u.ru_stime for u in (resource.getrusage(resource.RUSAGE_SELF),
                                                  resource.getrusage(resource.RUSAGE_CHILDREN)))


def bench(n_flights: int = 12, worker_counts=(1, 2), duration_s: float | None = None, repeat: int = 1) -> dict:
    """Campaign throughput (flights/min, in-process) with each worker count, in one run.

    Flies ``n_flights`` cases spread evenly over the corners64 campaign (so all three
    controllers) through the real runner (pool, envelopes, resume log) into a temporary
    directory, for each worker count in turn, ``repeat`` times interleaved; the figure per
    worker count is the median. The machine is shared: compare within one run only.
    """
    import statistics

    c = load_campaign("corners64")
    if duration_s is not None:
        c = dataclasses.replace(c, grid=c.grid + (("duration_s", (float(duration_s),)),))
    cases = plan(c)
    step = max(1, len(cases) // n_flights)
    chosen = cases[::step][:n_flights]
    _warm_up()
    walls: dict[int, list[float]] = {w: [] for w in worker_counts}
    cpus: dict[int, list[float]] = {w: [] for w in worker_counts}
    load0 = os.getloadavg() if hasattr(os, "getloadavg") else None
    for _ in range(repeat):
        for w in worker_counts:
            cpu0 = _cpu_seconds()
            with tempfile.TemporaryDirectory(prefix="saucer-bench-") as tmp:
                r = run_campaign(c, tmp, workers=w, report=False, cases=chosen)
            assert r["flown"] == len(chosen)
            walls[w].append(r["flying_wall_seconds"])
            cpus[w].append(_cpu_seconds() - cpu0)     # pool workers are reaped by now
    runs = []
    for w in worker_counts:
        wall = statistics.median(walls[w])
        runs.append({"workers": w, "flights": len(chosen), "wall_seconds": wall, "all_wall_seconds": walls[w],
                     "flights_per_minute": len(chosen) / wall * 60,
                     # CPU seconds used per wall second: ~w on an idle machine, less when shared
                     "cores_used": statistics.median(cpus[w]) / wall})
    base = runs[0]["flights_per_minute"]
    for x in runs:
        x["speedup"] = x["flights_per_minute"] / base
    sc_dur = duration_s if duration_s is not None else c.scenario_doc.get("scenario", {}).get("duration_s", 100.0)
    return {"flights": len(chosen), "duration_s": float(sc_dur), "cpu_count": os.cpu_count(), "repeat": repeat,
            "load_average_before": load0,
            "controllers": sorted({k.factors.get("controller", "eso") for k in chosen}),
            "runs": runs, "scaling_ratio": runs[-1]["flights_per_minute"] / base}


# ----------------------------------------------------------------------------- command line

def _int_at_least(low: int):
    """argparse type: an integer >= ``low``."""
    def conv(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{s!r} is not an integer") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"{s!r} must be >= {low}")
        return v
    return conv


_positive_int, _count = _int_at_least(1), _int_at_least(0)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="CAMPAIGN", nargs="?",
                   help="campaign TOML, or the name of a shipped one (corners64, smoke)")
    p.add_argument("--out", metavar="DIR", help="campaign directory (default: ./campaign-<name>); "
                                                "an existing one is resumed")
    p.add_argument("--workers", type=_positive_int, metavar="N", help="local processes (default: all cores)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="fly on the workers of this Dask scheduler (e.g. tcp://10.0.0.5:8786)")
    p.add_argument("--mode", choices=[m.value for m in Mode], help="override the campaign's mode")
    p.add_argument("--histories", choices=[h.value for h in Histories],
                   help="keep per-case time histories (run directories) for none, failed or all cases")
    p.add_argument("--max-cases", type=_count, metavar="N", help="fly at most N unfinished cases, then stop")
    p.add_argument("--fresh", action="store_true", help="discard the results already in the directory")
    p.add_argument("--list", action="store_true", help="print the expanded cases and exit")
    p.add_argument("--no-report", action="store_true", help="skip the campaign report")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--bench", action="store_true",
                   help="benchmark: flights/min in-process with 1 and 2 workers (no CAMPAIGN needed)")
    p.add_argument("--bench-flights", type=_positive_int, default=12, metavar="N")
    p.add_argument("--bench-duration", type=float, default=None, metavar="S",
                   help="simulated seconds per benchmark flight (default: the scenario's, 100)")
    p.add_argument("--bench-repeat", type=_positive_int, default=1, metavar="N",
                   help="interleaved repetitions per worker count (median)")


def _cli_bench(args) -> int:
    from scripts.cli import EXIT_OK, _emit

    r = bench(args.bench_flights, (1, 2), args.bench_duration, args.bench_repeat)
    lines = [f"saucer-sitl campaign --bench: {r['flights']} in-process flights of {r['duration_s']:g} s "
             f"({', '.join(r['controllers'])}), {r['cpu_count']} CPUs, median of {r['repeat']}"]
    for x in r["runs"]:
        lines.append(f"  {x['workers']} worker(s): {x['flights_per_minute']:7.1f} flights/min "
                     f"({x['wall_seconds']:.1f} s, {x['cores_used']:.2f} cores busy)")
    lines.append(f"  scaling ratio 2 vs 1: {r['scaling_ratio']:.2f}"
                 + (f"  (load average before: {r['load_average_before'][0]:.2f}; the machine is shared)"
                    if r["load_average_before"] else ""))
    _emit(r, args.json, "\n".join(lines))
    return EXIT_OK


def run_cli(args) -> int:
    from scripts.cli import EXIT_FAILED, EXIT_OK, UsageError, _emit

    if args.bench:
        return _cli_bench(args)
    if not args.file:
        raise UsageError("name a campaign file or a shipped campaign (corners64, smoke), or pass --bench")
    if args.workers and args.scheduler:
        raise UsageError("--workers and --scheduler exclude each other (the cluster sizes itself)")
    try:
        c = load_campaign(args.file)
        if args.mode:
            c = dataclasses.replace(c, mode=Mode(args.mode))
        if args.list:
            cases = plan(c)
            names = list(dict.fromkeys(n for k in cases for n in k.factors))
            human = [f"campaign {c.name}: {len(cases)} cases ({c.mode.value}; scenario {c.scenario_source})"]
            human += [f"  {k.index:5d}  {k.case_id}  {k.label(names)}" for k in cases]
            _emit({"campaign": c.name, "cases": [{"index": k.index, "case_id": k.case_id, "factors": k.factors}
                                                 for k in cases]}, args.json, "\n".join(human))
            return EXIT_OK
        r = run_campaign(c, args.out, workers=args.workers, scheduler=args.scheduler,
                         histories=Histories(args.histories) if args.histories else None,
                         max_cases=args.max_cases, fresh=args.fresh, progress=not args.quiet,
                         report=not args.no_report)
    except CampaignError as exc:
        raise UsageError(str(exc)) from None
    human = [f"saucer-sitl campaign {c.name}: {r['finished']}/{r['cases']} cases finished in {r['out_dir']} "
             f"({r['flown']} flown now on {r['executor']}, {r['resumed']} resumed, {r['pending']} pending)"]
    if r["flights_per_minute"]:
        human.append(f"  {r['flown']} flights in {r['flying_wall_seconds']:.1f} s = "
                     f"{r['flights_per_minute']:.1f} flights/min")
    if r["resumed_from_other_code"]:
        human.append(f"  note: {r['resumed_from_other_code']} resumed case(s) were flown with other flight code "
                     f"than now ({r['code_digest']}); --fresh re-flies everything")
    if r["interrupted"]:
        human.append(f"  interrupted ({r['stopped_by']}): {r['flown']} case(s) flown and recorded now"
                     + (f" ({', '.join(r['flown_ids'])})" if 0 < len(r["flown_ids"]) <= 10 else "")
                     + (f"; stopped mid-flight, not recorded: {', '.join(r['stopped_mid_flight'])}"
                        if r["stopped_mid_flight"] else "")
                     + "; run the same command again to continue")
    for f in r["failed"]:
        human.append(f"  {f['status']}: case {f['index']} {f['case_id']} "
                     f"{Case(f['index'], f['case_id'], f['factors']).label()}")
    if "report" in r:
        human += ["", Path(r["report"]["report_md"]).read_text()]
    human.append(f"table: {', '.join(r['tables'].values())}")
    _emit(r, args.json, "\n".join(human))
    if r["interrupted"]:
        return r["exit_status"]     # 130 / 143: stopped by SIGINT / SIGTERM, as fly
    return EXIT_FAILED if r["failed"] else EXIT_OK
