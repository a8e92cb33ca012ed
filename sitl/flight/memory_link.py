"""The two cores linked in memory through the relay's link model, on the simulation clock.

A discrete-event loop with exact delays: the real-time protocol (simulator in real-time
mode, autopilot without the lockstep flag) as the processes fly it, deterministic for a
seed, no sockets and no machine load (``saucer-sitl faults --in-memory``).
"""

from __future__ import annotations

from sitl.flight.link_model import DOWN, UP, RelayCore
from sitl.flight.tracking import after_gap, tracking


def fly_link(sc, params, up, down=None, seed: int = 1, stale_timeout_s: float = 0.5, loop_delay_us: int = 0,
             outage_at_s: float | None = None, outage_s: float = 0.2, restart: bool = True, **core_options) -> dict:
    """Fly the real-time protocol in memory through :class:`~sitl.flight.link_model.RelayCore`.

    Both cores run as in the processes (simulator in real-time mode, autopilot without the
    lockstep flag, its stale-stream timer driven), on the simulation clock with exact
    delays: a discrete-event loop, deterministic for a seed, no sockets and no machine load.
    A datagram due exactly at a tick is delivered before it. The simulator core is driven as
    its shell drives it (:meth:`~sitl.simulator.SimulatorCore.get_timer` /
    :meth:`~sitl.simulator.SimulatorCore.handle_timer`, what it hands out posted at once):
    it re-sends its state every 50 ms until the first actuator arrives, then re-sends the
    then-current state and starts its clock at that instant; TIMESYNC answers go back at once,
    stamped with the continuous simulation clock. ``core_options`` go to
    :class:`autopilot.core.AutopilotCore` (e.g. ``engage_hold_s``). ``loop_delay_us``: a constant
    loop delay D (:mod:`sitl.loop_delay`): the simulator flies each actuator at its time_usec + D
    and the autopilot predicts over D (``LINK_DELAY_MS``); 0: none (the newest actuator flies).
    ``outage_at_s``: the link is down both ways from this simulation time for ``outage_s`` (a
    serial device unplugged and plugged in again); ``restart``: the autopilot died then (it sends
    nothing) and a fresh core, as a restarted process, gets the states when the link is back;
    the result's ``outage`` is :func:`~sitl.flight.tracking.after_gap` at its end.
    """
    import dataclasses
    import heapq

    from autopilot.core import AutopilotCore
    from sitl.simulator import DIVERGE_ERROR_M, SimulatorCore

    sim = SimulatorCore(sc, lockstep=False, loop_delay_us=loop_delay_us)
    if loop_delay_us:
        params = dataclasses.replace(params, link=params.link.replace(delay_ms=loop_delay_us * 1e-3))

    def autopilot():
        return AutopilotCore(params, sc, lockstep=False, stale_timeout_s=stale_timeout_s, **core_options)

    ap = autopilot()
    lives = 1

    def cut(t):  # shell time t within the outage
        t0 = sim.pacer.started_s if sim.pacer.started else None
        return outage_at_s is not None and t0 is not None and outage_at_s <= t - t0 < outage_at_s + outage_s

    relay = RelayCore(up, down, seed)
    heap: list = []
    seq = 0

    def post(direction, data, now):
        nonlocal seq
        for t in relay.plan(direction, now, len(data)):
            heapq.heappush(heap, (t, seq, direction, data))
            seq += 1

    def send(now):
        for frame in sim.datagrams_to_send():
            post(UP, frame, now)

    # as the shell: the core's timer (re-sends before the first actuator, then the ticks);
    # a datagram due exactly at the timer is delivered before it
    sim.start(0.0)
    send(0.0)
    while not sim.done:
        when = sim.get_timer()
        if heap and heap[0][0] <= when + 1e-9:
            t, _, direction, data = heapq.heappop(heap)
            if cut(t):
                continue
            if direction == UP:
                if lives == 1 and restart and outage_at_s is not None and sim.pacer.started and \
                        t - sim.pacer.started_s >= outage_at_s + outage_s:
                    ap, lives = autopilot(), 2
                reply = ap.receive(data, t)
                if reply is not None:
                    post(DOWN, reply, t)
                for request in ap.datagrams_to_send():   # TIMESYNC: the autopilot measures the link
                    post(DOWN, request, t)
            else:
                sim.receive(data, t)
                send(t)
            continue
        if not sim.pacer.started and when > 60.0:
            raise RuntimeError("in-memory link: no actuator for the first state in 60 s")
        if sim.pacer.started and not (restart and cut(when)):
            trim = ap.handle_timer(when)
            if trim is not None:
                post(DOWN, trim, when)
        sim.handle_timer(when)
        send(when)
    t0 = sim.pacer.started_s
    hist = sim.flown()
    trk = tracking(sc, params, hist)
    lost = trk["max_abs_error_m"] > DIVERGE_ERROR_M     # the processes' bound (sitl.simulator)
    if outage_at_s is not None:
        trk["outage"] = after_gap(sc, params, hist, outage_at_s + outage_s)
    return dict(trk, diverged=bool(sim.diverged or sim.k < sc.steps or lost),
                sim_report={"steps": sim.k, "held_periods": sim.held, "late_replies": sim.late,
                            "duplicate_replies": sim.duplicates, "startup_wait_seconds": t0,
                            "timesync_answered": sim.timesync_answered,
                            "rejected": {k.value: v for k, v in sim.rejected.items()}}
                | sim.control_age_report() | ({"loop_delay": sim.queue.report()} if sim.queue is not None else {}),
                autopilot_failsafe=ap.failsafe_report(), autopilot_link=ap.link_report(),
                relay_report=relay.report())
