"""A peer that goes away and comes back, seen from the simulator process (issue 24).

A mixin of :class:`sitl.process.SimulatorShell` (its I/O side; what was flown through is the
core's, :mod:`sitl.peer_gaps`):

* **Real time flies on.** While no actuator comes, each tick flies the last one held (the
  core's tick policy, unchanged); after :data:`PEER_TIMEOUT_S` without one the watchdog ends
  the flight with status 1 and one line (:meth:`Reconnect._peer_timed_out`), the history and
  the report written as at any end. Lockstep keeps its own ``--timeout``.
* **The returning peer** is taken through the HIL link guard as ever: an autopilot restarted
  on the same address (the launcher's fixed ports, a udpin autopilot) passes the peer check;
  one that comes back from a new address is re-bound only on a link signed with the flight's
  key (:mod:`sitl.link.hil_link`, ``rebind_after_s``). Its first actuator closes the gap,
  which is logged (:meth:`Reconnect._peer_back`).
* **A serial device that goes away** (a USB replug, the pty's other end closed) is closed and
  looked for again at its path every :data:`REOPEN_EVERY_S` (:meth:`Reconnect._reopen`)
  instead of ending the flight.
"""

from __future__ import annotations

import asyncio
import sys
import time

from sitl.link import endpoints

#: Real time: how long the plant flies on held controls without an actuator before the flight
#: ends [s of wall time]. PX4's data-link loss timeout ``COM_DL_LOSS_T`` defaults to 10 s; an
#: autopilot restarted on this machine (imports, cached kernels, warm-up) answers again after
#: about 3-6 s, so 10 s rides through a restart and still ends a flight whose peer is gone.
PEER_TIMEOUT_S = 10.0
#: A serial device that went away (USB unplugged, pty closed) is looked for this often [s].
REOPEN_EVERY_S = 0.1
#: A signed link's peer bound by the handshake (a udpin simulator) may be re-bound to a new
#: address after this long without a frame from it [s] (:mod:`sitl.link.hil_link`): twice the
#: autopilot's stale-stream timeout; a restarted autopilot takes seconds to answer anyway.
REBIND_AFTER_S = 1.0


class Reconnect:
    """The simulator shell's handling of a peer that goes away (a mixin: the shell's state)."""

    def _hang_up(self, exc: Exception) -> None:
        """The serial device went away (a USB replug, the pty's other end closed): stop reading
        it, close it and look for it again every :data:`REOPEN_EVERY_S` (:meth:`_reopen`); the
        plant flies on (real time: held controls) and the watchdog ends the flight if no
        actuator comes for the peer timeout."""
        loop = asyncio.get_running_loop()
        loop.remove_reader(self.sock.fileno())
        self.sock.close()
        self.down_report = self.sock.report()
        self.sock = None
        self.link_downs += 1
        print(f"sim: {exc}; waiting for the device to come back (flying on held controls)", file=sys.stderr, flush=True)
        self._reopener = asyncio.ensure_future(self._reopen(time.monotonic()))

    async def _reopen(self, since: float) -> None:
        """Open the serial device again once it is back (same path: a stable name such as
        /dev/serial/by-id/…), with a fresh stream parser; the guard and the core keep their
        state, so the returning peer is taken as after any gap."""
        loop = asyncio.get_running_loop()
        while not self.finished.done():
            await asyncio.sleep(REOPEN_EVERY_S)
            try:
                sock = endpoints.open_link(self.ep)
            except endpoints.EndpointError:
                continue
            self.sock = sock
            loop.add_reader(sock.fileno(), self._on_readable)
            print(
                f"sim: serial device {self.ep.device} back after {time.monotonic() - since:.2f} s: reopened",
                file=sys.stderr,
                flush=True,
            )
            self._send_due()
            return

    def _peer_back(self) -> None:
        """The first actuator after a gap (:mod:`sitl.peer_gaps`) was taken: say how long it was."""
        self.gaps_seen = self.core.gaps.count
        self.silence_logged = False
        gap = self.core.gaps.report(self.core.k, self.core.held)["peer_gaps"]
        if gap:
            g = gap[-1]
            print(
                f"sim: autopilot back after a {g['duration_s']:.3f} s gap (t = {g['start_s']:.3f} to "
                f"{g['end_s']:.3f} s, {g['held_steps']} periods on held controls)",
                file=sys.stderr,
                flush=True,
            )

    def _rebound(self) -> None:
        """The guard re-bound a signed peer that came back from another address."""
        self.rebinds_seen = len(self.guard.rebinds)
        host, port = self.guard.peer
        if self.ep.mode == "in":
            self.peer = (host, port)
        print(
            f"sim: HIL peer re-bound to {host}:{port} (signed with the flight's key, after "
            f"{self.guard.rebind_after_s:g} s of silence of the last one)",
            file=sys.stderr,
            flush=True,
        )

    def _peer_name(self) -> str:
        return f"{self.peer[0]}:{self.peer[1]}" if self.peer else str(self.ep)

    def _peer_timed_out(self, idle: float) -> bool:
        """Real time, the clock running, ``idle`` [s] without an actuator: log the silence once,
        and end the flight (True) once it reaches the peer timeout."""
        core = self.core
        since = core.gaps.taken_k * core.period_us * 1e-6
        if idle >= self.resend_s and not self.silence_logged:
            self.silence_logged = True
            print(
                f"sim: no HIL_ACTUATOR_CONTROLS for {idle:.1f} s (since t = {since:.3f} s): flying on held "
                f"controls; the flight ends if the autopilot stays silent for {self.peer_timeout_s:g} s",
                file=sys.stderr,
                flush=True,
            )
        if idle < self.peer_timeout_s:
            return False
        self._finish(
            self.failure(
                f"peer timeout: no HIL_ACTUATOR_CONTROLS for {idle:.1f} s (from t = {since:.3f} s); the autopilot "
                f"at {self._peer_name()} did not answer again (gone, or refusing the states): flight ended at "
                f"t = {core.t_us * 1e-6:.3f} s of {core.steps * core.period_us * 1e-6:g} s"
            )
        )
        return True


__all__ = ["PEER_TIMEOUT_S", "REBIND_AFTER_S", "REOPEN_EVERY_S", "Reconnect"]
