"""MAVLink 2 signing on the ground-station link.

Sans-IO part: the GroundStation core with a key, fed frames packed by pymavlink's own signing
code (an independent implementation: its signatures and its verification are the known
answers), with literal times. End-to-end part (marked e2e): ``saucer-sitl autopilot`` and
``saucer-sitl fly`` with a key, real pymavlink and MAVProxy clients with and without it.
"""

from __future__ import annotations

import hashlib
import json
import signal
import subprocess
import time
from pathlib import Path

import pytest
from conftest import cli
from pymavlink.dialects.v20 import common as mav

from autopilot import ground_station as gs
from autopilot.controller import ControllerParams
from autopilot.gcs_filter import GcsDrop
from sitl.flight import launcher
from sitl.link import signing as sgn

#: Parameters a ground station downloads (the autopilot's whole table).
N_PARAMS = len(ControllerParams().parameter_table())

PASSPHRASE = "correct-horse-battery-staple"
KEY = hashlib.sha256(PASSPHRASE.encode()).digest()
OTHER_KEY = hashlib.sha256(b"not-the-key").digest()
UNIX_T0 = 1_750_000_000.0          # the wall clock at shell time NOW0 [s]
NOW0 = 100.0                       # shell (monotonic) time of the first datagram [s]
OFFSET = UNIX_T0 - NOW0


def ts_at(now: float) -> int:
    return sgn.timestamp_of(now + OFFSET)


def client(key: bytes | None, link_id: int = 3, now: float = NOW0, sysid: int = 255, compid: int = 190):
    """A pymavlink encoder that signs with ``key`` (None: unsigned), its clock at ``now``."""
    c = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        c.signing.secret_key = key
        c.signing.link_id = link_id
        c.signing.sign_outgoing = True
        c.signing.timestamp = ts_at(now)
    return c


class SignedRig:
    """A GroundStation with a key, one udpout link, a client parser that verifies with the key."""

    def __init__(self, key: bytes | None = KEY):
        self.gcs = gs.GroundStation(ControllerParams(), gs.GcsConfig(),
                                    signing=sgn.Signing(key, unix_offset_s=OFFSET) if key else None)
        self.addr = ("127.0.0.1", 14550)
        self.gcs.add_link("l0", self.addr)
        self.now = NOW0
        self.rx = mav.MAVLink(None)            # verifies our frames (raises on a bad one)
        self.rx.signing.secret_key = key
        self.frames: list[bytes] = []
        self.inbox: list = []
        self.events: list = []

    def snap(self):
        return gs.VehicleSnapshot(time_usec=-1, steps=0, state=None, out=None, controls=(0.0,) * 16,
                                  channels=(0, 1, 2, 3), h_cmd_m=350.0, eso_err=None, hil_silent_s=float("inf"),
                                  stale=False, kind=0, hil_rejected=0)

    def feed(self, buf: bytes):
        self.gcs.receive_datagram(0, bytes(buf), ("127.0.0.1", 40000), self.now, self.snap())
        self.pump()

    def send(self, msg, enc):
        buf = msg.pack(enc)
        enc.seq = (enc.seq + 1) & 0xFF
        self.feed(buf)
        return bytes(buf)

    def pump(self):
        while (ev := self.gcs.next_event()) is not None:
            self.events.append(ev)
        for _, buf, _ in self.gcs.datagrams_to_send():
            self.frames.append(buf)
            self.inbox += self.rx.parse_buffer(buf) or []

    def take(self, type_: str):
        got = [m for m in self.inbox if m.get_type() == type_]
        self.inbox = [m for m in self.inbox if m.get_type() != type_]
        return got

    def stats(self):
        return self.gcs.report()["links"][0]


def param_set(name="BS_K2", value=8.5):
    return mav.MAVLink_param_set_message(1, 1, name.encode(), value, mav.MAV_PARAM_TYPE_REAL32)


def change_alt(alt=360.0):
    return mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_DO_CHANGE_ALTITUDE, 0, alt,
                                            mav.MAV_FRAME_GLOBAL, 0, 0, 0, 0, 0)


# ------------------------------------------------------------------------------ keys

