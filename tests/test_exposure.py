"""Loopback by default: every socket the processes open binds 127.0.0.1 and says so at start;
anything else needs ``--allow-remote`` and is refused (exit 2, a message naming the flag)
without it. Checked on the running processes with psutil, not on what they print alone.
"""

from __future__ import annotations

import subprocess
import threading

import psutil
import pytest
from conftest import cli

from autopilot.process import DEFAULT_GCS
from scripts import cli as sitl_cli
from sitl.flight import launcher
from sitl.link import endpoints


def _udp_binds(pid: int) -> list[tuple[str, int]]:
    return sorted((c.laddr.ip, c.laddr.port) for c in psutil.Process(pid).net_connections(kind="udp4"))


def _start(args: list[str], ready: str, env, procs) -> tuple[subprocess.Popen, list[str]]:
    """Start ``saucer-sitl ARGS`` and wait (≤ 120 s) until a stderr line contains ``ready``."""
    p = subprocess.Popen(cli(*args), stderr=subprocess.PIPE, text=True, env=env)
    procs.append(p)
    lines: list[str] = []
    seen = threading.Event()

    def follow():
        for line in p.stderr:
            lines.append(line)
            if ready in line:
                seen.set()
    threading.Thread(target=follow, daemon=True).start()
    assert seen.wait(120), "".join(lines)
    return p, lines


def test_every_default_connection_string_is_loopback():
    parser = sitl_cli.build_parser()
    defaults = [parser.parse_args([cmd]).hil for cmd in ("sim", "autopilot")] + list(DEFAULT_GCS)
    assert len(defaults) == 4
    for spec in defaults:
        ep = endpoints.parse(spec)
        assert ep.bind_host == "127.0.0.1", spec
        endpoints.check_endpoint("default", ep, allow_remote=False)        # does not raise
    assert endpoints.parse("udpout:192.0.2.1:14550").bind_host == "0.0.0.0"   # reaching out hears the LAN


@pytest.mark.e2e
def test_running_processes_bind_only_loopback_and_say_so(procs, env):
    hil, gin, gout, relay_to = (launcher.free_udp_port() for _ in range(4))
    ap, ap_lines = _start(["autopilot", "--hil", f"udpin:127.0.0.1:{hil}", "--gcs", f"udpin:127.0.0.1:{gin}",
                           "--gcs", f"udpout:127.0.0.1:{gout}"], "ground-station links", env, procs)
    sim, sim_lines = _start(["sim", "--hil", f"udpout:127.0.0.1:{relay_to}", "--duration", "1"],
                            "sim: HIL link", env, procs)
    relay, relay_lines = _start(["relay", "--listen", "127.0.0.1:0", "--target", f"127.0.0.1:{relay_to}"],
                                "relay:", env, procs)
    binds = {name: _udp_binds(p.pid) for name, p in (("autopilot", ap), ("sim", sim), ("relay", relay))}
    assert len(binds["autopilot"]) == 3 and len(binds["sim"]) == 1 and len(binds["relay"]) == 2, binds
    assert {ip for b in binds.values() for ip, _ in b} == {"127.0.0.1"}, binds
    assert (("127.0.0.1", hil) in binds["autopilot"]) and (("127.0.0.1", gin) in binds["autopilot"])
    # each start line names the address bound and calls it loopback
    (hl,) = [ln for ln in ap_lines if "HIL link" in ln]
    assert f"udpin:127.0.0.1:{hil} on 127.0.0.1:{hil} (loopback)" in hl
    (gl,) = [ln for ln in ap_lines if "ground-station links" in ln]
    assert gl.count("(loopback)") == 2 and f"udpin:127.0.0.1:{gin} on 127.0.0.1:{gin}" in gl
    assert any(f"127.0.0.1:{port}" in gl for _, port in binds["autopilot"] if port not in (hil, gin))
    assert f"from 127.0.0.1:{binds['sim'][0][1]} (loopback)" in "".join(sim_lines)
    assert "(loopback) <->" in "".join(relay_lines)
    assert not any("WARNING" in ln for ln in ap_lines + sim_lines + relay_lines)


@pytest.mark.parametrize("argv", [
    ["autopilot", "--hil", "udpin:0.0.0.0:{p}"],
    ["autopilot", "--hil", "udpin:127.0.0.1:{p}", "--gcs", "udpin:0.0.0.0:{q}"],
    ["autopilot", "--hil", "udpin:127.0.0.1:{p}", "--gcs", "udpout:192.0.2.1:14550"],
    ["autopilot", "--hil", "udpin:127.0.0.1:{p}", "--rerun", "serve"],
    ["sim", "--hil", "udpout:192.0.2.1:{p}"],
    ["relay", "--listen", "0.0.0.0:{p}", "--target", "127.0.0.1:{q}"],
    ["relay", "--listen", "127.0.0.1:{p}", "--target", "192.0.2.1:{q}"],
    ["fly", "--gcs", "udpin:0.0.0.0:{p}", "--quiet"],
    ["fly", "--rerun", "serve", "--quiet"],
])
def test_a_socket_off_loopback_needs_allow_remote(argv, env):
    """Refused on the command line with exit status 2 and a message naming the flag (a
    regression would start a process that runs: the timeout ends the test)."""
    p, q = launcher.free_udp_port(), launcher.free_udp_port()
    r = subprocess.run(cli(*[a.format(p=p, q=q) for a in argv]), capture_output=True, text=True, env=env,
                       timeout=60)
    assert r.returncode == sitl_cli.EXIT_USAGE, r.stderr
    assert "--allow-remote" in r.stderr and ("not loopback" in r.stderr or "every interface" in r.stderr), r.stderr


@pytest.mark.e2e
def test_allow_remote_binds_every_interface_and_warns(procs, env):
    port = launcher.free_udp_port()
    ap, lines = _start(["autopilot", "--hil", f"udpin:0.0.0.0:{port}", "--no-gcs", "--allow-remote"],
                       "WARNING", env, procs)
    assert ("0.0.0.0", port) in _udp_binds(ap.pid)
    text = "".join(lines)
    assert f"on 0.0.0.0:{port} (NOT loopback)" in text and "listens on every interface" in text


@pytest.mark.e2e
def test_spawned_viewer_binds_loopback_only(procs):
    """``--rerun spawn`` starts the viewer itself with ``--bind 127.0.0.1`` (rr.spawn's viewer
    listens on every interface). No display here, so the same command line runs the viewer's
    headless gRPC server, and psutil checks where it listens."""
    import time

    from telemetry import rerun_stream

    port = launcher.free_udp_port()      # a free number; the viewer's server is TCP
    cmd = rerun_stream.viewer_command(port)
    assert cmd[cmd.index("--bind") + 1] == "127.0.0.1"
    p = subprocess.Popen([*cmd, "--serve-grpc"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    procs.append(p)
    listening: set = set()
    kids: list = []
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not listening:
            proc = psutil.Process(p.pid)         # the venv's `rerun` may be a launcher of the binary
            kids = proc.children(recursive=True)
            listening = {(c.laddr.ip, c.laddr.port) for q in [proc, *kids]
                         for c in q.net_connections(kind="tcp") if c.status == psutil.CONN_LISTEN}
            time.sleep(0.2)
    finally:
        for k in kids:
            k.kill()
        p.kill()
        p.wait(timeout=10)
    assert listening == {("127.0.0.1", port)}
