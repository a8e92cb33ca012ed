"""Ground-station probes against any MAVLink vehicle on UDP: the same questions put by the same
real clients to PX4 SITL and to our autopilot, answered as a dict (issue 19, item 4(b)).

Three probes, each a real ground station in a child process of its own (started here, with a
timeout, always reaped):

* :func:`sitl.flight.gcs_mavsdk.probe_mavsdk` — MAVSDK 4.x (the native binding, as ``tests/test_gcs_clients.py``):
  the telemetry plugin's subscriptions (position, home, attitude, velocity, flight mode,
  armed, in_air / landed state, health, battery, GPS info and raw GPS, heading, altitude,
  fixed-wing metrics, RC status, epoch time, status texts), the info plugin (version,
  identification, product, flight information), the param plugin (list, get, set, set back),
  the action plugin (arm, hold, goto at +``climb_m``, disarm) and the mission plugin (upload
  two waypoints, download them, start, progress). Each call gets its own timeout; a failure
  is the client's error text, never an exception here.
* :func:`sitl.flight.gcs_mavproxy.probe_mavproxy` — MAVProxy: parameter download, ``status``, ``param show`` /
  ``param set`` / ``param fetch``, ``mode`` (the list, then a change), ``changealt``, and
  ``long REQUEST_MESSAGE`` for AUTOPILOT_VERSION, PROTOCOL_VERSION and HOME_POSITION; its
  telemetry log is then read back.
* :func:`sitl.flight.gcs_tlog.tlog_summary` — a tlog both ways (MAVProxy records what it sends and what it
  receives): per direction the message types, counts and rates, plus the fields a ground
  station keys on (HEARTBEAT, SYS_STATUS sensor bits, AUTOPILOT_VERSION capabilities,
  EXTENDED_SYS_STATE, HOME_POSITION, GPS_RAW_INT, BATTERY_STATUS).

Endpoints are written as the vehicle's side seen from the client, in pymavlink's syntax:
``udpout:127.0.0.1:P`` sends to a vehicle listening on P (PX4's GCS port 18570 + instance, its
API port 14580 + instance; our ``--gcs udpin:127.0.0.1:P``), ``udpin:127.0.0.1:P`` listens for a
vehicle sending to P (our default ``--gcs udpout``). Nothing here listens on 14550.

:func:`probe` puts both clients to a vehicle at once; :mod:`sitl.flight.gcs_vehicles` starts the
vehicles (ours, PX4 SITL) and probes them (:func:`sitl.flight.gcs_vehicles.probe_vehicle`);
:func:`sitl.flight.gcs_table.compare` turns two results (PX4's, ours) into the rows of the table in
``docs/ground-stations-vs-px4.md``. These modules only start clients; they import no core.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

from sitl.flight.gcs_mavproxy import probe_mavproxy
from sitl.flight.gcs_mavsdk import probe_mavsdk


def probe(mavsdk_url: str | None, mavproxy_url: str | None, workdir: Path, *, param: str, param_value: float,
          alt_m: float | None = None, mode: str | None = None, actions: bool = True, listen_s: float = 8.0,
          env: dict | None = None) -> dict:
    """Both probes at once (each on its own link of the vehicle): ``{"mavsdk": …, "mavproxy": …}``."""
    res: dict[str, Any] = {}

    def run_mavsdk():
        res["mavsdk"] = probe_mavsdk(mavsdk_url, workdir / "mavsdk", param=param, param_value=param_value,
                                     actions=actions, listen_s=listen_s, env=env)

    th = None
    if mavsdk_url:
        th = threading.Thread(target=run_mavsdk)
        th.start()
    if mavproxy_url:
        res["mavproxy"] = probe_mavproxy(mavproxy_url, workdir / "mavproxy", param=param, param_value=param_value,
                                         mode=mode, alt_m=alt_m, env=env)
    if th is not None:
        th.join()
    return res
