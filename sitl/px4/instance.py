"""One PX4 SITL process: where it comes from, which instance it runs as, how it starts and stops.

A flight's PX4 runs from a package or build directory (``--px4 DIR``: ``bin/px4`` and ``etc/``,
as ``make px4_sitl_default`` leaves them in ``build/px4_sitl_default``), in a fresh working
directory inside the run directory (``DIR/px4``: PX4's parameters, dataman, ``log/`` with the
ULog, and ``console.log``), on an instance number no other flight or PX4 on the machine uses.

The bin directory (:func:`sitl.px4.paths.bin_dir`: the package's own, or one of symlinks when a
copy lost them) and the etc overlay (:func:`make_overlay`, made by :func:`prepare` in
``WORKDIR/romfs/etc``, where the simulator's ``--px4-dir WORKDIR/romfs`` reads the same airframe
for its channel map): PX4 links ``./etc`` to its data directory and runs
``etc/init.d-posix/rcS`` (PX4 ``platforms/posix/src/px4/common/main.cpp``). Ours is a directory
of symlinks to the package's ``etc`` entries with two files of our own (``sitl/px4/romfs``):
``init.d-posix/px4-rc.mavlink`` (one ground-station link to the run's own UDP port instead of
PX4's fixed 14550/14540+N) and the airframe ``init.d-posix/airframes/22030_saucer_sitl`` (PX4's
1030 plane plus our parameters). The package itself is never written.

Instance numbers (:func:`claim_instance`): PX4's instance N uses ``/tmp/px4-sock-N`` (client
socket), ``/tmp/px4_lock-N`` (server lock), TCP 4560+N to its simulator and, with our
px4-rc.mavlink, UDP 18570+N. An instance is free when none of those is in use; it is held for
the flight by an ``flock`` on ``/tmp/saucer-px4-N.lock`` so two launchers choosing at once never
pick the same one.

Stopping (:meth:`Px4Process.stop`): ``px4-shutdown --instance N`` first (PX4's own clean exit,
which also works while rcS is blocked waiting for the simulator; SIGTERM does not end that), then
SIGTERM, then SIGKILL to PX4's process group; afterwards the socket and lock files of the
instance are removed if PX4 left them (it does when killed).
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import os
import re
import signal
import socket
import subprocess
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from sitl.px4 import paths

#: Airframe of ours (``romfs/init.d-posix/airframes/22030_saucer_sitl``): PX4_SYS_AUTOSTART.
SAUCER_AIRFRAME = 22030
#: The PX4 airframe it builds on, whose output functions our simulator's channel map reads.
BASE_AIRFRAME_FILE = "1030_gazebo-classic_plane"
#: Instance numbers chosen automatically (PX4's own examples use 0-9; tests and other helpers
#: use lower numbers by hand).
AUTO_INSTANCES = range(40, 200)
#: Environment variable naming the PX4 directory when ``--px4`` is not given (read by
#: :func:`sitl.px4.paths.px4_dir`).
PX4_DIR_ENV = "SAUCER_PX4_DIR"
#: The environment variable our px4-rc.mavlink reads the ground station's UDP port from.
GCS_PORT_ENV = "SAUCER_PX4_GCS_PORT"
#: Simulator TCP port and ground-station local port of instance N (PX4 ``px4-rc.simulator``,
#: ``px4-rc.mavlink``): :mod:`sitl.px4.paths`, the one place.
SIM_TCP_BASE = paths.SIM_TCP_BASE
GCS_UDP_LOCAL_BASE = paths.GCS_UDP_BASE
_PR_SET_PDEATHSIG = 1


class Px4Error(RuntimeError):
    """PX4 could not be found, started or stopped (the message says what to fix)."""


def default_px4_dir() -> Path:
    """``$SAUCER_PX4_DIR``, else ``<repo root>/../shared/px4-sitl-v1.14.0`` (absolute;
    :func:`sitl.px4.paths.px4_dir`)."""
    return paths.px4_dir(None).resolve()


def resolve_px4_dir(px4_dir: str | os.PathLike | None) -> Path:
    """The PX4 directory to run (absolute), checked: ``bin/px4`` executable and ``etc/`` with
    ``init.d-posix/rcS`` and the base airframe. Raises :class:`Px4Error` naming what is missing."""
    d = default_px4_dir() if px4_dir is None else Path(px4_dir).expanduser().resolve()
    px4 = d / "bin" / "px4"
    rcs = d / "etc" / "init.d-posix" / "rcS"
    base = d / "etc" / "init.d-posix" / "airframes" / BASE_AIRFRAME_FILE
    for path, what in ((px4, "the px4 binary"), (rcs, "etc/init.d-posix/rcS"),
                       (base, f"airframe {BASE_AIRFRAME_FILE}")):
        if not path.exists():
            raise Px4Error(f"PX4 directory {d}: {what} not found at {path} (point --px4 or ${PX4_DIR_ENV} at a "
                           f"PX4 SITL package or a build/px4_sitl_default directory)")
    if not os.access(px4, os.X_OK):
        raise Px4Error(f"{px4} is not executable")
    return d


def romfs_file(rel: str) -> str:
    """Text of one of our ROMFS files (``sitl/px4/romfs/<rel>``)."""
    return resources.files("sitl.px4").joinpath("romfs", rel).read_text()


def make_overlay(px4_dir: Path, dest: Path) -> Path:
    """Build the etc overlay at ``dest`` (module docstring): symlinks to ``px4_dir/etc``'s
    entries, our px4-rc.mavlink and airframe as real files. Returns ``dest``."""
    etc = px4_dir / "etc"
    dest.mkdir(parents=True)
    ours = {"init.d-posix/px4-rc.mavlink", f"init.d-posix/airframes/{SAUCER_AIRFRAME}_saucer_sitl"}
    real_dirs = {"init.d-posix", "init.d-posix/airframes"}

    def fill(src: Path, dst: Path, rel: str) -> None:
        for entry in sorted(src.iterdir()):
            r = f"{rel}/{entry.name}" if rel else entry.name
            if r in ours:
                continue
            if r in real_dirs:
                (dst / entry.name).mkdir()
                fill(entry, dst / entry.name, r)
            else:
                (dst / entry.name).symlink_to(entry)
    fill(etc, dest, "")
    for r in sorted(ours):
        (dest / r).write_text(romfs_file(r))
    return dest


# --- instance numbers -------------------------------------------------------------------------

def tcp_free(port: int) -> bool:
    """No TCP listener is on 127.0.0.1:``port`` (a bind with SO_REUSEADDR fails only then)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        # SO_REUSEADDR: a port in TIME-WAIT after the last flight is free (the simulator's server
        # socket sets it too); a listener still refuses the bind
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _udp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("0.0.0.0", port))    # PX4's mavlink binds INADDR_ANY
        except OSError:
            return False
    return True


