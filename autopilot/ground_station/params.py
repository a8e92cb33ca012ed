"""The parameter protocol: PARAM_REQUEST_LIST (a cursor, one PARAM_VALUE at a time),
PARAM_REQUEST_READ, PARAM_SET (bounds-checked), MAV_CMD_PREFLIGHT_STORAGE, and ``.parm`` files.

The rows are ``ControllerParams.parameter_table()`` in index order, all REAL32."""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mav

from autopilot.controller import CUSTOM_KIND, ControllerParams
from autopilot.ground_station.events import LoadParams, ParamsChanged, Rx, StoreParams
from autopilot.ground_station.wire import REAL32, cstr, f32
from sitl.parameters import ParameterError

PARAM_LIST_MIN_S = 0.5   # PARAM_REQUEST_LIST answered at most once per this, per link [s wall]


# ---------------------------------------------------------------------------- parameter files

def format_param_file(params: ControllerParams, defaults: ControllerParams | None = None) -> str:
    """MAVProxy/ArduPilot ``.parm`` text (``NAME VALUE`` lines); only changed ones if ``defaults``."""
    base = {r[0]: r[1] for r in defaults.parameter_table()} if defaults is not None else {}
    lines = ["# saucer-sitl autopilot parameters (NAME VALUE; REAL32 on the wire)"]
    for name, value, *_ in params.parameter_table():
        if defaults is None or base.get(name) != value:
            lines.append(f"{name} {value!r}")
    return "\n".join(lines) + "\n"


def parse_param_file(text: str) -> list[tuple[str, float]]:
    """(name, value) pairs of a ``.parm`` file (``NAME VALUE`` or ``NAME,VALUE``) or a QGC
    ``.params`` file (``sysid compid NAME VALUE type``); raises ParameterError on a bad line."""
    out = []
    for no, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.replace(",", " ").split()
        if len(parts) == 5 and parts[0].isdigit():   # QGC: sysid compid name value type
            parts = parts[2:4]
        if len(parts) != 2:
            raise ParameterError(f"parameter file line {no}: expected NAME VALUE, got {raw!r}")
        try:
            out.append((parts[0], float(parts[1])))
        except ValueError:
            raise ParameterError(f"parameter file line {no}: {parts[1]!r} is not a number") from None
    return out


def apply_param_file(params: ControllerParams, text: str) -> ControllerParams:
    """``params`` with every parameter of the file set (bounds checked)."""
    for name, value in parse_param_file(text):
        params = params.with_parameter(name, value)
    return params


# ---------------------------------------------------------------------------- the protocol

def param_value(gcs, i: int) -> mav.MAVLink_param_value_message:
    name, value = gcs.rows[i][0], gcs.rows[i][1]
    return mav.MAVLink_param_value_message(name.encode(), f32(value), REAL32, len(gcs.rows), i)


def on_param_request_list(rx: Rx, m):
    now = rx.gcs.last_now    # one datagram in, len(rows) out: unthrottled, a flood of these is a reply flood
    if now is not None and now - rx.link.last_list < PARAM_LIST_MIN_S:
        rx.link.stats["param_list_throttled"] += 1
        return
    rx.link.last_list = now if now is not None else -math.inf
    rx.link.list_next, rx.link.list_addr = 0, rx.addr    # (re)start the list: sent as it is taken


def next_list_item(gcs):
    """(link, PARAM_VALUE, destination) of the next list entry, links taken in turn; None when done."""
    n = len(gcs.links)
    for j in range(n):
        i = (gcs.list_turn + j) % n
        link = gcs.links[i]
        k = link.list_next
        if k < 0:
            continue
        link.list_next = k + 1 if k + 1 < len(gcs.rows) else -1
        dest = link.list_addr if link.list_addr is not None else link.peer
        if dest is None:
            link.list_next = -1
            continue
        gcs.list_turn = i + 1
        return i, param_value(gcs, k), dest
    return None


def on_param_request_read(rx: Rx, m):
    name = cstr(m.param_id)
    i = m.param_index if m.param_index >= 0 else rx.gcs.index.get(name, -1)
    if 0 <= i < len(rx.gcs.rows):
        rx.reply(param_value(rx.gcs, i))
    else:
        rx.link.stats["param_unknown"] += 1


def on_param_set(rx: Rx, m):
    name = cstr(m.param_id)
    if name not in rx.gcs.index:
        rx.gcs.stats["param_rejected"] += 1
        rx.gcs.text(mav.MAV_SEVERITY_WARNING, f"param set: no parameter {name}")
        return
    if m.param_type != REAL32:
        rx.gcs.stats["param_rejected"] += 1
        rx.gcs.text(mav.MAV_SEVERITY_WARNING, f"param set {name}: type {m.param_type} refused, all are REAL32")
        rx.reply(param_value(rx.gcs, rx.gcs.index[name]))
        return
    if not set_param(rx.gcs, name, float(m.param_value)):
        rx.reply(param_value(rx.gcs, rx.gcs.index[name]))


