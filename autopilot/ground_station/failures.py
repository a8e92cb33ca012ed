"""MAV_CMD_INJECT_FAILURE (#420) from a ground station, and the sensor health it reports.

The command is PX4's (its ``failure`` shell command and MAVSDK's Failure plugin send it):
param1 FAILURE_UNIT, param2 FAILURE_TYPE, param3 instance (0 = all). As in PX4, where the
flight controller takes it and its simulator module applies it
(src/modules/simulation/simulator_mavlink/SimulatorMavlink.cpp, v1.14), the autopilot
judges it, ACKs it and hands it on: an :class:`InjectFailure` event, which the shell turns
into the same COMMAND_LONG sent to the simulator on the HIL link (:mod:`sitl.sensor_failures`
applies it there, to the sensor models). ACCEPTED once forwarded; UNSUPPORTED for a unit
that is not a sensor or in state mode (HIL_STATE has no sensors to fail); DENIED for a type
outside FAILURE_TYPE or an instance other than 0 or 1; each refusal says why in a
STATUSTEXT. Sensor health (:mod:`autopilot.sensor_health`) reaches the ground station as
SYS_STATUS health bits and a STATUSTEXT on each change (:func:`observe`).
"""

from __future__ import annotations

from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mav

from autopilot.sensor_health import SENSOR_BIT, UNITS
from sitl.link.failure_command import FailureType, FailureUnit


@dataclass(frozen=True)
class InjectFailure:
    """Forward MAV_CMD_INJECT_FAILURE (unit, type, instance) to the simulator."""

    unit: int
    type: int
    instance: int
    source: str


def inject(gcs, p: list, snap) -> int:
    """The MAV_RESULT of MAV_CMD_INJECT_FAILURE with (whole) params ``p``; queues the event."""
    unit, ftype, instance = int(p[0]), int(p[1]), int(p[2])
    if unit not in FailureUnit._value2member_map_:
        gcs.text(mav.MAV_SEVERITY_WARNING, f"failure unit {unit} unsupported: sensors only")
        return mav.MAV_RESULT_UNSUPPORTED
    name = FailureUnit(unit).key
    if snap.sensors_health < 0:
        gcs.text(mav.MAV_SEVERITY_WARNING, "sensor failures need --protocol sensors")
        return mav.MAV_RESULT_UNSUPPORTED
    if ftype not in FailureType._value2member_map_ or instance not in (0, 1):
        gcs.text(mav.MAV_SEVERITY_WARNING, f"failure {name}: type {ftype} / instance {instance} invalid")
        return mav.MAV_RESULT_DENIED
    gcs.events.append(InjectFailure(unit, ftype, instance, "gcs"))
    gcs.text(mav.MAV_SEVERITY_WARNING, f"failure injected: {name} {FailureType(ftype).key}")
    return mav.MAV_RESULT_ACCEPTED


def observe(gcs, snap) -> None:
    """STATUSTEXT for each sensor unit whose health bit changed since the last snapshot."""
    bits = snap.sensors_health
    last = getattr(gcs, "_sensors_health", -1)
    gcs._sensors_health = bits
    if bits < 0 or last < 0 or bits == last:
        return
    for unit in UNITS:
        b = SENSOR_BIT[unit]
        if (bits ^ last) & b:
            ok = bool(bits & b)
            gcs.text(
                mav.MAV_SEVERITY_NOTICE if ok else mav.MAV_SEVERITY_CRITICAL,
                f"{unit} {'healthy again' if ok else 'unhealthy'} at t={snap.time_usec * 1e-6:.2f} s",
            )