def instance_paths(n: int) -> tuple[Path, Path]:
    """PX4's own files of instance ``n``: (client socket, server lock)."""
    return Path(f"/tmp/px4-sock-{n}"), Path(f"/tmp/px4_lock-{n}")


def instance_in_use(n: int) -> str | None:
    """Why instance ``n`` is not free (None when it is): its files exist or its ports are bound."""
    for p in instance_paths(n):
        if p.exists():
            return f"{p} exists"
    if not tcp_free(SIM_TCP_BASE + n):
        return f"TCP {SIM_TCP_BASE + n} in use"
    if not _udp_free(GCS_UDP_LOCAL_BASE + n):
        return f"UDP {GCS_UDP_LOCAL_BASE + n} in use"
    return None


@dataclass
class InstanceClaim:
    """Instance ``number`` held by this process (an flock on ``path``) until :meth:`release`."""

    number: int
    path: Path
    fd: int

    def release(self) -> None:
        if self.fd < 0:
            return
        with contextlib.suppress(OSError):
            self.path.unlink()        # unlinked while locked: a waiter re-checks the inode
        os.close(self.fd)
        self.fd = -1


def _try_claim(n: int) -> InstanceClaim | None:
    path = Path(f"/tmp/saucer-px4-{n}.lock")
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        os.close(fd)
        if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
            return None
        raise
    try:   # the file we locked must still be the one at the path (not unlinked by a releaser)
        if os.fstat(fd).st_ino != os.stat(path).st_ino:
            os.close(fd)
            return None
    except FileNotFoundError:
        os.close(fd)
        return None
    os.write(fd, f"{os.getpid()}\n".encode())
    return InstanceClaim(n, path, fd)


