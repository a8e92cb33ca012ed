"""The two cores linked in memory through the relay's link model, on the simulation clock.

A discrete-event loop with exact delays: the real-time protocol (simulator in real-time
mode, autopilot without the lockstep flag) as the processes fly it, deterministic for a
seed, no sockets and no machine load (``saucer-sitl faults --in-memory``).
"""

from __future__ import annotations

from sitl.flight.link_model import DOWN, UP, RelayCore
from sitl.flight.tracking import tracking


def fly_link(sc, params, up, down=None, seed: int = 1, stale_timeout_s: float = 0.5, **core_options) -> dict:
    """Fly the real-time protocol in memory through :class:`~sitl.flight.link_model.RelayCore`.

    Both cores run as in the processes (simulator in real-time mode, autopilot without the
    lockstep flag, its stale-stream timer driven), on the simulation clock with exact
    delays: a discrete-event loop, deterministic for a seed, no sockets and no machine load.
    A datagram due exactly at a tick is delivered before it. As the shell, the simulator
    re-sends its state every 50 ms until the first actuator arrives, then re-sends the
    then-current state and starts its clock at that instant; TIMESYNC answers go back at once,
    stamped with the continuous simulation clock. ``core_options`` go to
    :class:`autopilot.core.AutopilotCore` (e.g. ``engage_hold_s``).
    """
    import heapq

    from autopilot.core import AutopilotCore
    from sitl.simulator import DIVERGE_ERROR_M, SimulatorCore

    sim = SimulatorCore(sc, lockstep=False)
    ap = AutopilotCore(params, sc, lockstep=False, stale_timeout_s=stale_timeout_s, **core_options)
    relay = RelayCore(up, down, seed)
    period = sc.period_us * 1e-6
    heap: list = []
    seq = 0
    clock: list[float] = []           # [t0, k0 T] once the simulator's clock runs

    def post(direction, data, now):
        nonlocal seq
        for t in relay.plan(direction, now, len(data)):
            heapq.heappush(heap, (t, seq, direction, data))
            seq += 1

    def deliver_until(t_end, until_fresh=False):
        """Deliver what is due by ``t_end``; with ``until_fresh`` stop at the datagram that
        brings the first actuator and return its time."""
        while heap and heap[0][0] <= t_end + 1e-9:
            t, _, direction, data = heapq.heappop(heap)
            if direction == UP:
                reply = ap.receive(data, t)
                if reply is not None:
                    post(DOWN, reply, t)
                for request in ap.datagrams_to_send():   # TIMESYNC: the autopilot measures the link
                    post(DOWN, request, t)
            else:
                now_ns = round((clock[1] + t - clock[0]) * 1e9) if clock else None
                if not sim.receive(data, now_ns):
                    for answer in sim.datagrams_to_send():
                        post(UP, answer, t)
                if until_fresh and sim.fresh:
                    return t
        return None

    t = 0.0
    while True:                           # as the shell: the clock starts with the first actuator
        post(UP, sim.state_frame(), t)
        t_first = deliver_until(t + 0.05, until_fresh=True)
        if t_first is not None:
            break
        t += 0.05
        if t > 60.0:
            raise RuntimeError("in-memory link: no actuator for the first state in 60 s")
    post(UP, sim.state_frame(), t_first)  # re-based: the then-current state, the clock from now
    t0, k0 = t_first, sim.k
    clock[:] = [t0, k0 * period]
    while not sim.done:
        t_tick = t0 + (sim.k - k0 + 1) * period
        deliver_until(t_tick)
        trim = ap.handle_timer(t_tick)
        if trim is not None:
            post(DOWN, trim, t_tick)
        sim.advance_holding()
        if not sim.done:
            post(UP, sim.state_frame(), t_tick)
    hist = sim.flown()
    trk = tracking(sc, params, hist)
    lost = trk["max_abs_error_m"] > DIVERGE_ERROR_M     # the processes' bound (sitl.simulator)
    return dict(trk, diverged=bool(sim.diverged or sim.k < sc.steps or lost),
                sim_report={"steps": sim.k, "held_periods": sim.held, "late_replies": sim.late,
                            "duplicate_replies": sim.duplicates, "startup_wait_seconds": t0,
                            "timesync_answered": sim.timesync_answered,
                            "rejected": {k.value: v for k, v in sim.rejected.items()}}
                | sim.control_age_report(),
                autopilot_failsafe=ap.failsafe_report(), autopilot_link=ap.link_report(),
                relay_report=relay.report())