def test_key_formats_hex_or_passphrase_as_mavproxy_derives_it():
    from MAVProxy.modules.mavproxy_signing import SigningModule

    mavproxy_key = SigningModule.passphrase_to_key(None, PASSPHRASE)     # MAVProxy's own derivation
    assert sgn.parse_key(PASSPHRASE + "\n", "f") == mavproxy_key == KEY
    assert sgn.parse_key(f"  {KEY.hex().upper()}\r\n", "f") == KEY       # 64 hex digits: the key itself
    assert sgn.parse_key(KEY.hex()[:63], "f") == hashlib.sha256(KEY.hex()[:63].encode()).digest()
    for bad in ("", " \n", "two\nlines"):
        with pytest.raises(sgn.SigningKeyError, match="f (is empty|holds several lines)"):
            sgn.parse_key(bad, "f")
    fp = sgn.fingerprint(KEY)
    assert len(fp) == 8 and fp not in KEY.hex() and fp not in PASSPHRASE
    assert KEY.hex() not in repr(sgn.Signing(KEY)) and str(KEY) not in repr(sgn.Signing(KEY))


def test_load_signing_key_sources_and_errors(tmp_path):
    from sitl.link.signing import load_signing_key

    f = tmp_path / "key"
    f.write_text(KEY.hex() + "\n")
    f.chmod(0o600)
    assert load_signing_key(str(f), {}) == (KEY, f"file {f}")
    assert load_signing_key(None, {sgn.KEY_ENV: PASSPHRASE}) == (KEY, "$SAUCER_SITL_SIGNING_KEY")
    assert load_signing_key(None, {}) is None
    with pytest.raises(sgn.SigningKeyError, match="both --signing-key-file and"):
        load_signing_key(str(f), {sgn.KEY_ENV: PASSPHRASE})
    with pytest.raises(sgn.SigningKeyError, match="No such file"):
        load_signing_key(str(tmp_path / "missing"), {})
    with pytest.raises(sgn.SigningKeyError, match="not a regular file"):
        load_signing_key(str(tmp_path), {})
    with pytest.raises(sgn.SigningKeyError, match="is empty"):
        load_signing_key(None, {sgn.KEY_ENV: ""})
    with pytest.raises(sgn.SigningKeyError, match="not the key") as err:   # the key where a path belongs
        load_signing_key(KEY.hex(), {})
    assert KEY.hex() not in str(err.value)


# ------------------------------------------------------------------------------ sans-IO core

def test_signed_param_set_and_altitude_command_are_applied():
    rig = SignedRig()
    enc = client(KEY)
    rig.send(param_set(), enc)
    rig.send(change_alt(), enc)
    assert [type(e).__name__ for e in rig.events] == ["ParamsChanged", "AltitudeTarget"]
    assert rig.events[0].name == "BS_K2" and rig.events[1].alt_m == 360.0
    assert [(m.param_id, m.param_value) for m in rig.take("PARAM_VALUE")] == [("BS_K2", 8.5)]
    assert [(a.command, a.result) for a in rig.take("COMMAND_ACK")] == [
        (mav.MAV_CMD_DO_CHANGE_ALTITUDE, mav.MAV_RESULT_ACCEPTED)]
    st = rig.stats()
    assert st["rx_messages"] == 2 and not any(k.startswith("rejected_") for k in st)
    assert rig.gcs.report()["signing"] == {"enabled": True, "key_fingerprint": sgn.fingerprint(KEY),
                                           "streams": 1, "rejected": {}}


