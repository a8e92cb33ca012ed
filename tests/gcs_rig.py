"""The in-memory rig of the ground-station tests (tests/test_ground_station*.py): a fake client
that packs real MAVLink 2 frames with pymavlink and parses what the core sends, and flights
flown in memory (SimulatorCore <-> AutopilotCore over HIL bytes) with the core's requests
applied between control steps, as the asyncio shell does."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

from conftest import took
from pymavlink.dialects.v20 import common as mav

from autopilot import ground_station as gs
from autopilot.controller import ControllerParams
from autopilot.core import AutopilotCore
from sitl import scenario
from sitl.simulator import SimulatorCore

ROOT = Path(__file__).resolve().parents[1]
N_PARAMS = len(ControllerParams().parameter_table())


def short(duration_s: float, h_cmd: float = 350.0):
    sc = dataclasses.replace(scenario.load(), duration_s=duration_s, commands=(scenario.Command(0.0, h_cmd),))
    return sc


class Rig:
    """A GroundStation with clients on its links, an optional in-memory flight, a wall clock."""

    def __init__(self, links=1, config=None, params=None, sc=None, fixed=True):
        self.params = params or ControllerParams()
        self.gcs = gs.GroundStation(self.params, config or gs.GcsConfig(storage=True))
        self.addrs = [("127.0.0.1", 14550 + i) for i in range(links)]
        for i in range(links):
            self.gcs.add_link(f"l{i}", self.addrs[i] if fixed else None)
        self.clients = [mav.MAVLink(None, srcSystem=255, srcComponent=190 + i) for i in range(links)]
        self.parsers = [mav.MAVLink(None) for _ in range(links)]
        self.inbox: list[list] = [[] for _ in range(links)]
        self.now = 100.0
        self.sc = sc
        self.core = AutopilotCore(self.params, sc) if sc else AutopilotCore(self.params, short(1.0))
        self.sim = SimulatorCore(sc) if sc else None
        self.applied: list[dict] = []

    # the shell's work
    def snap(self):
        return self.core.snapshot(self.now)

    def pump(self):
        while (ev := self.gcs.next_event()) is not None:
            entry = {"after_time_us": self.core.last_time_usec}
            if isinstance(ev, gs.ParamsChanged):
                self.core.set_params(ev.params)
                self.applied.append(entry | {"event": "param", "name": ev.name, "value": ev.value})
            elif isinstance(ev, gs.AltitudeTarget):
                self.core.set_altitude_target(ev.alt_m)
                self.applied.append(entry | {"event": "altitude", "alt_m": ev.alt_m})
            else:
                self.applied.append(entry | {"event": type(ev).__name__, "ev": ev})
        for link, buf, addr in self.gcs.datagrams_to_send():
            assert addr == (self.addrs[link] if self.gcs.links[link].fixed else addr)
            for m in self.parsers[link].parse_buffer(buf) or []:
                self.inbox[link].append(m)

    def send(self, msg, link=0, addr=None):
        buf = msg.pack(self.clients[link])
        self.clients[link].seq = (self.clients[link].seq + 1) % 256
        self.gcs.receive_datagram(link, bytes(buf), addr or self.addrs[link], self.now, self.snap())
        self.pump()

    def advance(self, dt: float):
        """Run the wall clock ``dt`` seconds forward, firing every timer (the core's too) on time."""
        end = self.now + dt
        while True:
            t_core = self.core.get_timer()
            t = max(min(self.gcs.get_timer(), math.inf if t_core is None else t_core), self.now)
            if t > end:
                break
            self.now = t
            self.core.handle_timer(self.now)
            self.gcs.handle_timer(self.now, self.snap())
            self.pump()
        self.now = end

    def step(self, n: int = 1, clock: bool = False):
        """Fly n control steps (HIL bytes in memory); ``clock``: at ``now``, which arms the
        core's stale-stream failsafe (else the core has no clock and never goes stale)."""
        for _ in range(n):
            frame = self.sim.state_frame()
            reply = self.core.receive(frame, self.now if clock else None)
            assert took(self.sim, reply)

    def take(self, link=0, type_=None):
        """Messages received on ``link`` (of one type, the others stay), oldest first."""
        msgs = self.inbox[link]
        got = [m for m in msgs if type_ is None or m.get_type() == type_]
        self.inbox[link] = [m for m in msgs if not (type_ is None or m.get_type() == type_)]
        return got

    def texts(self, link=0):
        """STATUSTEXTs received, chunks (same non-zero id) joined."""
        out, last_id = [], 0
        for m in self.take(link, "STATUSTEXT"):
            if m.id and m.id == last_id:
                out[-1] += m.text
            else:
                out.append(m.text)
            last_id = m.id
        return out


def cmd_long(cmd, *p, target=(1, 1)):
    p = list(p) + [0.0] * (7 - len(p))
    return mav.MAVLink_command_long_message(target[0], target[1], cmd, 0, *p)


def cmd_int(cmd, frame, p1=0, p2=0, p3=0, p4=0, x=0, y=0, z=0.0):
    return mav.MAVLink_command_int_message(1, 1, frame, cmd, 0, 0, p1, p2, p3, p4, x, y, z)


def acks(rig, link=0):
    return [(m.command, m.result) for m in rig.take(link, "COMMAND_ACK")]


def upload(rig, alts, link=0, frame=mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, hold_s=0.0, radius=0.0):
    rig.send(mav.MAVLink_mission_count_message(1, 1, len(alts)), link)
    for _ in alts:
        req = rig.take(link, "MISSION_REQUEST_INT")
        assert len(req) == 1
        s = req[0].seq
        rig.send(mav.MAVLink_mission_item_int_message(1, 1, s, frame, mav.MAV_CMD_NAV_WAYPOINT, 0, 1,
                                                      hold_s, radius, 0, 0, 473977420, 85455940, alts[s]), link)
    return rig.take(link, "MISSION_ACK")
