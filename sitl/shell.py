"""What both process shells share (the simulator's :mod:`sitl.process` and the autopilot's
:mod:`autopilot.process`), so that neither shell imports the other.

Here, not in a core: these end a shell's run and compile its kernels. The warm-up is one
implementation of the in-memory exchange both processes fly before their HIL socket opens;
each side brings its own peer (the simulator a fixed reply, the autopilot its core), so the
simulator side never imports the autopilot.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from sitl.link import hil
from sitl.link.stream import StreamParser
from sitl.scenario import Scenario
from sitl.simulator import SimulatorCore

#: A peer of the warm-up exchange: HIL_STATE frame -> its HIL_ACTUATOR_CONTROLS reply.
Peer = Callable[[bytes], bytes]


def settle(finished, exc: Exception | None = None) -> None:
    """End a shell's run once: the asyncio future ``finished`` gets True, or ``exc``; a second
    call (the flight ended and a signal came, say) does nothing."""
    if finished is not None and not finished.done():
        if exc is None:
            finished.set_result(True)
        else:
            finished.set_exception(exc)


def held_controls_reply(state: bytes) -> bytes:
    """The HIL_ACTUATOR_CONTROLS an autopilot with the default ids would send for ``state``:
    every control 0, the state's time_usec (the simulator side's warm-up peer)."""
    t_us = hil.decode(state).fields[0]
    return hil.encode_hil_actuator_controls(t_us, np.zeros(16), hil.MODE_ARMED_HIL, hil.FLAG_LOCKSTEP, 0,
                                            hil.AUTOPILOT_SYSID, hil.AUTOPILOT_COMPID)


def warm_up_exchange(sc: Scenario, lockstep_peer: Peer, realtime_peer: Peer, *, lockstep: bool | None = None,
                     serial: bool = True) -> None:
    """Compile (or load from the cache) the step paths of one throwaway in-memory exchange
    before the link opens: the simulator core in lockstep (the reply flown in the receive
    call) and in real time (flown on the tick, then a lost state: the peer's gap path), and
    the serial stream parser on a split frame. ``lockstep_peer`` / ``realtime_peer`` answer
    the states (:func:`held_controls_reply`, or an autopilot core's ``receive``).
    ``lockstep`` True / False: that mode only (None: both); ``serial`` False: no parser."""
    if lockstep is not False:
        sim = SimulatorCore(sc)
        sim.receive(lockstep_peer(sim.state_frame()))
    if lockstep is not True:
        sim = SimulatorCore(sc, lockstep=False)
        sim.receive(realtime_peer(sim.state_frame()))
        sim.advance_holding()
        sim.advance_holding()                      # a lost state: the peer's gap path compiles
        sim.receive(realtime_peer(sim.state_frame()))   # now too, not on the first loss mid-flight
    if serial:
        frame, parser = sim.state_frame(), StreamParser()   # a serial link's parser: split, glued, noise
        parser.feed(b"\xfd\x05\x00" + frame[:9])
        parser.feed(frame[9:] + frame)


def warm_up(sc: Scenario, protocol: hil.Protocol = hil.Protocol.STATE, *, lockstep: bool | None = None,
            serial: bool = True) -> None:
    """Compile the simulator's kernels before the link opens: one throwaway in-memory exchange
    (:func:`sitl.shell.warm_up_exchange`) against a fixed reply (the autopilot's kernels are
    the autopilot process's to compile); in sensors mode its step paths too. ``lockstep``
    True / False: that mode's paths only (None: both); ``serial`` False: not the serial
    stream parser (a first run compiles only what its flight reaches)."""
    warm_up_exchange(sc, held_controls_reply, held_controls_reply, lockstep=lockstep, serial=serial)
    if protocol is hil.Protocol.SENSORS:
        if lockstep is not False:
            sim = SimulatorCore(sc, protocol=protocol)
            sim.receive(held_controls_reply(sim.state_frame()))
        if lockstep is not True:
            sim = SimulatorCore(sc, protocol=protocol, lockstep=False)
            sim.receive(held_controls_reply(sim.state_frame()))
            sim.advance_holding()


__all__ = ["Peer", "settle", "held_controls_reply", "warm_up", "warm_up_exchange"]
