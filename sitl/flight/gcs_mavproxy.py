"""The MAVProxy ground-station probe (:mod:`sitl.flight.gcs_probe`): MAVProxy driven on its console in a
child process of its own (parameters, status, mode, changealt, REQUEST_MESSAGE), its tlog read back."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from sitl.flight.gcs_mavsdk import BIN
from sitl.flight.gcs_tlog import tlog_summary


class MavProxy:
    """MAVProxy (``mavproxy.py``) in a child process of its own, with commands on its stdin and
    its output collected for :meth:`find` / :meth:`expect`: the probe's driver and the tests'.

    ``url``: its ``--master`` (``udpin:127.0.0.1:14550``); ``workdir``: its tlog
    (``mavproxy.tlog``) and state directory; ``source_system``: its MAVLink system id.
    The process is ``self.p`` (a test registers it for clean-up); :meth:`close` ends it.
    """

    def __init__(self, url: str, workdir: Path, env: dict | None = None, source_system: int = 250) -> None:
        exe = shutil.which("mavproxy.py", path=str(BIN)) or shutil.which("mavproxy.py")
        if exe is None:
            raise FileNotFoundError("mavproxy.py not found (pip install -e .[test] installs MAVProxy)")
        self.tlog = workdir / "mavproxy.tlog"
        self.p = subprocess.Popen([sys.executable, exe, f"--master={url}", f"--logfile={self.tlog}",
                                   f"--state-basedir={workdir}", f"--source-system={source_system}"],
                                  cwd=workdir, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True, env=env, bufsize=1)
        self.out = ""
        self.lock = threading.Lock()
        threading.Thread(target=self._read, daemon=True).start()
        self.send("set requireexit True")          # so that "exit" ends it at once
        # every packet on disk as it is logged: MAVProxy's log writer flushes only at exit
        # otherwise, and an exit that hangs (seen in CI: killed 15 s after "exit") lost the
        # tlog's last unflushed 8 KB, the flight's last seconds
        self.send("set flushlogs True")

    def _read(self):
        for line in self.p.stdout:
            with self.lock:
                self.out += line

    def send(self, line: str) -> int:
        """Type ``line`` on MAVProxy's console; returns the output's length before it (a mark)."""
        with self.lock:
            mark = len(self.out)
        self.p.stdin.write(line + "\n")
        self.p.stdin.flush()
        return mark

    def find(self, pattern: str, timeout: float, since: int = 0) -> re.Match | None:
        """The first match of ``pattern`` in the output from offset ``since`` (a :meth:`send`
        mark) within ``timeout`` [s]; None when it did not come (or MAVProxy exited)."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            with self.lock:
                m = re.search(pattern, self.out[since:])
            if m or self.p.poll() is not None:
                return m
            time.sleep(0.05)
        return None

    def expect(self, pattern: str, timeout: float = 30.0, since: int = 0) -> re.Match:
        """:meth:`find` that raises :class:`TimeoutError` (with the output's tail) when the
        pattern does not come: for a caller to whom a missing line is a failure (a test)."""
        m = self.find(pattern, timeout, since)
        if m is None:
            with self.lock:
                tail = self.out[-3000:]
            raise TimeoutError(f"MAVProxy never printed {pattern!r} in {timeout:g} s; output:\n{tail}")
        return m

    def since(self, mark: int) -> str:
        """The output from offset ``mark`` on."""
        with self.lock:
            return self.out[mark:]

    def close(self) -> None:
        """``exit`` on its console; killed if it does not end within 15 s."""
        try:
            self.send("exit")
            self.p.wait(timeout=15)
        except (subprocess.TimeoutExpired, BrokenPipeError, OSError):
            self.p.kill()
            self.p.wait(timeout=5)