def claim_instance(instance: int | None = None) -> InstanceClaim:
    """Hold a free PX4 instance: ``instance`` if given (refused when in use), else the first free
    one of :data:`AUTO_INSTANCES`. Raises :class:`Px4Error`."""
    candidates = [instance] if instance is not None else list(AUTO_INSTANCES)
    reasons = []
    for n in candidates:
        claim = _try_claim(n)
        if claim is None:
            reasons.append(f"{n}: held by another saucer-sitl flight")
            continue
        why = instance_in_use(n)
        if why is None:
            return claim
        claim.release()
        reasons.append(f"{n}: {why}")
    raise Px4Error("no free PX4 instance (" + ("; ".join(reasons[-3:])) + ")")


# --- the process --------------------------------------------------------------------------------

def _child_setup() -> None:
    """In PX4 before exec: its own process group, SIGTERM when the launcher dies (Linux)."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


@dataclass
class Px4Process:
    """A running PX4 SITL (see :func:`start`)."""

    px4_dir: Path
    instance: int
    workdir: Path
    console_path: Path
    proc: subprocess.Popen
    claim: InstanceClaim
    gcs_port: int
    started_at: float
    bindir: Path

    @property
    def sim_port(self) -> int:
        """TCP port PX4 connects to (its simulator must listen there first)."""
        return SIM_TCP_BASE + self.instance

    @property
    def gcs_local_port(self) -> int:
        """PX4's ground-station UDP port (we send there)."""
        return GCS_UDP_LOCAL_BASE + self.instance

    def ulogs(self) -> list[Path]:
        """The ULog files PX4 wrote (``workdir/log/<date>/*.ulg``), oldest first."""
        return sorted((self.workdir / "log").glob("**/*.ulg"))

    def console(self) -> str:
        try:
            return self.console_path.read_text(errors="replace")
        except OSError:
            return ""

    def stop(self, timeout_s: float = 10.0) -> str:
        """Stop PX4 (module docstring); returns how: ``shutdown``, ``SIGTERM`` or ``SIGKILL``
        (``exited`` when it had already ended). Removes the instance's files and releases it."""
        how = "exited"
        try:
            if self.proc.poll() is None:
                how = "shutdown"
                with contextlib.suppress(subprocess.TimeoutExpired, OSError):
                    subprocess.run([str(self.bindir / "px4-shutdown"), "--instance", str(self.instance)],
                                   cwd=self.workdir, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                   timeout=min(timeout_s, 5.0))
                for sig, wait in ((None, timeout_s), (signal.SIGTERM, 2.0), (signal.SIGKILL, 5.0)):
                    if sig is not None:
                        how = sig.name
                        with contextlib.suppress(ProcessLookupError, PermissionError):
                            os.killpg(self.proc.pid, sig)
                    try:
                        self.proc.wait(timeout=wait)
                        break
                    except subprocess.TimeoutExpired:
                        continue
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.proc.pid, signal.SIGKILL)   # nothing PX4 started may outlive it
            if self.proc.poll() is None:
                self.proc.wait(timeout=5)
        finally:
            for p in instance_paths(self.instance):
                with contextlib.suppress(OSError):
                    p.unlink()
            self.claim.release()
        return how


@dataclass(frozen=True)
class Workdir:
    """A prepared PX4 working directory (:func:`prepare`)."""

    path: Path
    romfs: Path        # holds ``etc`` (the overlay): the simulator's ``--px4-dir``
    bindir: Path       # where ``px4`` and its clients run from

    @property
    def etc(self) -> Path:
        return self.romfs / "etc"


_PARAM_NAME = re.compile(r"^[A-Z][A-Z0-9_]{0,15}$")


