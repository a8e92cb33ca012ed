"""A stand-in PX4 flight controller in HITL, on a serial line: ``python -m sitl.boards.px4_standin DEVICE,BAUD``.

No board is attached to this machine, so the simulator's board link (:mod:`sitl.board`) is
tested against this process, which behaves as PX4's MAVLink receiver is documented and written
to (PX4-Autopilot ``src/modules/mavlink/mavlink_receiver.cpp`` and
``streams/HIL_ACTUATOR_CONTROLS.hpp``; every frame packed and parsed by pymavlink, not by our
codec, so the simulator's codec meets an independent one):

* silent until it hears a HEARTBEAT (PX4's USB instance, ``mavlink start -w``, transmits only
  once it has received a message); everything it receives is counted per message type;
* HIL_STATE (#90) is ignored (PX4 has no handler for it), and counted;
* its own HEARTBEAT at 1 Hz: MAV_TYPE_FIXED_WING, MAV_AUTOPILOT_PX4, base_mode
  CUSTOM_MODE_ENABLED | HIL_ENABLED | SAFETY_ARMED (SAFETY_ARMED once armed), and ATTITUDE at
  4 Hz from the HIL_SENSOR it receives (pitch rate = the gyro's y, pitch = its integral);
* PARAM_REQUEST_LIST, PARAM_REQUEST_READ (by name or index) and PARAM_SET answered with
  PARAM_VALUE (integers encoded bytewise in the float, as PX4 does);
* each HIL_SENSOR answered with HIL_ACTUATOR_CONTROLS at most every 5 ms (deadlines 5 ms apart:
  ~200 Hz from a 250 Hz stream): time_usec = its own boot clock, mode = CUSTOM_MODE_ENABLED |
  HIL_ENABLED | SAFETY_ARMED (not armed during ``--armed-after`` seconds: then every control is
  0), flags 0 (PX4 v1.14 ``src/modules/mavlink/streams/HIL_ACTUATOR_CONTROLS.hpp``,
  ``HilActuatorControls::send``: ``msg.flags = 0``), controls in the AERT order of
  HIL_ACT_FUNC1..4: aileron 0, elevator SI_ELEV_TRIM − SI_PITCH_DAMP × gyro_y in PX4's sign
  (+ pitches the nose up, as ``CA_SV_CSk_TRQ_P`` > 0; clamped to ±1: pitch damping; its
  quality does not matter here, its protocol does), rudder 0, throttle SI_THR_TRIM.

On SIGTERM/SIGINT it prints a JSON report (counts and measured rates per message type) to
stdout, and to ``--report FILE``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import select
import signal
import struct
import sys
import time
from collections import Counter

from pymavlink.dialects.v20 import common as mavlink2

#: PX4's OutputFunction range of motors (Motor1 .. Motor12)
ARMED_MODE = (mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink2.MAV_MODE_FLAG_HIL_ENABLED
              | mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
DISARMED_MODE = ARMED_MODE & ~mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
INT32, REAL32 = mavlink2.MAV_PARAM_TYPE_INT32, mavlink2.MAV_PARAM_TYPE_REAL32

#: The parameters it answers for (name: (value, MAV_PARAM_TYPE)), in index order.
DEFAULT_PARAMS = {
    "SYS_HITL": (1, INT32), "MAV_SYS_ID": (1, INT32), "MAV_COMP_ID": (1, INT32),
    "HIL_ACT_FUNC1": (201, INT32), "HIL_ACT_FUNC2": (202, INT32), "HIL_ACT_FUNC3": (203, INT32),
    "HIL_ACT_FUNC4": (101, INT32),
    "SI_PITCH_DAMP": (0.5, REAL32), "SI_ELEV_TRIM": (0.0, REAL32), "SI_THR_TRIM": (0.0, REAL32),
}

CONTROLS_MIN_INTERVAL_S = 0.005
HEARTBEAT_PERIOD_S = 1.0
ATTITUDE_PERIOD_S = 0.25


def bytewise_float(value: int) -> float:
    """An INT32 parameter as PX4 puts it in PARAM_VALUE.param_value: the integer's four bytes."""
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def bytewise_int(value: float) -> int:
    """The integer a bytewise-encoded param_value carries."""
    return struct.unpack("<i", struct.pack("<f", value))[0]