def probe_mavproxy(url: str, workdir: Path, *, param: str, param_value: float, mode: str | None = None,
                   alt_m: float | None = None, params_timeout_s: float = 60.0, env: dict | None = None,
                   source_system: int = 250) -> dict:
    """Run the MAVProxy probe against ``url``: parameters, status, mode, changealt, requested
    messages; its tlog summarised by :func:`tlog_summary`. ``mode``: the mode to change to
    (None: the first in MAVProxy's list); ``alt_m``: the changealt target (None: skipped)."""
    workdir.mkdir(parents=True, exist_ok=True)
    mp = MavProxy(url, workdir, env, source_system)
    res: dict[str, Any] = {"url": url}
    t0 = time.monotonic()
    try:
        m = mp.find(r"Received (\d+) parameters", params_timeout_s)
        res["params_received"] = int(m.group(1)) if m else None
        res["params_s"] = round(time.monotonic() - t0, 3)
        res["ftp_used"] = bool(re.search(r"ftp|FTP", mp.since(0)) and "param.pck" in mp.since(0))
        mark = mp.send("status")
        mp.find(r"SYS_STATUS \{", 5, mark)
        time.sleep(0.3)
        text = mp.since(mark)
        res["status_types"] = sorted(set(re.findall(r"^([A-Z_0-9]+) \{", text, re.M)))
        hb = re.search(r"HEARTBEAT \{([^}]*)\}", text)
        res["status_heartbeat"] = hb.group(1) if hb else None
        mark = mp.send(f"param fetch {param}")           # one value, whether or not the list is complete
        m = mp.find(rf"{param} = (-?[0-9.e+-]+)", 10, mark)
        res["param_fetch"] = float(m.group(1)) if m else None
        mark = mp.send(f"param show {param}")
        m = mp.find(rf"{param}\s+(-?[0-9.e+-]+)", 5, mark)
        res["param_show"] = float(m.group(1)) if m else None
        # MAVProxy prints a fetched value only when it changes what it holds: read = either
        res["param_read"] = res["param_fetch"] if res["param_fetch"] is not None else res["param_show"]
        mark = mp.send(f"param set {param} {param_value!r}")
        time.sleep(1.5)
        mark2 = mp.send(f"param fetch {param}")
        m = mp.find(rf"{param} = (-?[0-9.e+-]+)", 10, mark2)
        res["param_set_then_fetch"] = float(m.group(1)) if m else None
        res["param_set_output"] = mp.since(mark)[-400:]
        if res["param_read"] is not None:
            mp.send(f"param set {param} {res['param_read']!r}")
            time.sleep(0.5)
        mark = mp.send("mode")
        m = mp.find(r"Available modes: *(.*)", 5, mark)
        modes = re.split(r"[,\s]+", m.group(1).strip()) if m else []
        res["modes"] = modes
        res["mode_before"] = _mode_line(mp.since(0))
        if modes or mode:
            target = mode or modes[0]
            mark = mp.send(f"mode {target}")
            time.sleep(2.0)
            res["mode_set"] = target
            res["mode_output"] = mp.since(mark)[-400:]
            res["mode_after"] = _mode_line(mp.since(mark))
        if alt_m is not None:
            mark = mp.send(f"changealt {alt_m!r}")
            mp.find(r"Got COMMAND_ACK: DO_CHANGE_ALTITUDE", 15, mark)
            time.sleep(1.0)                              # its MISSION_ITEM's MISSION_ACK
            res["changealt_output"] = mp.since(mark)[-400:]
        for msgid in REQUESTS.values():
            mp.send(f"long REQUEST_MESSAGE {msgid}")
            time.sleep(1.0)
        time.sleep(4.0)                                  # the last answers, on a loaded machine
        res["texts"] = re.findall(r"(?:AP|APM|PX4): (.*)", mp.since(0))[-40:]
        res["session_s"] = round(time.monotonic() - t0, 3)
    finally:
        mp.close()
        (workdir / "mavproxy.out").write_text(mp.since(0))
    res["tlog"] = tlog_summary(mp.tlog, source_system)
    # the ACKs from the tlog (MAVProxy prints some late, REQUEST_MESSAGE's not at all), in order
    all_acks = res["tlog"].get("acks", [])
    res["mode_acks"] = [r for c, r in all_acks if c == "DO_SET_MODE"]
    if alt_m is not None:
        res["changealt_acks"] = [f"{c}: {r}" for c, r in all_acks if c == "DO_CHANGE_ALTITUDE"]
    acks = [r for c, r in all_acks if c == "REQUEST_MESSAGE"][-len(REQUESTS):]
    for (name, _), ack in zip(REQUESTS.items(), acks + ["no ACK"] * (len(REQUESTS) - len(acks)), strict=True):
        res[f"request_{name}"] = ack
    return res


#: Messages the MAVProxy probe asks for with MAV_CMD_REQUEST_MESSAGE, in this order.
REQUESTS = {"AUTOPILOT_VERSION": 148, "PROTOCOL_VERSION": 300, "HOME_POSITION": 242, "FLIGHT_INFORMATION": 264}


def _mode_line(text: str) -> str | None:
    """The last mode name MAVProxy put in its prompt or announced (``MODE> `` / ``Mode X``)."""
    names = re.findall(r"^([A-Z][A-Za-z0-9_.()]*)> ", text, re.M) + \
        re.findall(r"\bMode ([A-Z][A-Za-z0-9_.()]*)", text)
    return names[-1] if names else None
