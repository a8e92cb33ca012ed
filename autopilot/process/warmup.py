"""The warm-up of the autopilot process: before its HIL socket opens it compiles (or loads
from numba's cache) every compiled function it can reach, on throwaway objects, and freezes
what was allocated so far out of the garbage collector's reach (``gc.freeze``: a full
collection of the ~120 000 objects numba, scipy and pymavlink leave behind took 40 ms)."""

from __future__ import annotations

import dataclasses
import gc
import math
import os
import time
from collections.abc import Callable

import numpy as np

from autopilot import ground_station as gs
from autopilot import rejoin
from autopilot.controller import ControllerParams
from autopilot.core import AutopilotCore
from sitl.link import hil
from sitl.link import signing as sgn
from sitl.link.stream import StreamParser
from sitl.scenario import Scenario


def _client_messages(mav) -> list:
    """What ground stations send a vehicle (MAVSDK, MAVProxy, QGC): every handler once, and a
    refusal of each kind, for :func:`warm_up`."""
    cl, rm, si = mav.MAVLink_command_long_message, mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_SET_MESSAGE_INTERVAL
    msgs = [mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3),
            mav.MAVLink_param_request_list_message(1, 1),
            mav.MAVLink_param_request_read_message(1, 1, b"BS_K1", -1),
            mav.MAVLink_param_request_read_message(1, 1, b"", 3),
            mav.MAVLink_param_set_message(1, 1, b"BS_K3", 8.5, mav.MAV_PARAM_TYPE_REAL32),
            mav.MAVLink_param_set_message(1, 1, b"BS_K3", 500.0, mav.MAV_PARAM_TYPE_REAL32),
            mav.MAVLink_param_set_message(1, 1, b"NO_SUCH", 1.0, mav.MAV_PARAM_TYPE_REAL32),
            cl(1, 1, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 0, 1, 0, 0, 0, 0, 0, 0),
            cl(1, 1, mav.MAV_CMD_GET_HOME_POSITION, 0, 0, 0, 0, 0, 0, 0, 0),
            cl(1, 1, mav.MAV_CMD_GET_MESSAGE_INTERVAL, 0, mav.MAVLINK_MSG_ID_ATTITUDE, 0, 0, 0, 0, 0, 0),
            cl(1, 1, mav.MAV_CMD_DO_CHANGE_ALTITUDE, 0, 355.0, mav.MAV_FRAME_GLOBAL, 0, 0, 0, 0, 0),
            cl(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 0, 0, 0, 0, 0, 0),
            cl(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0),
            cl(1, 1, mav.MAV_CMD_PREFLIGHT_STORAGE, 0, 1, 0, 0, 0, 0, 0, 0),
            cl(1, 1, mav.MAV_CMD_NAV_LOITER_UNLIM, 0, 0, 0, 0, 0, 0, 0, 0),
            cl(1, 1, rm, 0, math.nan, 0, 0, 0, 0, 0, 0),
            mav.MAVLink_command_int_message(1, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mav.MAV_CMD_DO_REPOSITION,
                                            0, 0, -1, 0, 0, 0, 473977420, 85455940, 360.0),
            mav.MAVLink_set_position_target_global_int_message(0, 1, 1, mav.MAV_FRAME_GLOBAL_INT, 0xFF8, 0, 0,
                                                               365.0, 0, 0, 0, 0, 0, 0, 0, 0),
            mav.MAVLink_mission_count_message(1, 1, 1, mav.MAV_MISSION_TYPE_MISSION),
            mav.MAVLink_mission_item_int_message(1, 1, 0, mav.MAV_FRAME_GLOBAL_INT, mav.MAV_CMD_NAV_WAYPOINT, 0, 1,
                                                 0, 2, 0, 0, 473977420, 85455940, 360.0, 0),
            mav.MAVLink_mission_request_list_message(1, 1, mav.MAV_MISSION_TYPE_MISSION),
            mav.MAVLink_mission_request_list_message(1, 1, mav.MAV_MISSION_TYPE_FENCE),
            mav.MAVLink_mission_request_int_message(1, 1, 0, mav.MAV_MISSION_TYPE_MISSION),
            mav.MAVLink_mission_request_message(1, 1, 0, mav.MAV_MISSION_TYPE_MISSION),
            cl(1, 1, mav.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0),
            mav.MAVLink_mission_set_current_message(1, 1, 0),
            mav.MAVLink_mission_item_message(1, 1, 0, mav.MAV_FRAME_GLOBAL, mav.MAV_CMD_NAV_WAYPOINT, 2, 1,
                                             0, 0, 0, 0, 47.4, 8.5, 358.0, 0),
            mav.MAVLink_mission_clear_all_message(1, 1, mav.MAV_MISSION_TYPE_MISSION),
            mav.MAVLink_timesync_message(0, 123),
            mav.MAVLink_file_transfer_protocol_message(0, 1, 1, [0] * 251),
            mav.MAVLink_setup_signing_message(1, 1, [0] * 32, 0),
            cl(1, 1, mav.MAV_CMD_PREFLIGHT_STORAGE, 0, 2, 0, 0, 0, 0, 0, 0)]
    for msgid in gs.STREAM_DEFAULT_HZ:   # every stream on request, and at 50 Hz
        msgs += [cl(1, 1, rm, 0, msgid, 0, 0, 0, 0, 0, 0), cl(1, 1, si, 0, msgid, 20_000, 0, 0, 0, 0, 0)]
    msgs.append(cl(1, 1, rm, 0, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0))
    return msgs


