"""Serial HIL links (sitl/link/serial_link.py, sitl/link/endpoints.py): connection strings, the wire
arithmetic, a real pseudo-terminal as the device, refusals with exit status 2, and the two
processes flying over a pty pair (``fly --link pty``; those are marked e2e)."""

import dataclasses
import fcntl
import os
import struct
import subprocess
import termios
import time
import tty

import numpy as np
import pytest
from conftest import cli

from autopilot.controller import ControllerParams
from sitl import scenario
from sitl.flight import in_process, launcher
from sitl.link import endpoints, hil
from sitl.link.endpoints import EndpointError
from sitl.link.serial_link import (
    SerialEndpoint,
    SerialLink,
    check_serial_rate,
    highest_round_rate_hz,
    hil_step_bytes,
    open_serial,
    rate_limit_hz,
    wire_time_s,
)
from telemetry import rundir


@pytest.fixture
def pty_pair():
    """(master fd, slave path) of a raw pty; both closed afterwards."""
    master, slave = os.openpty()
    tty.setraw(slave)
    yield master, os.ttyname(slave)
    for fd in (master, slave):
        try:
            os.close(fd)
        except OSError:
            pass


@pytest.mark.parametrize("spec, device, baud", [
    ("/dev/ttyACM0,921600", "/dev/ttyACM0", 921600),        # MAVProxy's --master DEVICE,BAUD
    ("/dev/ttyUSB0:57600", "/dev/ttyUSB0", 57600),
    ("serial:/dev/ttyUSB0:57600", "/dev/ttyUSB0", 57600),
    ("serial:/dev/ttyS1,115200", "/dev/ttyS1", 115200),
    ("/dev/serial/by-id/usb-PX4_FMU_v5.x_0-if00,921600", "/dev/serial/by-id/usb-PX4_FMU_v5.x_0-if00", 921600),
    ("/dev/ttyACM0", "/dev/ttyACM0", 115200),               # pymavlink's default baud
    ("COM3,57600", "COM3", 57600),
])
def test_serial_connection_strings(spec, device, baud):
    ep = endpoints.parse(spec)
    assert ep == SerialEndpoint(device, baud)
    assert endpoints.parse(str(ep)) == ep
    endpoints.check_endpoint("x", ep, allow_remote=False)    # not network-exposed: no refusal


@pytest.mark.parametrize("spec, says", [("/dev/ttyACM0,fast", "not a whole number"),
                                        ("/dev/ttyACM0,0", "out of range"),
                                        ("serial:", "expected DEVICE,BAUD"),
                                        ("tcp:127.0.0.1:5760", "not supported")])
def test_bad_serial_strings_say_what_to_fix(spec, says):
    with pytest.raises(EndpointError, match=says):
        endpoints.parse(spec)


def test_wire_arithmetic_of_the_hil_frames():
    b = hil_step_bytes()
    assert b == {"state": 68, "controls": 93, "timesync": 28}
    assert hil_step_bytes(signed=True)["controls"] == 106
    # pymavlink frames HIL_ACTUATOR_CONTROLS (no trailing zeros) in exactly that many bytes
    full = hil.encode_hil_actuator_controls(123456789, np.full(16, 0.5), 1, 1, 0, 1, 1)
    assert len(full) == b["controls"]
    assert wire_time_s(93, 921600) == pytest.approx(1.009e-3, rel=1e-3)   # so 1 kHz cannot fit
    assert wire_time_s(93, 57600) == pytest.approx(16.1e-3, rel=1e-2)
    assert rate_limit_hz(921600) < 1000 < rate_limit_hz(2_000_000)
    assert 500 < rate_limit_hz(921600) and 40 < rate_limit_hz(57600) < 62


def test_a_rate_the_line_cannot_carry_is_refused_naming_the_highest_that_fits():
    with pytest.raises(EndpointError, match=r"--rate 800\b"):
        check_serial_rate(921600, 1000.0)
    check_serial_rate(921600, 800.0)
    with pytest.raises(EndpointError, match=r"--rate 50\b"):
        check_serial_rate(57600, 100.0)
    with pytest.raises(EndpointError, match=r"at 2x.*--rate 400\b"):
        check_serial_rate(921600, 800.0, speed=2.0)      # twice the frames per wall second


