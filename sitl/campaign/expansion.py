"""A campaign's cases: the grid × the seeded draws, each case's id, scenario and gains."""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import itertools
import json
import zlib

import numpy as np

from sitl.campaign.spec import COEFFICIENTS, INTENSITIES, Campaign, CampaignError, Case, Mode


def is_px4(factors: dict) -> bool:
    """The case is flown by PX4 (factor ``autopilot = "px4"``), not by our autopilot."""
    return factors.get("autopilot") == "px4"


def case_id(scenario_doc: dict, factors: dict, mode: Mode, bucket_s: float, protocol: str = "state") -> str:
    """Stable id: SHA-256 of the canonical JSON of everything that determines the result (the
    protocol only when it is not HIL_STATE, so the ids of state campaigns stay what they were;
    ``autopilot = "ours"`` is left out for the same reason, while ``"px4"`` is in the factors,
    so a PX4 case never has an "ours" case's id)."""
    if factors.get("autopilot") == "ours":
        factors = {k: v for k, v in factors.items() if k != "autopilot"}
    doc = {"scenario": scenario_doc, "factors": factors, "mode": Mode(mode).value, "envelope_bucket_s": bucket_s}
    if protocol != "state":
        doc["protocol"] = protocol
    blob = json.dumps(doc, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def expand(c: Campaign) -> list[Case]:
    """Every case: the grid's product (first axis outermost) × draws 0..draws-1 (innermost).

    Draw d of factor f comes from ``numpy.random.default_rng([seed, d, crc32(f)])``: the same
    for every grid point and independent of the other factors listed. A PX4 case drops the
    ``controller`` factor (PX4 is the controller), so the controller axis flies it once: the
    repeats are left out, not errors.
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
            if is_px4(f):
                f.pop("controller", None)
            cid = case_id(c.scenario_doc, f, c.mode, c.bucket_s, c.protocol)
            if cid in seen and is_px4(f):
                continue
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
        if name in ("autopilot", "controller", "draw") or head in ("coef", "param", "px4"):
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
        elif head in ("turbulence", "wind"):
            doc.setdefault(head, {})[rest] = v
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


def px4_params(factors: dict) -> dict[str, float]:
    """A PX4 case's ``px4.<NAME>`` factors as ``fly --px4-param`` takes them."""
    return {k[4:]: float(v) for k, v in factors.items() if k.startswith("px4.")}


def build_case(base: dict, factors: dict, source: str = "<campaign case>"):
    """(Scenario, ControllerParams) of a case; ScenarioError/ParameterError when invalid."""
    from autopilot.controller import ControllerParams
    from sitl import aircraft, turbulence
    from sitl import scenario as scn

    assert aircraft.COEFFICIENTS == COEFFICIENTS
    assert turbulence.INTENSITIES == INTENSITIES
    sc = scn.from_dict(case_document(base, factors), source)
    coef = {k[5:]: v for k, v in factors.items() if k.startswith("coef.")}
    if coef:
        true = sc.aircraft.replace(**{c: getattr(sc.nominal, c) * (1.0 + d) for c, d in coef.items()})
        sc = dataclasses.replace(sc, aircraft=true)
    params = ControllerParams.for_controller(factors.get("controller", sc.controller or "eso"))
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
        if is_px4(case.factors):
            bad = [n for n in case.factors if n.startswith(("coef.", "param."))]
            if bad:
                raise CampaignError(f"case {case.index}: factor(s) {bad} do not apply to autopilot = \"px4\" "
                                    "(PX4 flies the scenario file, which has only sign corners, with its own "
                                    "parameters: px4.<NAME>)")
        elif [n for n in case.factors if n.startswith("px4.")]:
            raise CampaignError(f"case {case.index}: px4.* factors need autopilot = \"px4\"")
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