class StandinCore:
    """The stand-in's protocol behaviour, no I/O: ``receive(frame, now)``, ``handle_timer(now)``,
    ``get_timer()``, ``frames_to_send()``; ``now`` is its boot clock [s]."""

    def __init__(self, sysid: int = 1, compid: int = mavlink2.MAV_COMP_ID_AUTOPILOT1,
                 armed_after_s: float = 0.0, params: dict | None = None) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.params = dict(DEFAULT_PARAMS if params is None else params)
        self.armed_after_s = armed_after_s
        self.heard_s = math.nan          # the first heartbeat heard [s]
        self.first_sent_s = math.nan
        self.received = Counter()
        self.first_rx: dict[str, float] = {}
        self.last_rx: dict[str, float] = {}
        self.sent = Counter()
        self.hil_state_ignored = 0
        self.elevator_last = math.nan
        self._out: list[bytes] = []
        self._next_hb = self._next_att = math.inf
        self._next_controls = -math.inf
        self._pitch, self._q, self._t_sensor_us = 0.0, 0.0, None

    def armed(self, now: float) -> bool:
        return not math.isnan(self.heard_s) and now - self.heard_s >= self.armed_after_s

    # -- receive -----------------------------------------------------------------------------
    def receive(self, frame: bytes, now: float) -> None:
        try:
            m = self.mav.decode(bytearray(frame))
        except Exception:             # pymavlink's MAVError: a frame it cannot take
            self.received["BAD_FRAME"] += 1
            return
        name = m.get_type()
        self.received[name] += 1
        self.first_rx.setdefault(name, now)
        self.last_rx[name] = now
        handler = HANDLERS.get(name)
        if handler is not None:
            handler(self, m, now)

    def _on_heartbeat(self, m, now: float) -> None:
        if math.isnan(self.heard_s):
            self.heard_s = now
            self._next_hb = self._next_att = now

    def _on_hil_state(self, m, now: float) -> None:
        self.hil_state_ignored += 1          # PX4 has no handler for HIL_STATE (#90)

    def _on_hil_sensor(self, m, now: float) -> None:
        if self._t_sensor_us is not None and m.time_usec > self._t_sensor_us:
            self._pitch += m.ygyro * (m.time_usec - self._t_sensor_us) * 1e-6
        self._t_sensor_us, self._q = m.time_usec, m.ygyro
        if math.isnan(self.heard_s) or now < self._next_controls:
            return
        self._next_controls += CONTROLS_MIN_INTERVAL_S      # deadlines 5 ms apart ...
        if self._next_controls <= now:                      # ... unless more than one behind
            self._next_controls = now + CONTROLS_MIN_INTERVAL_S
        self._send_controls(m.ygyro, now)

    def _send_controls(self, gyro_y: float, now: float) -> None:
        p = {k: v for k, (v, _) in self.params.items()}
        flags = 0                                            # HilActuatorControls::send
        controls = [0.0] * 16
        armed = self.armed(now)
        if armed:
            elevator = min(max(p["SI_ELEV_TRIM"] - p["SI_PITCH_DAMP"] * gyro_y, -1.0), 1.0)
            controls[1], controls[3] = elevator, min(max(p["SI_THR_TRIM"], 0.0), 1.0)
            self.elevator_last = elevator
        self._send(mavlink2.MAVLink_hil_actuator_controls_message(
            int(now * 1e6), controls, ARMED_MODE if armed else DISARMED_MODE, flags), now)

    def _param_value(self, name: str, now: float) -> None:
        value, ptype = self.params[name]
        index = list(self.params).index(name)
        self._send(mavlink2.MAVLink_param_value_message(
            name.encode(), bytewise_float(value) if ptype == INT32 else float(value), ptype,
            len(self.params), index), now)

    def _on_param_request_list(self, m, now: float) -> None:
        for name in self.params:
            self._param_value(name, now)

    def _on_param_request_read(self, m, now: float) -> None:
        name = m.param_id if m.param_index < 0 else (list(self.params)[m.param_index]
                                                     if m.param_index < len(self.params) else None)
        if name in self.params:
            self._param_value(name, now)

    def _on_param_set(self, m, now: float) -> None:
        if m.param_id not in self.params:
            return
        _, ptype = self.params[m.param_id]
        self.params[m.param_id] = (bytewise_int(m.param_value) if ptype == INT32 else m.param_value, ptype)
        self._param_value(m.param_id, now)

    # -- send --------------------------------------------------------------------------------
    def _send(self, msg, now: float) -> None:
        if math.isnan(self.heard_s):
            return                           # silent until a heartbeat is heard
        self._out.append(bytes(msg.pack(self.mav)))
        self.mav.seq = (self.mav.seq + 1) % 256
        self.sent[msg.get_type()] += 1
        if math.isnan(self.first_sent_s):
            self.first_sent_s = now

    def get_timer(self) -> float:
        return min(self._next_hb, self._next_att)

    def handle_timer(self, now: float) -> None:
        if now >= self._next_hb:
            self._next_hb += HEARTBEAT_PERIOD_S
            base = ARMED_MODE if self.armed(now) else DISARMED_MODE
            self._send(mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_FIXED_WING, mavlink2.MAV_AUTOPILOT_PX4, base, 0, mavlink2.MAV_STATE_ACTIVE, 3), now)
        if now >= self._next_att:
            self._next_att += ATTITUDE_PERIOD_S
            self._send(mavlink2.MAVLink_attitude_message(int(now * 1e3), 0.0, self._pitch, 0.0, 0.0, self._q, 0.0),
                       now)

    def frames_to_send(self) -> list[bytes]:
        out, self._out = self._out, []
        return out

    def report(self) -> dict:
        rates = {n: (self.received[n] - 1) / (self.last_rx[n] - self.first_rx[n])
                 for n in self.received if n in self.last_rx and self.last_rx[n] > self.first_rx[n]}
        return {"received": dict(self.received), "sent": dict(self.sent), "rates_hz": rates,
                "first_received_s": self.first_rx, "last_received_s": self.last_rx,
                "heard_heartbeat_s": self.heard_s, "first_sent_s": self.first_sent_s,
                "hil_state_ignored": self.hil_state_ignored, "elevator_last": self.elevator_last,
                "params": {k: v for k, (v, _) in self.params.items()}}