def test_unsigned_commands_are_dropped_counted_unanswered_and_announced_once_per_burst():
    rig = SignedRig()
    enc = client(None)
    for _ in range(3):
        rig.send(param_set(), enc)
        rig.send(change_alt(), enc)
    rig.send(mav.MAVLink_param_request_list_message(1, 1), enc)
    assert rig.events == [] and rig.take("PARAM_VALUE") == [] and rig.take("COMMAND_ACK") == []
    st = rig.stats()
    assert st["rejected_unsigned"] == 7 and st.get("rx_messages", 0) == 0
    texts = [m.text for m in rig.take("STATUSTEXT")]
    assert "".join(texts) == "signing: rejected unsigned PARAM_SET from 127.0.0.1:40000"   # one (in 2 chunks)
    log = rig.gcs.pop_log()
    assert len(log) == 1 and "(unsigned)" in log[0] and "PARAM_SET from 127.0.0.1:40000" in log[0]
    rig.now += 1.5                                           # the burst's summary from the timer
    rig.gcs.handle_timer(rig.now, rig.snap())
    assert rig.gcs.pop_log() == ["autopilot: GCS signing: 6 x rejected message (unsigned) in the last 1.5 s "
                                 "(total 7)"]
    assert rig.gcs.report()["signing"]["rejected"] == {"unsigned": 7}
    # an unsigned sender neither learns a udpin link's peer nor keeps it alive
    rig2 = gs.GroundStation(ControllerParams(), signing=sgn.Signing(KEY, OFFSET))
    rig2.add_link("in", None)
    rig2.receive_datagram(0, bytes(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(client(None))),
                          ("10.0.0.9", 1), NOW0, rig.snap())
    assert rig2.links[0].peer is None and rig2.links[0].stats["rejected_unsigned"] == 1
    # the shell is told the datagram was dropped (so gcs.tlog keeps it only within its budget)
    hb = bytes(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(client(None)))
    assert rig2.receive_datagram(0, hb, ("10.0.0.9", 1), NOW0, rig.snap()) is GcsDrop.SIGNING_REJECTED
    signed = bytes(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(client(KEY)))
    assert rig2.receive_datagram(0, signed, ("10.0.0.9", 1), NOW0, rig.snap()) is None


def test_mavlink1_frames_are_unsigned():
    rig = SignedRig()
    enc = client(None)
    rig.feed(param_set().pack(enc, force_mavlink1=True))
    assert rig.events == [] and rig.stats()["rejected_unsigned"] == 1


def test_wrong_key_is_a_bad_signature_and_cannot_lock_out_the_real_client():
    rig = SignedRig()
    bad = client(OTHER_KEY, now=NOW0 + 3600)          # forged, an hour ahead, on the real client's stream
    rig.send(param_set(value=9.5), bad)
    rig.send(change_alt(380.0), bad)
    assert rig.events == [] and rig.take("PARAM_VALUE") == [] and rig.take("COMMAND_ACK") == []
    assert rig.stats()["rejected_bad_signature"] == 2
    good = client(KEY)                                  # same (link_id, sysid, compid), true clock
    rig.send(param_set(value=8.5), good)
    assert [e.value for e in rig.events] == [8.5]       # (pymavlink's own check would reject it now)
    # an altered payload with a recomputed CRC is caught by the signature
    buf = bytearray(param_set(value=8.75).pack(good))
    buf[10 + 0] ^= 0x01                                 # param_value's low byte
    crc = mav.x25crc(bytes(buf[1:-15]) + bytes([mav.MAVLink_param_set_message.crc_extra]))
    buf[-15:-13] = crc.crc.to_bytes(2, "little")
    rig.feed(bytes(buf))
    assert len(rig.events) == 1 and rig.stats()["rejected_bad_signature"] == 3


def test_a_replayed_frame_and_an_old_new_stream_are_rejected():
    rig = SignedRig()
    enc = client(KEY)
    frame = rig.send(param_set(value=8.5), enc)
    rig.send(param_set(value=7.0), enc)                 # back to the default
    rig.feed(frame)                                     # the same bytes again: would set 8.5
    assert [e.value for e in rig.events] == [8.5, 7.0]
    assert rig.stats()["rejected_replayed"] == 1
    older = client(KEY, link_id=9, now=NOW0 - 61.0)     # a stream never seen, 61 s behind our clock
    rig.send(change_alt(), older)
    assert rig.stats()["rejected_stale"] == 1 and len(rig.events) == 2
    recent = client(KEY, link_id=10, now=NOW0 - 59.0)   # within the spec's minute: accepted
    rig.send(change_alt(), recent)
    assert isinstance(rig.events[-1], gs.AltitudeTarget)


