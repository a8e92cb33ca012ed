"""Replay a recorded flight through a fresh :class:`autopilot.core.AutopilotCore` and check
it computes every frame it sent, bit for bit (``saucer-sitl replay``).

The core is sans-IO, so its outputs are a function of its calls: the datagrams it was fed
with the clock value ``now`` of each (real time: stepping over gaps, engagement, the stale
timer, TIMESYNC and from it the prediction horizon all read ``now``), the timer calls, and
what the ground stations changed between two steps (parameters, altitude targets). The
autopilot's shell records exactly those calls and what each returned in its journal
(:mod:`telemetry.journal`), with the configuration the core was built with. A lockstep run
would replay from the simulator's ``hil.tlog`` alone; a real-time one needs the
autopilot's own clock, which only the journal has.

The replay builds the core from the journal's header, makes the same calls in the same
order, and compares each returned frame with the recorded one: a reply to a state, a trim
frame of the stale-stream timer, a TIMESYNC request. The first frame that differs is
named by its control step ``k`` (the k-th state answered, 0-based: row k of the
autopilot's history), the state's time_usec, the field (``controls[0]`` is the elevator
δ1LR with the default channel map) and both values.

``overrides`` replay with a parameter changed (from a step on): the recorded frames up to
its first effect still match, and the report names the step where the law flies
differently; "what would this gain have done" is that run's history.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from autopilot.controller import ControllerParams
from autopilot.core import AutopilotCore
from sitl.link import hil
from sitl.scenario import Scenario
from telemetry import rundir
from telemetry.journal import Kind, Record, f64

#: Names of HIL_ACTUATOR_CONTROLS fields in the order of :func:`sitl.link.hil.decode`.
CONTROLS_FIELDS = ("time_usec", "flags", *(f"controls[{i}]" for i in range(16)), "mode")
#: What the channel map's channels drive (the ChannelMap field order).
EFFECTORS = ("elevator δ1LR", "taileron δ2LR", "rudder δ3", "throttle")


@dataclass(frozen=True)
class Override:
    """Replay with parameter ``name`` (MAVLink name) set to ``value`` from control step ``from_step`` on."""

    name: str
    value: float
    from_step: int = 0

    @classmethod
    def parse(cls, text: str) -> Override:
        """``NAME=VALUE`` or ``NAME=VALUE@STEP``; ValueError saying what is wrong."""
        name, sep, rest = text.partition("=")
        if not sep or not name:
            raise ValueError(f"--param {text!r}: expected NAME=VALUE or NAME=VALUE@STEP")
        value_s, at, step_s = rest.partition("@")
        try:
            value = float(value_s)
            step = int(step_s) if at else 0
        except ValueError:
            raise ValueError(f"--param {text!r}: VALUE must be a number and STEP a whole step number") from None
        if not math.isfinite(value) or step < 0:
            raise ValueError(f"--param {text!r}: VALUE must be finite and STEP >= 0")
        return cls(name.strip().upper(), value, step)


@dataclass(frozen=True)
class Difference:
    """The first frame the replay computed differently from the flight."""

    step: int               # control step k (0-based; for a timer frame: the last step answered)
    time_usec: int | None   # the state's time_usec (sim clock) of that step
    record: int             # index of the journal record
    frame: str              # "reply", "trim frame" or "TIMESYNC request"
    signal: str             # field that differs first ("controls[0] (elevator δ1LR)", "seq", "frame", ...)
    recorded: object
    replayed: object

    def line(self) -> str:
        at = f"step {self.step}" + (f" (time_usec={self.time_usec})" if self.time_usec is not None else "")
        return (f"first difference at {at}, {self.frame}, {self.signal}: recorded {self.recorded!r}, "
                f"replayed {self.replayed!r}")


@dataclass(frozen=True)
class ReplayResult:
    reproduced: bool
    mode: str                        # "lockstep" or "realtime"
    steps: int                       # control steps replayed (states answered)
    records: int                     # journal records replayed
    frames_compared: int
    param_changes: int               # recorded ground-station parameter changes applied
    overrides: tuple[Override, ...]
    difference: Difference | None

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["overrides"] = [dataclasses.asdict(o) for o in self.overrides]
        if self.difference is not None:
            diff = self.difference
            d["difference"] = dataclasses.asdict(diff) | {"recorded": rundir.jsonable(diff.recorded),
                                                          "replayed": rundir.jsonable(diff.replayed)}
        return d


def params_from_json(d: dict) -> ControllerParams:
    """ControllerParams from their JSON record (``telemetry.rundir.jsonable``: config.json, the
    journal): a loaded law (``custom``) is loaded again by its name to read its gains' block."""
    d = dict(d)
    gains = d.pop("gains", None)
    params = rundir.from_jsonable(ControllerParams, d)
    if params.custom and gains is not None:
        from autopilot.law import load

        block = load(params.custom).params
        params = dataclasses.replace(params, gains=rundir.from_jsonable(type(block), gains))
    return params