def parse_params(items: list[str]) -> dict[str, float]:
    """``NAME=VALUE`` items (``fly --px4-param``) → {NAME: value}; :class:`Px4Error` naming a bad one."""
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            out[name.strip()] = float(value) if sep and _PARAM_NAME.match(name.strip()) else float("x")
        except ValueError:
            raise Px4Error(f"--px4-param {item!r}: expected NAME=NUMBER with a PX4 parameter name") from None
    return out


def params_script(params: dict[str, float]) -> str:
    """``px4-rc.params`` setting ``params`` (rcS sources it right after the airframe, before any
    module starts: PX4's own hook for "user defined params for instances")."""
    lines = ["#!/bin/sh", "# written by saucer-sitl (fly --px4-param): after the airframe's defaults"]
    for name, value in params.items():
        if not _PARAM_NAME.match(name):
            raise Px4Error(f"--px4-param {name!r}: not a PX4 parameter name")
        lines.append(f"param set {name} {float(value)!r}")
    return "\n".join(lines) + "\n"


def prepare(px4_dir: Path, workdir: Path, params: dict[str, float] | None = None) -> Workdir:
    """Make the fresh working directory ``workdir`` (must not exist): the etc overlay in
    ``workdir/romfs/etc`` and, when the package's clients are not symlinks, a bin directory
    (:func:`sitl.px4.paths.bin_dir`). ``params``: parameters set after the airframe's
    (:func:`params_script`, in the overlay's ``init.d-posix/px4-rc.params``)."""
    workdir = Path(workdir).resolve()
    workdir.mkdir(parents=True)
    romfs = workdir / "romfs"
    make_overlay(px4_dir, romfs / "etc")
    if params:
        rc = romfs / "etc" / "init.d-posix" / "px4-rc.params"
        rc.unlink()
        rc.write_text(params_script(params))
    return Workdir(workdir, romfs, paths.bin_dir(px4_dir, workdir).resolve())


def start(px4_dir: Path, wd: Workdir, claim: InstanceClaim, gcs_port: int, *,
          airframe: int = SAUCER_AIRFRAME, speed_factor: float | None = None,
          extra_env: dict | None = None, cpu: int | None = None) -> Px4Process:
    """Start PX4 SITL instance ``claim.number`` in the prepared working directory ``wd``.

    ``px4 -w WORKDIR -d -i N WORKDIR/romfs/etc`` with ``PX4_SYS_AUTOSTART=airframe``,
    ``PX4_SIM_SPEED_FACTOR`` only in real time (rcS then stretches the link-loss timeouts),
    stdout and stderr to ``WORKDIR/console.log``. PX4 connects to its simulator on TCP
    4560+N: start the simulator first. ``cpu``: pin PX4 to that CPU.
    """
    workdir, bindir = wd.path, wd.bindir
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("PX4_", "SAUCER_PX4_")) and k not in ("ROS_DOMAIN_ID",)}
    env.update({"PX4_SYS_AUTOSTART": str(airframe), GCS_PORT_ENV: str(gcs_port),
                "PATH": f"{bindir}{os.pathsep}{env.get('PATH', '')}"})
    if speed_factor is not None:
        env["PX4_SIM_SPEED_FACTOR"] = repr(speed_factor)
    env.update(extra_env or {})
    console = workdir / "console.log"
    cmd = [str(bindir / "px4"), "-w", str(workdir), "-d", "-i", str(claim.number), str(wd.etc)]

    def pre() -> None:
        _child_setup()
        if cpu is not None:
            os.sched_setaffinity(0, {cpu})
    with open(console, "wb") as out:
        proc = subprocess.Popen(cmd, cwd=workdir, env=env, stdin=subprocess.DEVNULL, stdout=out,
                                stderr=subprocess.STDOUT, process_group=0, preexec_fn=pre)
    (workdir / "command.txt").write_text(
        " ".join(f"{k}={env[k]}" for k in ("PX4_SYS_AUTOSTART", GCS_PORT_ENV, "PX4_SIM_SPEED_FACTOR") if k in env)
        + " " + " ".join(cmd) + "\n")
    return Px4Process(px4_dir, claim.number, workdir, console, proc, claim, gcs_port, time.monotonic(), bindir)