def test_every_outgoing_frame_is_signed_with_the_key_and_fresh_increasing_timestamps():
    rig = SignedRig()
    enc = client(KEY)
    rig.send(mav.MAVLink_param_request_list_message(1, 1), enc)
    for _ in range(3):
        rig.now += 0.5
        rig.gcs.handle_timer(rig.now, rig.snap())
        rig.pump()
    assert len(rig.frames) > 60
    assert len(rig.inbox) == len(rig.frames)            # pymavlink verified every one with the key
    assert all(m.get_signed() and m.get_link_id() == 0 for m in rig.inbox)
    stamps = [int.from_bytes(f[-12:-6], "little") for f in rig.frames]
    assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False))
    assert ts_at(NOW0) <= stamps[0] and stamps[-1] <= ts_at(rig.now) + len(stamps)
    wrong = mav.MAVLink(None)                           # and nobody without it accepts them
    wrong.signing.secret_key = OTHER_KEY
    wrong.robust_parsing = True
    assert all(m.get_type() == "BAD_DATA" for f in rig.frames[:10] for m in wrong.parse_buffer(f))


def test_setup_signing_over_the_link_is_ignored():
    rig = SignedRig()
    rig.send(mav.MAVLink_setup_signing_message(1, 1, list(OTHER_KEY), ts_at(NOW0)), client(KEY))
    assert any("SETUP_SIGNING ignored" in m.text for m in rig.take("STATUSTEXT"))
    rig.send(param_set(), client(OTHER_KEY, link_id=4))
    assert rig.events == [] and rig.stats()["rejected_bad_signature"] == 1


def test_without_a_key_nothing_changes_and_signed_frames_are_accepted():
    rig = SignedRig(key=None)
    rig.send(param_set(value=8.5), client(None))
    rig.send(param_set(value=9.0), client(OTHER_KEY))
    assert [e.value for e in rig.events] == [8.5, 9.0]
    plain = mav.MAVLink(None)
    assert all(not m.get_signed() and not (m._header.incompat_flags & 1)
               for f in rig.frames for m in plain.parse_buffer(f))
    assert rig.gcs.report()["signing"] == {"enabled": False}


# ------------------------------------------------------------------------------ end to end

STARTUP_S = 120.0      # the autopilot's first heartbeat (numba cache load on a busy machine)


@pytest.fixture
def mavlink2(monkeypatch):
    """pymavlink's mavutil speaking MAVLink 2 (restored afterwards)."""
    from pymavlink import mavutil

    before = mavutil.current_dialect
    monkeypatch.setenv("MAVLINK20", "1")
    mavutil.set_dialect("common")
    yield mavutil
    monkeypatch.delenv("MAVLINK20")
    mavutil.set_dialect(before)


class Client:
    """A pymavlink ground station (``udpin``: the autopilot sends to it), keyed or not."""

    def __init__(self, mavutil, port: int, sysid: int, key: bytes | None = None, link_id: int = 0):
        self.m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=sysid, source_component=190)
        self.key = key
        self.link_id = link_id
        self.seen: list = []

    def connect(self, timeout: float = STARTUP_S):
        hb = self.m.wait_heartbeat(timeout=timeout)
        assert hb is not None, "no heartbeat from the autopilot"
        if self.key is not None:                     # after the switch to MAVLink 2 on the first frame
            self.m.setup_signing(self.key, sign_outgoing=True, link_id=self.link_id)
        return hb

    def collect(self, seconds: float, types=None) -> list:
        """Messages received for ``seconds`` (of ``types``)."""
        out, t_end = [], time.monotonic() + seconds
        while (left := t_end - time.monotonic()) > 0:
            m = self.m.recv_match(type=types, blocking=True, timeout=min(left, 0.2))
            if m is not None:
                out.append(m)
        return out

    def wait(self, types, pred, timeout: float = 10.0):
        """The first message (of ``types``) for which ``pred`` holds; all received kept in ``seen``."""
        t_end = time.monotonic() + timeout
        while (left := t_end - time.monotonic()) > 0:
            m = self.m.recv_match(type=types, blocking=True, timeout=min(left, 0.2))
            if m is not None:
                self.seen.append(m)
                if pred(m):
                    return m
        raise AssertionError(f"no {types} matching within {timeout} s")

    def attempt(self, value: float, alt: float) -> None:
        """PARAM_SET BS_K2 and DO_CHANGE_ALTITUDE (AMSL)."""
        self.m.mav.param_set_send(1, 1, b"BS_K2", value, mav.MAV_PARAM_TYPE_REAL32)
        self.m.mav.command_long_send(1, 1, mav.MAV_CMD_DO_CHANGE_ALTITUDE, 0, alt, mav.MAV_FRAME_GLOBAL,
                                     0, 0, 0, 0, 0)

    def close(self):
        self.m.close()