def build_core(header: dict) -> AutopilotCore:
    """A fresh core configured as the journal header says (ValueError / ParameterError when
    the header is not one this version can rebuild)."""
    try:
        sc = rundir.from_jsonable(Scenario, header["scenario"])
        params = params_from_json(header["params"])
        opts = dict(header["core"])
    except KeyError as exc:
        raise ValueError(f"journal header has no {exc.args[0]!r}") from None
    opts["channel_map"] = rundir.from_jsonable(hil.ChannelMap, opts["channel_map"])
    return AutopilotCore(params, sc, **opts)


def _signal(name: str, cmap) -> str:
    if name.startswith("controls["):
        ch = int(name[9:-1])
        for k, eff in enumerate(EFFECTORS):
            if int(cmap[k]) == ch:
                return f"{name} ({eff})"
    return name


def first_field_difference(recorded: bytes, replayed: bytes, cmap) -> tuple[str, object, object]:
    """(signal, recorded value, replayed value) of the first field that differs between two
    frames (decoded; header fields after the payload's); the raw bytes when one does not decode.
    The core's own frames: a signed core's carry the flag and an unfilled block, skipped."""
    a, b = hil.decode(recorded, signed=True), hil.decode(replayed, signed=True)
    if not (isinstance(a, hil.Frame) and isinstance(b, hil.Frame)) or a.msgid != b.msgid:
        return "frame", recorded, replayed
    names = CONTROLS_FIELDS if a.msgid == hil.HIL_ACTUATOR_CONTROLS.msgid else tuple(
        f"field[{i}]" for i in range(len(a.fields)))
    for name, x, y in zip(names, a.fields, b.fields, strict=True):
        if x != y and not (isinstance(x, float) and math.isnan(x) and math.isnan(y)):
            return _signal(name, cmap), x, y
    for name in ("seq", "sysid", "compid"):
        if getattr(a, name) != getattr(b, name):
            return name, getattr(a, name), getattr(b, name)
    return "frame", recorded, replayed   # same fields, other bytes (e.g. -0.0 vs 0.0, a NaN payload)


def replay(header: dict, records: Iterable[Record], overrides: Sequence[Override] = ()) -> ReplayResult:
    """Make the recorded calls on a fresh core; stop at the first frame that differs."""
    core = build_core(header)
    overrides = tuple(overrides)
    pending = sorted(overrides, key=lambda o: o.from_step)
    active: list[Override] = []
    sent: deque[bytes] = deque()      # frames the core queued for the shell (TIMESYNC requests)
    compared = changes = done = 0

    def with_overrides(p: ControllerParams) -> ControllerParams:
        for o in active:
            p = p.with_parameter(o.name, o.value)
        return p

    def result(diff: Difference | None) -> ReplayResult:
        return ReplayResult(diff is None, "lockstep" if core.lockstep else "realtime", len(core.rows), done,
                            compared, changes, overrides, diff)

    def differ(rec_i: int, what: str, recorded: bytes, replayed: bytes, step: int) -> Difference:
        signal, x, y = first_field_difference(recorded, replayed, core.cmap)
        t = core.times_us[step] if 0 <= step < len(core.times_us) else None
        return Difference(step, t, rec_i, what, signal, x, y)

    for i, rec in enumerate(records):
        done = i + 1
        if rec.kind == Kind.RECEIVE:
            if pending and pending[0].from_step <= len(core.rows):
                while pending and pending[0].from_step <= len(core.rows):
                    active.append(pending.pop(0))
                core.set_params(with_overrides(core.params))
            n = len(core.rows)
            try:
                got = core.receive(rec.data, rec.now) or b""
            except Exception as exc:   # the flight's core may have raised here too (recorded: no reply)
                if rec.out:
                    return result(Difference(n, None, i, "reply", "exception", rec.out, repr(exc)))
                continue
            step = len(core.rows) - 1
            compared += bool(rec.out or got)
            if got != rec.out:
                what = "reply"
                if not rec.out or not got:
                    return result(Difference(max(step, n), None, i, what, "frame", rec.out, got))
                return result(differ(i, what, rec.out, got, step))
            sent.extend(core.datagrams_to_send())
        elif rec.kind == Kind.SENT:
            compared += 1
            got = sent.popleft() if sent else b""
            if got != rec.out:
                return result(differ(i, "TIMESYNC request", rec.out, got, len(core.rows) - 1))
        elif rec.kind == Kind.TIMER:
            got = core.handle_timer(rec.now) or b""
            compared += bool(rec.out or got)
            if got != rec.out:
                return result(differ(i, "trim frame", rec.out, got, len(core.rows) - 1))
        elif rec.kind == Kind.PARAMS:
            changes += 1
            core.set_params(with_overrides(params_from_json(json.loads(rec.data))))
        elif rec.kind == Kind.ALTITUDE:
            core.set_altitude_target(f64(rec.data))
    if sent:
        return result(differ(done, "TIMESYNC request", b"", sent[0], len(core.rows) - 1))
    return result(None)


__all__ = ["Difference", "Override", "ReplayResult", "build_core", "first_field_difference", "replay"]