def test_opening_a_device_that_is_missing_or_busy_is_refused(pty_pair):
    with pytest.raises(EndpointError, match="does not exist"):
        open_serial(SerialEndpoint("/dev/ttyACM_no_such_board", 921600))
    _, path = pty_pair
    first = open_serial(SerialEndpoint(path, 921600))
    try:
        with pytest.raises(EndpointError, match="busy"):
            open_serial(SerialEndpoint(path, 921600))
    finally:
        first.close()


def test_serial_link_gives_whole_frames_from_split_and_glued_reads(pty_pair):
    master, path = pty_pair
    link = SerialLink(SerialEndpoint(path, 921600))
    try:
        frames = [hil.encode_hil_actuator_controls(1000 * k + 1, np.full(16, 0.1 * k), 1, 1, k, 1, 1)
                  for k in range(1, 6)]
        with pytest.raises(BlockingIOError):
            link.recvfrom(2048)                           # nothing on the line yet
        stream = b"\x55\xfd\x03" + b"".join(frames)       # noise with a start byte, then 5 frames glued
        os.write(master, stream[:50])
        time.sleep(0.05)
        got = []
        with pytest.raises(BlockingIOError):              # half a frame: nothing yet
            got.append(link.recvfrom(2048))
        os.write(master, stream[50:])
        deadline = time.monotonic() + 5.0
        while len(got) < len(frames) and time.monotonic() < deadline:
            try:
                got.append(link.recvfrom(2048))
            except BlockingIOError:
                time.sleep(0.01)
        if len(got) < len(frames):      # say where the bytes are: read and unparsed, or still in the kernel
            waiting = struct.unpack("i", fcntl.ioctl(link.fd, termios.FIONREAD, b"\0\0\0\0"))[0]
            pytest.fail(f"{len(got)} of {len(frames)} frames in 5 s: the link read {link.rx_bytes} of "
                        f"{len(stream)} bytes, {waiting} still in the kernel, parser {link.parser.counters()}")
        assert [f for f, _ in got] == frames
        assert {a for _, a in got} == {(path, 921600)}
        assert not link.pending
        assert link.parser.counters()["garbage_bytes"] == 3
        # and the other way: a frame written whole
        assert link.sendto(frames[0], ("ignored", 0)) == len(frames[0])
        time.sleep(0.05)
        assert os.read(master, 4096) == frames[0]
        assert link.report()["tx_frames"] == 1
    finally:
        link.close()


def test_a_hung_up_line_reads_as_connection_error_once(pty_pair):
    master, path = pty_pair
    link = SerialLink(SerialEndpoint(path, 57600))
    try:
        os.close(master)
        time.sleep(0.05)
        with pytest.raises(ConnectionError, match="hung up"):
            link.recvfrom(2048)
        assert link.hung_up
        with pytest.raises(BlockingIOError):      # once: the shell has stopped reading
            link.recvfrom(2048)
    finally:
        link.close()


