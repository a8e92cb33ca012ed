"""The link shell of the ground-station endpoint (sans-IO): links, the receive path, the
dispatch table, timers, framing and signing; the MAVLink services are the sibling modules.

Every handler of :data:`HANDLERS` is ``handler(rx, msg)``: the parsed message and its
:class:`~autopilot.ground_station.events.Rx` (the :class:`GroundStation`, the link, the
sender's address and ids, the core's :class:`autopilot.core.Snapshot`). Services change the
link's state through ``rx.gcs`` and queue replies with ``rx.reply``, ``gcs.send``,
``gcs.broadcast`` and ``gcs.text``; nothing is framed until the shell takes it.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mav

from autopilot.controller import CUSTOM_KIND, ControllerKind, ControllerParams
from autopilot.core import Snapshot
from autopilot.gcs_filter import GcsDrop, classify
from autopilot.ground_station import commands, failures, ftp, missions, params, streams, targets
from autopilot.ground_station.events import GcsConfig, Rx
from autopilot.ground_station.statustext import TextLimiter
from autopilot.ground_station.targets import NavMode
from sitl.link.ratelimit import BurstLog
from sitl.link.signing import Signing, Verdict

DROP_LOG_S = 1.0         # a dropped-datagram kind is logged (and told) at most once per this [s wall]
HEARTBEAT_S = 1.0
ESO_ERR_CONVERGED = (2e-3, 2e-2)   # |μ − μ̂| [rad], |q − q̂| [rad/s] for "ESO converged"
ESO_DWELL_US = 1_000_000           # ... held for this long in sim time


@dataclass
class Link:
    name: str
    peer: tuple | None            # where to send; None until a client speaks (udpin)
    fixed: bool                   # peer given (udpout) rather than learnt
    mav: mav.MAVLink              # parser (never verifies: :class:`Signing` does)
    tx: mav.MAVLink               # encoder (the parser itself unless signing)
    interval_s: dict = field(default_factory=dict)
    due: dict = field(default_factory=dict)
    last_rx: float = -math.inf
    heard: bool = False
    upload: dict | None = None    # mission upload in progress
    last_list: float = -math.inf  # when the whole parameter list was last sent [s wall]
    list_next: int = -1           # next parameter index of a list being sent (-1: none)
    list_addr: tuple | None = None
    stats: Counter = field(default_factory=Counter)


class GroundStation:
    """MAVLink 2 ground-station endpoint of the autopilot (no I/O, no clock)."""

    def __init__(self, params: ControllerParams, config: GcsConfig | None = None,
                 defaults: ControllerParams | None = None, signing: Signing | None = None) -> None:
        self.config = config or GcsConfig()
        self.signing = signing
        self._sign_burst = BurstLog("autopilot: GCS signing", DROP_LOG_S, what="rejected message")
        self.params = params
        self.defaults = defaults if defaults is not None else params
        self.rows = params.parameter_table()
        self.index = {r[0]: i for i, r in enumerate(self.rows)}
        self.links: list[Link] = []
        self._out: deque = deque()    # (link, message, destination), framed when taken
        self.list_turn = 0            # link whose parameter list goes next (round robin)
        self.events: deque = deque()  # requests for the core (:meth:`next_event`)
        self._next_hb = -math.inf
        self.flying = False
        self.failsafe = False
        self._eso_inside_since: int | None = None
        self._eso_announced = False
        self.last_snap: Snapshot | None = None
        self.mission: list[missions.Item] = []
        self.mission_seq = 0
        self.mission_active = False
        self.reach_since: int | None = None
        self.target_alt_m: float | None = None
        self.nav_mode = NavMode.SCHEDULE      # what the altitude command follows (:mod:`.modes`)
        self.last_now: float | None = None
        self.stats: Counter = Counter()
        self.dropped: Counter = Counter()     # datagrams dropped unparsed, per GcsDrop kind (all links)
        self._burst = BurstLog("autopilot: GCS link", DROP_LOG_S)   # one line per kind per burst
        self._log: list[str] = []             # lines for the shell's log (pop_log)
        self.texts = TextLimiter()

    # -- links --------------------------------------------------------------------------
    def add_link(self, name: str, peer: tuple | None = None) -> int:
        """A new link (one socket); ``peer`` for udpout, None to learn it from the first datagram."""
        m = mav.MAVLink(None, srcSystem=self.config.sysid, srcComponent=self.config.compid)
        m.robust_parsing = True
        tx = m
        if self.signing is not None:
            tx = mav.MAVLink(None, srcSystem=self.config.sysid, srcComponent=self.config.compid)
            self.signing.setup_encoder(tx, len(self.links))
        link = Link(name, peer, peer is not None, m, tx)
        streams.reset(link)
        self.links.append(link)
        return len(self.links) - 1

    # -- shell API ----------------------------------------------------------------------
    def receive_datagram(self, link_id: int, data: bytes, addr: tuple, now: float,
                         snap: Snapshot) -> GcsDrop | None:
        """Parse one datagram of ``link_id`` from ``addr``; never raises (errors are counted).

        Returns why it was dropped (:mod:`autopilot.gcs_filter`; SIGNING_REJECTED when every
        frame in it failed the signature check), or None."""
        link = self.links[link_id]
        self._observe(snap, now)
        drop, v1 = classify(data, (self.config.sysid, self.config.compid))
        if drop is not None:
            self._dropped(link, drop, now)
            return drop
        if v1:
            link.stats["rx_mavlink1"] += v1
        parser = link.mav
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:   # pymavlink raises on some garbage even when robust
            link.stats["rx_errors"] += 1
            msgs = []
        if parser.buf_len() > 0 or msgs == [] and data:
            # A UDP datagram carries whole frames: a partial one left over is garbage, and must
            # not swallow the start of the next datagram.
            if parser.buf_len() > 0:
                link.stats["rx_errors"] += 1
            parser.buf = bytearray()
            parser.buf_index = 0
            parser.expected_length = mav.HEADER_LEN_V1 + 2
            parser.have_prefix_error = False
        rejected = 0
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                link.stats["rx_errors"] += 1
                continue
            if self.signing is not None:
                verdict = self.signing.check(bytes(m.get_msgbuf()), now)
                if verdict is not Verdict.OK:
                    self._reject(link, m, verdict, addr, now)
                    rejected += 1
                    continue
            try:
                self._on_message(link_id, link, m, addr, now, snap)
            except Exception as exc:   # a malformed field must not kill the link
                link.stats["handler_errors"] += 1
                self.stats[f"handler_error:{type(exc).__name__}"] += 1
        if rejected and rejected == len(msgs):      # the shell logs it as a drop (tlog budget)
            return GcsDrop.SIGNING_REJECTED
        return None

    def _dropped(self, link: Link, kind: GcsDrop, now: float) -> None:
        link.stats["rx_errors"] += 1            # SYS_STATUS errors_comm
        link.stats["drop:" + kind.value] += 1
        self.dropped[kind.value] += 1
        if (line := self._burst.note(kind.value, now)) is not None:
            self._log.append(line)
            self.text(mav.MAV_SEVERITY_WARNING, line.removeprefix("autopilot: "))

    def handle_timer(self, now: float, snap: Snapshot) -> None:
        """Heartbeats, streams, timeouts and mission progress due at ``now``."""
        self._observe(snap, now)
        for line in self._burst.flush(now):
            self._log.append(line)
            self.text(mav.MAV_SEVERITY_WARNING, line.removeprefix("autopilot: "))
        if (note := self.texts.flood_note(now)) is not None:
            self.text(mav.MAV_SEVERITY_WARNING, note)
        self._log.extend(self._sign_burst.flush(now))
        if now >= self._next_hb:
            self._next_hb = now + HEARTBEAT_S if self._next_hb == -math.inf or now - self._next_hb > HEARTBEAT_S \
                else self._next_hb + HEARTBEAT_S
            self.broadcast(streams.heartbeat(self))
        for i, link in enumerate(self.links):
            if not link.fixed and link.peer is not None and now - link.last_rx > self.config.link_timeout_s:
                self.text(mav.MAV_SEVERITY_WARNING, f"GCS link {link.name}: {link.peer[0]}:{link.peer[1]} lost")
                link.peer = None
                link.heard = False
            if link.peer is not None:
                streams.tick(self, i, link, now, snap)

    def get_timer(self) -> float:
        """Wall time [s] at which :meth:`handle_timer` must run next."""
        t = self._next_hb
        for link in self.links:
            if link.peer is not None:
                t = streams.next_due(link, t)
        if self.flying:
            t = min(t, (self.last_now or 0.0) + (0.02 if self.mission_active else 0.1))
        return t

    def datagrams_to_send(self, limit: int | None = None) -> list[tuple[int, bytes, tuple]]:
        """Up to ``limit`` (None: all) framed datagrams (link, bytes, destination), oldest first;
        the messages queued come before the parameter lists in progress."""
        out = []
        n = math.inf if limit is None else limit
        while len(out) < n:
            if self._out:
                link_id, msg, dest = self._out.popleft()
            elif (item := params.next_list_item(self)) is not None:
                link_id, msg, dest = item
            else:
                break
            buf = self._frame(link_id, msg)
            if buf is not None:
                out.append((link_id, buf, dest))
        return out

    def has_output(self) -> bool:
        """Datagrams wait for :meth:`datagrams_to_send`."""
        return bool(self._out) or any(ln.list_next >= 0 for ln in self.links)

    def next_event(self):
        """The next request for the core (ParamsChanged, AltitudeTarget, StoreParams, LoadParams), or None."""
        return self.events.popleft() if self.events else None

    def pop_log(self) -> list[str]:
        """Log lines for the shell's stderr since the last call (dropped datagrams and rejected
        frames, once per burst per kind)."""
        out, self._log = self._log, []
        return out

    def notify(self, severity: int, text: str) -> None:
        """A STATUSTEXT from the shell (e.g. a parameter file could not be written)."""
        self.text(severity, text)

    def load_param_text(self, text: str) -> None:
        """Apply a parameter file read back (MAV_CMD_PREFLIGHT_STORAGE param1 = 0)."""
        params.load_param_text(self, text)

    def report(self) -> dict:
        sg = self.signing
        signing = {"enabled": False} if sg is None else {
            "enabled": True, "key_fingerprint": sg.fingerprint, "streams": len(sg.streams),
            "rejected": {v.value: n for v in Verdict if v is not Verdict.OK
                         if (n := sum(ln.stats[f"rejected_{v.value}"] for ln in self.links))}}
        return {"links": [{"name": ln.name, "peer": f"{ln.peer[0]}:{ln.peer[1]}" if ln.peer else None,
                           **dict(ln.stats)} for ln in self.links],
                "signing": signing, **dict(self.stats), "dropped": dict(self.dropped)}

    # -- for the services -------------------------------------------------------------------
    def install(self, params: ControllerParams) -> None:
        """Take ``params`` as the link's view (the core takes them from the ParamsChanged event)."""
        self.params = params
        self.rows = params.parameter_table()

    def send(self, link_id: int, msg, addr: tuple | None = None) -> None:
        """Queue ``msg`` for ``addr`` (default: the link's peer); framed when the shell takes it."""
        dest = addr if addr is not None else self.links[link_id].peer
        if dest is not None:
            self._out.append((link_id, msg, dest))

    def broadcast(self, msg) -> None:
        for i, link in enumerate(self.links):
            if link.peer is not None:
                self.send(i, msg)

    def text(self, severity: int, text: str) -> None:
        """STATUSTEXT on every link (:class:`.statustext.TextLimiter`: chunked, WARNING and milder rate-limited)."""
        msgs = self.texts.messages(severity, text, self.last_now)
        if not msgs:
            self.stats["statustext_suppressed"] += 1
            return
        self.stats["statustext"] += 1
        for m in msgs:
            self.broadcast(m)

    def _frame(self, link_id: int, msg) -> bytes | None:
        """The MAVLink 2 frame of ``msg`` on ``link_id`` (next sequence number, signed if signing);
        None if it cannot be packed (counted as a handler error: a field out of its range)."""
        link = self.links[link_id]
        tx = link.tx
        if self.signing is not None:
            self.signing.stamp(tx, self.last_now)
        try:
            buf = msg.pack(tx)
        except Exception as exc:   # e.g. struct.error: a value outside its field
            link.stats["handler_errors"] += 1
            self.stats[f"handler_error:{type(exc).__name__}"] += 1
            return None
        tx.seq = (tx.seq + 1) & 0xFF
        link.stats["tx"] += 1
        return bytes(buf)

    # -- signing ------------------------------------------------------------------------
    def _reject(self, link: Link, m, verdict: Verdict, addr, now: float) -> None:
        """Drop a frame that failed :meth:`Signing.check`: count it, log and announce once per burst.

        Nothing else happens: no reply (a rejected COMMAND_LONG gets no ACK, as in ArduPilot),
        no liveness, no peer learnt (an unsigned sender cannot redirect a udpin link)."""
        kind = verdict.value
        link.stats[f"rejected_{kind}"] += 1
        line = self._sign_burst.note(kind, now)
        if line is not None:
            host = f"{addr[0]}:{addr[1]}" if addr else "?"
            self._log.append(f"{line}; e.g. {m.get_type()} from {host} (sysid {m.get_srcSystem()}) "
                             f"on link {link.name}")
            self.text(mav.MAV_SEVERITY_WARNING, f"signing: rejected {kind} {m.get_type()} from {host}")

    # -- vehicle state → announcements ----------------------------------------------------
    def _observe(self, snap: Snapshot, now: float) -> None:
        """Engagement, the failsafe (the core's stale-stream flag, or a non-finite output), ESO
        convergence and mission progress, announced by STATUSTEXT as the snapshot shows them."""
        self.last_now = now
        self.last_snap = snap
        if snap.state is not None and not self.flying and not self.failsafe:
            self.flying = True
            name = self.params.controller if snap.kind == CUSTOM_KIND else ControllerKind(snap.kind).name
            self.text(mav.MAV_SEVERITY_INFO, f"controller {name} engaged at t={snap.time_usec * 1e-6:.3f} s")
        if self.flying and not self.failsafe and snap.stale:
            self.failsafe = True
            self.text(mav.MAV_SEVERITY_CRITICAL,
                      f"failsafe: no HIL_STATE for {snap.hil_silent_s:.1f} s (t={snap.time_usec * 1e-6:.3f} s)")
        elif self.failsafe and not snap.stale:
            self.failsafe = False
            self.text(mav.MAV_SEVERITY_NOTICE, "HIL link regained")
        if snap.out is not None and not all(math.isfinite(v) for v in snap.out):
            if not self.failsafe:
                self.failsafe = True
                self.text(mav.MAV_SEVERITY_CRITICAL, "failsafe: controller output not finite")
        if snap.eso_err is not None and not self._eso_announced:
            inside = abs(snap.eso_err[0]) < ESO_ERR_CONVERGED[0] and abs(snap.eso_err[1]) < ESO_ERR_CONVERGED[1]
            if not inside:
                self._eso_inside_since = None
            elif self._eso_inside_since is None:
                self._eso_inside_since = snap.time_usec
            elif snap.time_usec - self._eso_inside_since >= ESO_DWELL_US:
                self._eso_announced = True
                self.text(mav.MAV_SEVERITY_INFO, f"ESO converged at t={snap.time_usec * 1e-6:.2f} s")
        failures.observe(self, snap)
        if self.mission_active and snap.out is not None:
            missions.progress(self, snap)

    # -- message dispatch ---------------------------------------------------------------
    def _on_message(self, link_id: int, link: Link, m, addr, now: float, snap: Snapshot) -> None:
        src = (m.get_srcSystem(), m.get_srcComponent())
        if src == (self.config.sysid, self.config.compid):
            return   # our own frames looped back
        link.stats["rx_messages"] += 1
        link.last_rx = now
        if not link.fixed and link.peer != addr:
            link.peer = addr
        if not link.heard:
            link.heard = True
            for msgid in link.due:
                link.due[msgid] = now
            if now < self._next_hb:
                self.send(link_id, streams.heartbeat(self))
        handler = HANDLERS.get(m.get_msgId())
        if handler is not None:
            if hasattr(m, "target_system") and m.target_system not in (0, self.config.sysid):
                link.stats["not_for_us"] += 1
                return
            if hasattr(m, "target_component") and m.target_component not in (0, self.config.compid):
                link.stats["not_for_us"] += 1
                return
            handler(Rx(self, link_id, link, addr, snap, src), m)


