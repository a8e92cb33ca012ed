"""One PX4 SITL process: where it comes from, which instance it runs as, how it starts and stops.

A flight's PX4 runs from a package or build directory (``--px4 DIR``: ``bin/px4`` and ``etc/``,
as ``make px4_sitl_default`` leaves them in ``build/px4_sitl_default``), in a fresh working
directory inside the run directory (``DIR/px4``: PX4's parameters, dataman, ``log/`` with the
ULog, and ``console.log``), on an instance number no other flight or PX4 on the machine uses.

The bin and etc overlays (:func:`make_bin`, :func:`make_overlay`): PX4 links ``./etc`` to its data directory and runs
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

#: Airframe of ours (``romfs/init.d-posix/airframes/22030_saucer_sitl``): PX4_SYS_AUTOSTART.
SAUCER_AIRFRAME = 22030
#: The PX4 airframe it builds on, whose output functions our simulator's channel map reads.
BASE_AIRFRAME_FILE = "1030_gazebo-classic_plane"
#: Instance numbers chosen automatically (PX4's own examples use 0-9; tests and other helpers
#: use lower numbers by hand).
AUTO_INSTANCES = range(40, 200)
#: Environment variable naming the PX4 directory when ``--px4`` is not given.
PX4_DIR_ENV = "SAUCER_PX4_DIR"
#: The environment variable our px4-rc.mavlink reads the ground station's UDP port from.
GCS_PORT_ENV = "SAUCER_PX4_GCS_PORT"
#: Simulator TCP port and ground-station local port of instance N (PX4 ``px4-rc.simulator``,
#: ``px4-rc.mavlink``).
SIM_TCP_BASE = 4560
GCS_UDP_LOCAL_BASE = 18570
_PR_SET_PDEATHSIG = 1


class Px4Error(RuntimeError):
    """PX4 could not be found, started or stopped (the message says what to fix)."""


def repo_root() -> Path:
    return Path(__file__).resolve().parents[2]


def default_px4_dir() -> Path:
    """``$SAUCER_PX4_DIR``, else ``<repo root>/../shared/px4-sitl-v1.14.0`` (absolute)."""
    env = os.environ.get(PX4_DIR_ENV)
    if env:
        return Path(env).expanduser().resolve()
    return (repo_root().parent / "shared" / "px4-sitl-v1.14.0").resolve()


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


def make_bin(px4_dir: Path, dest: Path) -> Path:
    """A ``bin`` directory of our own at ``dest``: ``px4`` (a symlink to the package's binary),
    ``px4-alias.sh``, and every ``px4-<module>`` client as a symlink to ``px4`` beside it.

    PX4's clients must be symlinks to ``px4`` in the same folder (the binary dispatches on the
    name it was called by); a copy of the package made without symlinks holds 3-byte text files
    ``px4`` instead (as ``../shared/px4-sitl-v1.14.0/bin`` does), which the shell cannot run
    ("px4-param: Permission denied" for every rcS line). Made per run, so any package works and
    stays read-only. Returns ``dest``."""
    src = px4_dir / "bin"
    dest.mkdir(parents=True)
    (dest / "px4").symlink_to(src / "px4")
    (dest / "px4-alias.sh").symlink_to(src / "px4-alias.sh")
    names = {e.name for e in src.iterdir() if e.name.startswith("px4-") and e.name != "px4-alias.sh"}
    alias = (src / "px4-alias.sh").read_text()
    names |= {f"px4-{m}" for m in re.findall(r"^alias ([a-z0-9_]+)=.?px4-", alias, flags=re.M)}
    for name in sorted(names):
        (dest / name).symlink_to("px4")
    return dest


# --- instance numbers -------------------------------------------------------------------------

def _tcp_free(port: int) -> bool:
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
    if not _tcp_free(SIM_TCP_BASE + n):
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
                    subprocess.run([str(self.workdir / "bin" / "px4-shutdown"), "--instance", str(self.instance)],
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


def start(px4_dir: Path, workdir: Path, claim: InstanceClaim, gcs_port: int, *,
          airframe: int = SAUCER_AIRFRAME, speed_factor: float | None = None,
          extra_env: dict | None = None, cpu: int | None = None) -> Px4Process:
    """Start PX4 SITL instance ``claim.number`` in the fresh ``workdir`` (created; must not exist).

    ``px4 -w WORKDIR -d -i N WORKDIR/etc-overlay`` with ``PX4_SYS_AUTOSTART=airframe``,
    ``PX4_SIM_SPEED_FACTOR`` only in real time (rcS then stretches the link-loss timeouts),
    stdout and stderr to ``workdir/console.log``. PX4 connects to its simulator on TCP
    4560+N: start the simulator first. ``cpu``: pin PX4 to that CPU (lockstep pairs).
    """
    workdir = workdir.resolve()
    workdir.mkdir(parents=True)
    overlay = make_overlay(px4_dir, workdir / "etc-overlay")
    bindir = make_bin(px4_dir, workdir / "bin")
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("PX4_", "SAUCER_PX4_")) and k not in ("ROS_DOMAIN_ID",)}
    env.update({"PX4_SYS_AUTOSTART": str(airframe), GCS_PORT_ENV: str(gcs_port),
                "PATH": f"{bindir}{os.pathsep}{env.get('PATH', '')}"})
    if speed_factor is not None:
        env["PX4_SIM_SPEED_FACTOR"] = repr(speed_factor)
    env.update(extra_env or {})
    console = workdir / "console.log"
    cmd = [str(bindir / "px4"), "-w", str(workdir), "-d", "-i", str(claim.number), str(overlay)]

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
    return Px4Process(px4_dir, claim.number, workdir, console, proc, claim, gcs_port, time.monotonic())