def secrets_absent(blobs: dict[str, bytes]) -> None:
    """Neither the key (raw, hex either case) nor the passphrase appears in any blob."""
    needles = [KEY, KEY.hex().encode(), KEY.hex().upper().encode(), PASSPHRASE.encode()]
    for name, blob in blobs.items():
        for n in needles:
            assert n not in blob, f"the signing key appears in {name}"


def run_dir_blobs(d: Path) -> dict[str, bytes]:
    files = [p for p in d.rglob("*") if p.is_file()]
    assert files
    return {str(p): p.read_bytes() for p in files}


def key_file(tmp: Path, text: str) -> Path:
    f = tmp / "gcs.key"
    f.write_text(text + "\n")
    f.chmod(0o600)
    return f


@pytest.mark.e2e
def test_mavproxy_without_the_key_is_ignored_with_signing_key_it_tunes_and_commands(tmp_path, procs, env):
    from test_gcs_clients import mavproxy

    port = launcher.free_udp_port()
    mp = mavproxy(tmp_path, port, procs, env)
    out = tmp_path / "run"
    ap_env = dict(env, **{sgn.KEY_ENV: PASSPHRASE})            # the passphrase MAVProxy is given
    err = open(tmp_path / "ap.err", "wb")
    ap = subprocess.Popen(cli("autopilot", "--hil", f"udpin:127.0.0.1:{launcher.free_udp_port()}", "--out", str(out),
                              "--gcs", f"udpout:127.0.0.1:{port}"), stderr=err, stdout=err, env=ap_env)
    procs.append(ap)
    try:
        mp.expect(r"AP: signing: rejected unsigned", timeout=STARTUP_S)      # its own requests, refused
        (tmp_path / "bad.parm").write_text("BS_K2 9.5\n")
        mark = mp.send("long DO_CHANGE_ALTITUDE 380 0")
        mp.send(f"param forceload {tmp_path / 'bad.parm'}")                  # PARAM_SET without the list
        mp.expect(r"timeout setting BS_K2", since=mark, timeout=30)          # 3 tries, no PARAM_VALUE
        assert "COMMAND_ACK" not in mp.out[mark:] and "AP: param" not in mp.out[mark:]
        assert f"Received {N_PARAMS} parameters" not in mp.out
        mark = mp.send(f"signing key {PASSPHRASE}")
        mp.expect(r"Setup signing key", since=mark)
        mark = mp.send("param fetch")
        mp.expect(rf"Received {N_PARAMS} parameters", since=mark, timeout=30)
        mark = mp.send("param set BS_K2 8.5")
        mp.expect(r"AP: param BS_K2 = 8\.5", since=mark)
        mark = mp.send("long DO_CHANGE_ALTITUDE 360 0")
        mp.expect(r"Got COMMAND_ACK: DO_CHANGE_ALTITUDE: ACCEPTED", since=mark)
    finally:
        mp.p.kill()                  # "exit" and SIGTERM take it > 15 s; nothing of MAVProxy's is checked after
        mp.p.wait(timeout=10)
        ap.send_signal(signal.SIGTERM)
        rc = ap.wait(timeout=30)
        err.close()
    assert rc == 0, (tmp_path / "ap.err").read_text()[-2000:]
    events = json.loads((out / "gcs_events.json").read_text())
    assert [(e["event"], e.get("name"), e.get("value"), e.get("alt_m")) for e in events] == [
        ("param", "BS_K2", 8.5, None), ("altitude", None, None, 360.0)]
    link = json.loads((out / "autopilot_report.json").read_text())["gcs"]["links"][0]
    assert link["rejected_unsigned"] >= 4 and link["rx_messages"] >= 4
    log = (tmp_path / "ap.err").read_bytes()
    assert f"(key {sgn.fingerprint(KEY)} from $SAUCER_SITL_SIGNING_KEY)".encode() in log
    secrets_absent({"autopilot output": log, **run_dir_blobs(out)})