# ---------------------------------------------------------------------------- link-level messages

def on_heartbeat(rx: Rx, m):
    """A ground station's HEARTBEAT: liveness only (every message counts, :meth:`GroundStation._on_message`)."""


def on_setup_signing(rx: Rx, m):
    """The key is the autopilot's configuration, never set over the link (MAVProxy ``signing setup``)."""
    rx.gcs.text(mav.MAV_SEVERITY_WARNING, "SETUP_SIGNING ignored: the key comes from the autopilot's "
                                       "--signing-key-file or SAUCER_SITL_SIGNING_KEY")


def on_timesync(rx: Rx, m):
    """Answer a TIMESYNC request (tc1 = 0) with the link's wall clock [ns]."""
    if m.tc1 == 0 and rx.gcs.last_now is not None:
        rx.reply(mav.MAVLink_timesync_message(int(rx.gcs.last_now * 1e9), m.ts1))


#: Every message the link understands, and its service: ``handler(rx, msg)``.
#: A message for another system or component (target_system / target_component) is not handled.
HANDLERS = {
    mav.MAVLINK_MSG_ID_HEARTBEAT: on_heartbeat,
    mav.MAVLINK_MSG_ID_SETUP_SIGNING: on_setup_signing,
    mav.MAVLINK_MSG_ID_TIMESYNC: on_timesync,
    mav.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: params.on_param_request_list,
    mav.MAVLINK_MSG_ID_PARAM_REQUEST_READ: params.on_param_request_read,
    mav.MAVLINK_MSG_ID_PARAM_SET: params.on_param_set,
    mav.MAVLINK_MSG_ID_COMMAND_LONG: commands.on_command_long,
    mav.MAVLINK_MSG_ID_COMMAND_INT: commands.on_command_int,
    mav.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: targets.on_set_position_target_global_int,
    mav.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: missions.on_mission_request_list,
    mav.MAVLINK_MSG_ID_MISSION_REQUEST_INT: missions.on_mission_request_int,
    mav.MAVLINK_MSG_ID_MISSION_REQUEST: missions.on_mission_request,
    mav.MAVLINK_MSG_ID_MISSION_COUNT: missions.on_mission_count,
    mav.MAVLINK_MSG_ID_MISSION_ITEM_INT: missions.on_mission_item_int,
    mav.MAVLINK_MSG_ID_MISSION_ITEM: missions.on_mission_item,
    mav.MAVLINK_MSG_ID_MISSION_CLEAR_ALL: missions.on_mission_clear_all,
    mav.MAVLINK_MSG_ID_MISSION_SET_CURRENT: missions.on_mission_set_current,
    mav.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL: ftp.on_file_transfer_protocol,
}