def _state_frames(sc: Scenario):
    """``state(k)``: the HIL_STATE a simulator sends at step k of level flight at the scenario's
    initial altitude, speed and α (fixed values: compiling depends on types, not values).
    Framed by pymavlink, not by the simulator's compiled encoder: the autopilot never sends a
    HIL_STATE, and compiling that encoder here cost its first run seconds."""
    geo = sc.geodesy
    v_cm_s = round(sc.nominal.V_m_s * 100.0)
    link = gs.mav.MAVLink(None, srcSystem=hil.SIM_SYSID, srcComponent=hil.SIM_COMPID)

    def state(k: int) -> bytes:
        link.seq = k & 0xFF
        return bytes(gs.mav.MAVLink_hil_state_message(
            k * sc.period_us, 0.0, sc.alpha0_rad, 0.0, 0.0, 0.0, 0.0, round(geo.lat0_deg * 1e7),
            round(geo.lon0_deg * 1e7), round(sc.h0_m * 1000.0), v_cm_s, 0, 0, 0, 0, -1000).pack(link))
    return state


def _warm_up_sensors(sc: Scenario, params: ControllerParams, lockstep: bool | None = None) -> AutopilotCore:
    """The sensors-mode paths of the core (INS step, GPS fusion, the reset bit, a gap) on
    made-up level-flight readings, in lockstep and / or real time (``lockstep`` None: both);
    returns the last core."""
    imu = np.zeros(hil.N_IMU)
    imu[hil.IMU_AZ] = -sc.nominal.g_m_s2
    imu[hil.IMU_ALT_M] = sc.h0_m
    imu[hil.IMU_P_ABS_PA] = 1e5
    gps = np.zeros(hil.N_GPS)
    gps[hil.GPS_ALT_M] = sc.h0_m
    gps[hil.GPS_VN] = sc.nominal.V_m_s
    gps[hil.GPS_FIX] = hil.GPS_FIX_3D
    ids = (hil.SIM_SYSID, hil.SIM_COMPID)
    for ls in (True, False) if lockstep is None else (lockstep,):
        core = AutopilotCore(params, sc, lockstep=ls, protocol=hil.Protocol.SENSORS)
        for k in (0, 1, 2, 2 + int(core.reinit_gap_us / core.period_us) + 2):
            imu[hil.IMU_FIELDS] = hil.UPDATED_ALL | (hil.UPDATED_RESET if k == 2 else 0)
            t_us = k * core.period_us
            core.receive(hil.encode_hil_gps(t_us, gps, 0, *ids), 0.0)
            core.receive(hil.encode_hil_sensor(t_us, imu, 0, *ids), 0.0)
        core.snapshot(0.0)
    return core


def _warm_up_state(sc: Scenario, params: ControllerParams, state, lockstep: bool | None,
                   parts: _Parts) -> AutopilotCore:
    """The state-mode paths of :func:`warm_up`: one step; in real time engagement (hold,
    fade), a lost state (the gap path), TIMESYNC both ways, the predictor and the reference
    lead; the failsafe (stale stream, a gap: re-initialise, fade back) in either. Returns the
    last core."""
    AutopilotCore(params, sc).receive(state(0))
    parts.done("the lockstep step")
    if lockstep is not True:
        core = AutopilotCore(params, sc, lockstep=False)
        core.receive(state(0))
        core.receive(state(2))
        # real time over a delayed link: TIMESYNC both ways, the predictor and the reference lead
        # (three periods, whatever the rate: a delay under one period predicts nothing, and at
        # 80 Hz a 3 ms one left the lead to compile in flight, a 0.4 s stall measured at start)
        delayed = dataclasses.replace(params, link=params.link.replace(
            delay_ms=min(3.0 * sc.period_us * 1e-3, 400.0)))
        core = AutopilotCore(delayed, sc, lockstep=False)
        for i in range(3):
            core.receive(state(i), 0.2 * i)
            for request in core.datagrams_to_send():   # answered as a simulator does (sitl.simulator)
                ts1 = hil.decode(request).fields[1]
                core.receive(hil.encode_timesync(1000 * i + 1, ts1, i, hil.SIM_SYSID, hil.SIM_COMPID),
                             0.2 * i + 1e-3)
        parts.done("the real-time paths")
    for ls in (True, False) if lockstep is None else (lockstep,):
        core = AutopilotCore(params, sc, lockstep=ls)
        for k in range(3):
            core.receive(state(k), 0.0)
        core.handle_timer(10.0)                                # stale: trim frame (real time)
        k = 3 + int(core.reinit_gap_us / core.period_us) + 2   # a gap: re-initialise, fade back
        for j in range(2):
            core.receive(state(k + j), 10.0)
        core.set_params(params.with_parameter("BS_K3", 8.5))
    parts.done("the failsafe paths")
    return core


