"""Where the PX4 SITL package is, and which ports a PX4 instance uses (one place).

The package (``bin/px4``, ``etc/``): ``--px4-dir``, else ``$SAUCER_PX4_DIR``, else
``<repository root>/../shared/px4-sitl-v1.14.0`` (the CI layout: ``../shared`` beside the clone).

Ports of PX4 instance N (``px4 -i N``; ``etc/init.d-posix/px4-rc.simulator`` and
``px4-rc.mavlink`` of v1.14): its simulator link connects to TCP 4560 + N; its GCS MAVLink
instance listens on UDP 18570 + N (and sends to 14550 whatever N is); the offboard/API one
listens on 14580 + N (remote 14540 + N, 14549 from N = 10 on).
"""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_PX4_DIR = REPO_ROOT.parent / "shared" / "px4-sitl-v1.14.0"
SIM_TCP_BASE = 4560
GCS_UDP_BASE = 18570
API_UDP_BASE = 14580


def px4_dir(explicit: str | os.PathLike | None = None) -> Path:
    """The PX4 package directory (not checked for existence: the caller says what is missing)."""
    if explicit:
        return Path(explicit).resolve()
    env = os.environ.get("SAUCER_PX4_DIR")
    return Path(env).resolve() if env else DEFAULT_PX4_DIR


def bin_dir(pkg: Path, where: Path) -> Path:
    """A ``bin`` directory PX4 can run from: the package's own when its ``px4-*`` command
    clients are symlinks to ``px4`` (as ``make px4_sitl_default`` leaves them), else one made
    in ``where`` (``px4`` a symlink to the package's binary, each ``px4-<module>`` of
    ``px4-alias.sh`` a symlink to it, ``px4-alias.sh`` copied): a copy that lost the symlinks
    (plain files holding the text "px4") cannot start, since ``rcS`` runs ``px4-param`` & co.
    as programs (the package README's repair)."""
    import re
    import shutil

    src = Path(pkg) / "bin"
    alias = (src / "px4-alias.sh").read_text()
    modules = re.findall(r"^alias ([a-z0-9_]+)=.px4-", alias, re.M)
    if all((src / f"px4-{m}").is_symlink() for m in modules[:3]):
        return src
    out = Path(where) / "px4-bin"
    out.mkdir(parents=True, exist_ok=True)
    if not (out / "px4").exists():
        (out / "px4").symlink_to((src / "px4").resolve())
    shutil.copyfile(src / "px4-alias.sh", out / "px4-alias.sh")
    for m in modules:
        link = out / f"px4-{m}"
        if not link.is_symlink():
            link.symlink_to("px4")
    return out


def sim_port(instance: int) -> int:
    """TCP port PX4 instance ``instance`` connects its simulator link to."""
    return SIM_TCP_BASE + instance


def gcs_port(instance: int) -> int:
    """UDP port PX4 instance ``instance``'s GCS MAVLink instance listens on."""
    return GCS_UDP_BASE + instance


__all__ = ["px4_dir", "bin_dir", "sim_port", "gcs_port", "DEFAULT_PX4_DIR", "REPO_ROOT"]