def _children(pid: int) -> list[bytes]:
    """Command lines of the child processes of ``pid``."""
    out = []
    for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split():
        try:
            out.append(Path(f"/proc/{c}/cmdline").read_bytes())
        except OSError:
            pass
    return out


@pytest.mark.e2e
def test_pymavlink_without_the_key_cannot_change_a_parameter_or_the_altitude_with_it_can(
        tmp_path, procs, env, mavlink2):
    """``saucer-sitl fly`` with a key file (passed to the autopilot child by path) and three
    pymavlink ground stations: without the key, with a wrong key, with the key."""
    ports = [launcher.free_udp_port() for _ in range(3)]
    unkeyed = Client(mavlink2, ports[0], 201)
    wrong = Client(mavlink2, ports[1], 202, OTHER_KEY, link_id=5)
    keyed = Client(mavlink2, ports[2], 203, KEY, link_id=6)
    clients = (unkeyed, wrong, keyed)
    kf = key_file(tmp_path, KEY.hex().upper())                 # the key as 64 hex digits
    out = tmp_path / "run"
    argv = ["fly", "--duration", "30", "--out", str(out), "--quiet", "--json", "--signing-key-file", str(kf)]
    for p in ports:
        argv += ["--gcs", f"udpout:127.0.0.1:{p}"]
    so, se = open(tmp_path / "fly.out", "wb"), open(tmp_path / "fly.err", "wb")
    fly = subprocess.Popen(cli(*argv), stdout=so, stderr=se, env=env)
    procs.append(fly)
    try:
        for c in clients:
            c.connect()
        children = _children(fly.pid)
        hb = keyed.wait("HEARTBEAT", lambda m: True)
        assert hb.get_signed() and hb.get_link_id() == 2          # verified by pymavlink with the key
        # the flight has started (ATTITUDE needs a state; the ground-station link is up while the
        # simulator still compiles on a first run, and a change then lands before the first step)
        keyed.wait("ATTITUDE", lambda m: True, timeout=300)
        for _ in range(3):                                        # without the key, with a wrong one
            unkeyed.attempt(9.5, 380.0)
            wrong.attempt(9.0, 390.0)
        texts = [keyed.wait("STATUSTEXT", lambda m: "signing: rejected" in m.text).text for _ in range(2)]
        assert {t.split()[2] for t in texts} == {"unsigned", "bad_signature"}     # the operator is told
        keyed.m.mav.param_request_read_send(1, 1, b"BS_K2", -1)
        assert keyed.wait("PARAM_VALUE", lambda m: m.param_id == "BS_K2").param_value == 7.0  # unchanged
        keyed.attempt(8.5, 360.0)                                 # with the key
        assert keyed.wait("PARAM_VALUE", lambda m: m.param_id == "BS_K2").param_value == 8.5
        ack = keyed.wait("COMMAND_ACK", lambda m: m.command == mav.MAV_CMD_DO_CHANGE_ALTITUDE)
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        unkeyed.wait(None, lambda m: m.get_type() == "PARAM_VALUE")   # it reads the signed traffic (the
        seen = unkeyed.seen                                            # keyed change, broadcast), but
        assert [(m.param_id, m.param_value) for m in seen if m.get_type() == "PARAM_VALUE"] == [("BS_K2", 8.5)]
        assert not [m for m in seen if m.get_type() == "COMMAND_ACK"]  # its own writes got no answer
        assert {m.get_type() for m in wrong.collect(0.3)} == {"BAD_DATA"}     # a wrong key reads nothing
        rc = fly.wait(timeout=180)
    finally:
        for c in clients:
            c.close()
        so.close()
        se.close()
    assert rc == 0, (tmp_path / "fly.err").read_text()[-2000:]
    events = json.loads((out / "gcs_events.json").read_text())
    assert [(e["event"], e.get("name"), e.get("value"), e.get("alt_m")) for e in events] == [
        ("param", "BS_K2", 8.5, None), ("altitude", None, None, 360.0)]        # the keyed client's only
    assert all(e["after_time_us"] >= 0 for e in events)                       # applied in flight
    rep = json.loads((out / "autopilot_report.json").read_text())["gcs"]
    links = rep["links"]
    assert links[0]["rejected_unsigned"] == 6 and "rx_messages" not in links[0]
    assert links[1]["rejected_bad_signature"] == 6 and "rx_messages" not in links[1]
    assert not any(k.startswith("rejected_") for k in links[2]) and links[2]["rx_messages"] == 3
    assert rep["signing"]["enabled"] and rep["signing"]["key_fingerprint"] == sgn.fingerprint(KEY)
    assert json.loads((tmp_path / "fly.out").read_text())["diverged"] is False
    ap_cmd = [c for c in children if b"\0autopilot\0" in c]
    sim_cmd = [c for c in children if b"\0sim\0" in c]
    assert len(ap_cmd) == 1 and len(sim_cmd) == 1
    assert f"--signing-key-file\0{kf}\0".encode() in ap_cmd[0] and b"signing" not in sim_cmd[0]
    log = (tmp_path / "fly.err").read_text()
    assert f"signing required on every ground-station link (key {sgn.fingerprint(KEY)} from file {kf})" in log
    assert "rejected message (unsigned)" in log and "rejected message (bad_signature)" in log
    secrets_absent({"argv": b"\n".join(children), "stdout": (tmp_path / "fly.out").read_bytes(),
                    "stderr": (tmp_path / "fly.err").read_bytes(), **run_dir_blobs(out)})
    assert (out / "gcs.tlog").stat().st_size > 10_000         # the signed traffic was logged, not the key