def set_param(gcs, name: str, value: float, quiet: bool = False) -> bool:
    """Validate and apply; broadcast PARAM_VALUE; True if it changed. On refusal say why.

    A value equal to the current one in float32 changes nothing (a client that writes back
    what it read does not perturb the flight); CTRL_KIND cannot change in flight."""
    i = gcs.index[name]
    old = gcs.rows[i][1]
    if f32(value) == f32(old):
        gcs.broadcast(param_value(gcs, i))
        return True
    if name == "CTRL_KIND" and gcs.flying:
        gcs.text(mav.MAV_SEVERITY_WARNING, "CTRL_KIND: controller cannot change in flight")
        gcs.stats["param_rejected"] += 1
        return False
    lo, hi = gcs.rows[i][2], gcs.rows[i][3]
    try:
        if not math.isfinite(value):
            raise ParameterError(f"param {name}={value} rejected: not finite")
        if not lo <= value <= hi:
            raise ParameterError(f"param {name}={value:g} rejected: outside [{lo:g}, {hi:g}]")
        new = gcs.params.with_parameter(name, value)
    except ParameterError as exc:   # bounds, or a cross-check of the block (e.g. ς2 < ς1)
        why = str(exc)
        gcs.text(mav.MAV_SEVERITY_WARNING, why if why.startswith("param ") else f"param {name} rejected: {why}")
        gcs.stats["param_rejected"] += 1
        return False
    gcs.install(new)
    gcs.events.append(ParamsChanged(new, name, value))
    gcs.stats["param_set"] += 1
    gcs.broadcast(param_value(gcs, i))
    if not quiet:
        gcs.text(mav.MAV_SEVERITY_INFO, f"param {name} = {value:g}")
    return True


def load_param_text(gcs, text: str) -> None:
    """Apply a parameter file read back (MAV_CMD_PREFLIGHT_STORAGE param1 = 0)."""
    try:
        pairs = parse_param_file(text)
    except ParameterError as exc:
        gcs.text(mav.MAV_SEVERITY_ERROR, f"param load: {exc}")
        return
    n = 0
    for name, value in pairs:
        if set_param(gcs, name, value, quiet=True):
            n += 1
    gcs.text(mav.MAV_SEVERITY_INFO, f"params loaded: {n} changed of {len(pairs)}")


def storage(gcs, action: int) -> int:
    """MAV_CMD_PREFLIGHT_STORAGE param1: 1 write the changed parameters (StoreParams), 0 read
    them back (LoadParams), 2 restore the defaults; the MAV_RESULT."""
    if action == 2:
        changed = [r for r, d in zip(gcs.rows, gcs.defaults.parameter_table(), strict=True) if r[1] != d[1]]
        if gcs.flying and any(r[0] == "CTRL_KIND" for r in changed):
            gcs.text(mav.MAV_SEVERITY_WARNING, "param reset refused: CTRL_KIND cannot change in flight")
            return mav.MAV_RESULT_DENIED
        if changed:
            gcs.install(gcs.defaults)
            gcs.events.append(ParamsChanged(gcs.defaults, "*", math.nan))
            for i in range(len(gcs.rows)):
                gcs.broadcast(param_value(gcs, i))
        gcs.text(mav.MAV_SEVERITY_INFO, f"params reset to defaults ({len(changed)} changed)")
        return mav.MAV_RESULT_ACCEPTED
    if action not in (0, 1):
        return mav.MAV_RESULT_UNSUPPORTED
    if not gcs.config.storage:
        gcs.text(mav.MAV_SEVERITY_WARNING, "no parameter file configured (--param-file)")
        return mav.MAV_RESULT_DENIED
    gcs.events.append(StoreParams(format_param_file(gcs.params, gcs.defaults)) if action == 1 else LoadParams())
    return mav.MAV_RESULT_ACCEPTED


def set_mode(gcs, custom_mode: float) -> int:
    """MAV_CMD_DO_SET_MODE: custom_mode = ControllerKind, i.e. CTRL_KIND (not in flight)."""
    kind = int(custom_mode)
    if kind == gcs.params.kind_value:
        return mav.MAV_RESULT_ACCEPTED
    if kind not in ((0, 1, 2, CUSTOM_KIND) if gcs.params.custom else (0, 1, 2)):
        return mav.MAV_RESULT_DENIED
    return mav.MAV_RESULT_ACCEPTED if set_param(gcs, "CTRL_KIND", float(kind)) else mav.MAV_RESULT_DENIED