class _Parts:
    """The warm-up's progress: ``done(what)`` says what was compiled when ten seconds or more
    have passed since the last line (a cached run says nothing)."""

    def __init__(self, say: Callable[[str], None] | None, every_s: float = 10.0):
        self.say, self.every_s = say, every_s
        self.t0 = self.last = time.perf_counter()

    def done(self, what: str) -> None:
        now = time.perf_counter()
        if self.say is not None and now - self.last >= self.every_s:
            self.say(f"compiled {what} ({now - self.t0:.0f} s so far)")
            self.last = now


def warm_up(sc: Scenario, params: ControllerParams, config: gs.GcsConfig | None = None,
            signing: bool = False, *, lockstep: bool | None = None, protocol: hil.Protocol | None = None,
            serial: bool = True, say: Callable[[str], None] | None = None) -> None:
    """Compile or load from the cache every compiled function the process can reach, on
    throwaway objects, before the HIL socket opens, from fixed frames (no simulator is built):
    the core's step paths in lockstep and real time (engagement, a lost state, TIMESYNC
    both ways, the predictor and the reference lead; the serial stream parser), the failsafe
    (stale-stream trim frame, re-initialisation after a gap and the fade back:
    ``encode_hil_actuator_controls``), and the ground-station
    link (snapshots, framing, every handler and stream, refused datagrams, signing if
    ``signing``). A first call of these in flight took up to 0.6 s (a compile) or 12 ms (a
    cache load), measured. Then collects and freezes the garbage collector's generations.

    Only what the flight can reach, when told (a first run compiles a third of it: the
    sensors mode alone was a third of the autopilot's compile, measured): ``lockstep`` True /
    False, the lockstep / real-time paths only (None: both); ``protocol``, that HIL protocol's
    (None: both); ``serial`` False, not the serial stream parser. ``params``' law only.
    ``say(line)``: a progress line when a part ends ten seconds or more after the last line."""
    parts = _Parts(say)
    state = _state_frames(sc)
    protocols = (hil.Protocol.STATE, hil.Protocol.SENSORS) if protocol is None else (hil.Protocol(protocol),)
    if hil.Protocol.STATE in protocols:
        core = _warm_up_state(sc, params, state, lockstep, parts)
    if serial:
        frame, parser = state(3), StreamParser()   # a serial link's parser: split, glued
        parser.feed(b"\xfd\x05\x00" + frame[:9])
        parser.feed(frame[9:] + frame)
        parts.done("the serial stream parser")
    if hil.Protocol.SENSORS in protocols:
        core = _warm_up_sensors(sc, params, lockstep)
        parts.done("the sensors-mode paths")
    rejoin.scheduled(core.law, sc.period_us, 2 * sc.period_us)   # the reference of an autopilot joining a flight
    if config is None:
        return _freeze()
    mav = gs.mav
    sg = sgn.Signing(os.urandom(sgn.KEY_LEN), unix_offset_s=time.time()) if signing else None
    station = gs.GroundStation(params, config, signing=sg)
    client = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    if sg is not None:
        sg.setup_encoder(client, 0)        # a client with the same (throwaway) key
        sg.stamp(client, 0.0)
    peer = ("127.0.0.1", 9)
    station.add_link("warm-up", peer)
    snap = core.snapshot(10.0)
    now = 0.0
    datagrams = [bytes(m.pack(client)) for m in _client_messages(mav)]
    if sg is not None:
        datagrams.append(bytes(_client_messages(mav)[0].pack(mav.MAVLink(None, 255, 191))))   # unsigned: rejected
    datagrams += [datagrams[0][:5], datagrams[0][:-1] + b"\0", b"\xfe\x09" + bytes(15)]   # refused: drops
    for data in datagrams:
        now += 0.01
        station.receive_datagram(0, data, peer, now, snap)
        while (ev := station.next_event()) is not None:
            if isinstance(ev, gs.ParamsChanged):
                core.set_params(ev.params)
        station.pop_log()
        station.datagrams_to_send()
    for _ in range(3):
        now += 1.0
        station.handle_timer(now, core.snapshot(10.0))
        station.datagrams_to_send()
    station.load_param_text(gs.format_param_file(params.with_parameter("BS_K3", 8.5), params))
    station.report()
    _freeze()


def _freeze() -> None:
    """Collect once, then move every object alive into the permanent generation (gc.freeze):
    later collections only look at what the flight allocates."""
    gc.collect()
    gc.freeze()


__all__ = ["warm_up"]