def test_processes_refuse_a_missing_device_and_an_impossible_rate_with_status_2(tmp_path, env):
    p = subprocess.run(cli("sim", "--hil", "/dev/ttyACM_no_such_board,921600", "--duration", "1"),
                       env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "does not exist" in p.stderr
    p = subprocess.run(cli("autopilot", "--hil", "serial:/dev/ttyACM_no_such_board:57600", "--duration", "1"),
                       env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "does not exist" in p.stderr
    p = subprocess.run(cli("fly", "--link", "pty", "--baud", "921600", "--real-time", "--duration", "1",
                           "--out", str(tmp_path / "run")), env=env, capture_output=True, text=True, timeout=120)
    # the HIL link is signed by default: 106-byte controls, so 625 Hz (1 kHz unsigned: 800 Hz)
    assert p.returncode == 2 and "--rate 625" in p.stderr, p.stderr


def paper(duration_s: float | None = None, rate_hz: float = 1000.0):
    sc = scenario.load().with_rate(rate_hz)
    return sc if duration_s is None else dataclasses.replace(sc, duration_s=duration_s)


@pytest.mark.e2e
def test_lockstep_over_a_pty_line_at_921600_baud_is_bit_identical_to_the_in_process_loop(tmp_path):
    """1 kHz over a serial line with the wire time emulated: slower (each step waits for 93 +
    68 bytes on the line) but the same flight, bit for bit (and so the UDP flight's)."""
    sc = paper(6.0)
    params = ControllerParams()
    ref = in_process.fly(sc, params)
    summary, out, status = launcher.fly_two_process(sc, params, None, str(tmp_path / "run"), timeout_s=20.0,
                                                    link="pty", baud=921600)
    assert status == 0, summary
    run = rundir.read(out)
    assert np.array_equal(run["sim"], ref.sim)
    assert np.array_equal(run["ap"], ref.ap)
    assert summary["link"] == {"kind": "pty", "baud": 921600, "usb_frame_ms": 0.0}
    up = summary["relay_report"]["measured_delay_ms"]["up"]["mean"]
    assert up >= 0.9 * wire_time_s(93, 921600) * 1e3      # the line's time was really spent
    assert summary["sim_report"]["serial"]["parser"]["frames"] >= sc.steps
    from sitl.flight import replay
    from telemetry import journal

    assert replay.replay(*journal.read(out / journal.FILENAME)).reproduced


@pytest.mark.e2e
def test_real_time_paper_scenario_over_a_pty_line_at_the_highest_rate_it_carries(tmp_path):
    """921600 baud carries 625 Hz signed (800 Hz unsigned; not 1 kHz): the paper's Section 5 in
    real time over the line, within the paper's band (max |h - h_d| < 0.5 m, < 0.2 m after 20 s).

    Flown to t = 66 s: the start, the decaying sines and the 10 N·m pulse at 60-60.5 s with its
    recovery; what follows is the sines' steady state (in memory at 625 Hz the largest error
    after 20 s is 2.6 mm at 60.2 s, 2.4 mm after 66 s), and the 34 s it would add are a worker's
    wall time, not a harder test (test_loop_delay flies another real-time pty line)."""
    rate = highest_round_rate_hz(rate_limit_hz(921600, signed=True))
    assert rate == 625
    sc = paper(66.0, rate_hz=rate)
    summary, out, status = launcher.fly_two_process(sc, ControllerParams(), None, str(tmp_path / "rt"),
                                                    realtime=True, timeout_s=20.0, link="pty", baud=921600)
    assert status == 0, {k: summary.get(k) for k in ("diverged", "max_abs_error_m", "sim_report")}
    assert not summary["diverged"]
    assert summary["max_abs_error_m"] < 0.5
    assert summary["max_abs_error_after_20s_m"] < 0.2
    rep = summary["sim_report"]
    assert rep["steps"] == sc.steps and rep["serial"]["parser"]["bad_crc"] == 0
    # the autopilot measured the line: its TIMESYNC round trip holds both frames' wire time
    rtt = summary["autopilot_link"]["rtt_ms"]["p50"]
    assert rtt >= (wire_time_s(68, 921600) + wire_time_s(28, 921600)) * 1e3 * 0.9
    # and the serial session replays bit for bit from the autopilot's journal (issue 12, item 4)
    from sitl.flight import replay
    from telemetry import journal

    result = replay.replay(*journal.read(out / journal.FILENAME))
    assert result.reproduced and result.mode == "realtime" and result.steps > 0.9 * sc.steps


def test_a_saturated_line_drops_whole_frames_and_never_cuts_one(pty_pair):
    """Nobody reads the other end: the device's buffer fills, a frame is refused whole
    (BlockingIOError, counted), and what went on the line is whole frames only."""
    from sitl.link.stream import StreamParser

    master, path = pty_pair
    link = SerialLink(SerialEndpoint(path, 921600))
    try:
        frames = [hil.encode_hil_actuator_controls(1000 * k + 1, np.full(16, 0.01 * (k % 50)), 1, 1, k % 256, 1, 1)
                  for k in range(1, 2000)]
        sent, refused = [], 0
        for f in frames:
            try:
                link.sendto(f)
                sent.append(f)
            except BlockingIOError:
                refused += 1
        assert refused > 0 and link.report()["tx_dropped"] == refused
        parser, got = StreamParser(), []
        while True:
            try:
                chunk = os.read(master, 65536)
            except BlockingIOError:
                break
            if not chunk:
                break
            got += parser.feed(chunk)
            os.set_blocking(master, False)
            if link._tx:
                link._flush()          # the tail of a frame the device took in part goes out first
        assert parser.counters()["garbage_bytes"] == 0
        assert got == sent[:len(got)] and len(got) >= len(sent) - 1
    finally:
        link.close()