#: What the stand-in does with each message it understands (everything else is only counted).
HANDLERS = {
    "HEARTBEAT": StandinCore._on_heartbeat,
    "HIL_STATE": StandinCore._on_hil_state,
    "HIL_SENSOR": StandinCore._on_hil_sensor,
    "PARAM_REQUEST_LIST": StandinCore._on_param_request_list,
    "PARAM_REQUEST_READ": StandinCore._on_param_request_read,
    "PARAM_SET": StandinCore._on_param_set,
}


class _FdPort:
    """An inherited descriptor (a pty master) as the port object :class:`SerialLink` wraps."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        os.set_blocking(fd, False)

    def fileno(self) -> int:
        return self.fd

    def close(self) -> None:
        os.close(self.fd)


def main(argv: list[str] | None = None) -> int:
    from sitl.link import endpoints
    from sitl.link.serial_link import SerialEndpoint, SerialLink

    ap = argparse.ArgumentParser(prog="python -m sitl.boards.px4_standin", description=__doc__.splitlines()[0])
    ap.add_argument("device", nargs="?", help="DEVICE,BAUD (a serial device; or --fd)")
    ap.add_argument("--fd", type=int, help="an inherited descriptor instead (the master of a pty)")
    ap.add_argument("--armed-after", type=float, default=0.0, metavar="S",
                    help="disarmed for this long after the first heartbeat heard [s]")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE", help="a parameter's start value")
    ap.add_argument("--report", metavar="FILE", help="also write the JSON report here")
    args = ap.parse_args(argv)
    params = dict(DEFAULT_PARAMS)
    for item in args.param:
        name, _, value = item.partition("=")
        ptype = params[name][1] if name in params else REAL32
        params[name] = (int(value) if ptype == INT32 else float(value), ptype)
    if args.fd is not None:
        link = SerialLink(SerialEndpoint(f"fd{args.fd}", 921600), port=_FdPort(args.fd))
    else:
        link = endpoints.open_link(endpoints.parse_serial(args.device))
    core = StandinCore(armed_after_s=args.armed_after, params=params)
    stop = []
    for sig_ in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig_, lambda *_: stop.append(True))
    t0 = time.monotonic()
    print(f"px4-standin: on {link.ep}, waiting for a heartbeat", file=sys.stderr, flush=True)
    while not stop and not link.hung_up:
        now = time.monotonic() - t0
        core.handle_timer(now)
        for frame in core.frames_to_send():
            try:
                link.sendto(frame)
            except OSError:
                pass                      # a saturated line drops the frame (counted by the link)
        wait = max(0.0, min(core.get_timer() - (time.monotonic() - t0), 0.1))
        try:
            readable, _, _ = select.select([link.fileno()], [], [], wait)
        except InterruptedError:
            continue
        while readable:
            try:
                frame, _ = link.recvfrom()
            except BlockingIOError:
                break
            except ConnectionError:
                break
            core.receive(frame, time.monotonic() - t0)
            if not link.pending:
                break
    report = core.report() | {"serial": link.report()}
    text = json.dumps(report, indent=2)
    print(text, flush=True)
    if args.report:
        with open(args.report, "w") as f:
            f.write(text + "\n")
    link.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