@pytest.mark.e2e
def test_a_bad_key_source_exits_2_saying_what_to_fix_without_echoing_the_key(tmp_path, env):
    good = key_file(tmp_path, PASSPHRASE)
    two = tmp_path / "two.key"
    two.write_text(f"{PASSPHRASE}\nsecond line\n")
    hil = ["--hil", f"udpin:127.0.0.1:{launcher.free_udp_port()}", "--no-gcs"]
    cases = {   # argv, extra environment, what stderr must say
        "missing": (["autopilot", *hil, "--signing-key-file", str(tmp_path / "nope.key")], {},
                    f"signing key file {tmp_path / 'nope.key'}: No such file or directory; give a readable file"),
        "empty env": (["autopilot", *hil], {sgn.KEY_ENV: ""}, "$SAUCER_SITL_SIGNING_KEY is empty"),
        "two lines": (["autopilot", *hil, "--signing-key-file", str(two)], {}, "holds several lines"),
        "key as path": (["autopilot", *hil, "--signing-key-file", KEY.hex()], {}, "not the key"),
        "both": (["fly", "--signing-key-file", str(good), "--duration", "1"], {sgn.KEY_ENV: PASSPHRASE},
                 "both --signing-key-file and $SAUCER_SITL_SIGNING_KEY are set"),
        "in-process": (["fly", "--in-process", "--signing-key-file", str(good), "--duration", "1"], {},
                       "--signing-key-file needs the two-process run"),
    }
    running = {name: subprocess.Popen(cli(*argv), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                      env=dict(env, **extra)) for name, (argv, extra, _) in cases.items()}
    for name, p in running.items():
        stdout, stderr = p.communicate(timeout=120)
        assert p.returncode == 2, (name, stderr.decode()[-1500:])
        assert cases[name][2] in stderr.decode(), (name, stderr.decode()[-1500:])
        assert b"error: " in stderr and b"Traceback" not in stderr
        secrets_absent({name: stdout + stderr})
        assert b"second line" not in stderr
    assert not (tmp_path / "run").exists()
