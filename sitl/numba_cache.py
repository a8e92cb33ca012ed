"""Point numba's on-disk cache at a directory keyed by the hash of all kernel sources.

numba's cache checks only the timestamp of a function's own file, not of the modules whose
functions it inlined, so editing e.g. the differentiator would leave a stale compiled
controller. Keying the cache directory on every source file of the packages, subpackages
included (the link's kernels are in ``sitl/link/``), avoids that.
A user-set NUMBA_CACHE_DIR is respected. Must run before numba is imported.
"""

from __future__ import annotations

import hashlib
import os
import sys
from collections.abc import Iterable
from pathlib import Path

_PACKAGES = ("sitl", "autopilot")  # the packages that hold compiled kernels (with their subpackages)


ROOT = Path(__file__).resolve().parent.parent   # the repository (or installed tree) root


def source_digest(parts: Iterable[str], root: Path = ROOT, recursive: bool = False) -> str:
    """SHA-1 (40 hex) of the code in ``parts`` (paths under ``root``: a folder's ``*.py``, its
    subfolders' too when ``recursive``, in path order, or one file): each file's path relative
    to ``root`` and its bytes, in order. The one code digest: it keys numba's cache here and
    tags a campaign's results with the flight code that produced them."""
    digest = hashlib.sha1()
    for part in parts:
        p = root / part
        for f in sorted(p.rglob("*.py") if recursive else p.glob("*.py")) if p.is_dir() else [p]:
            digest.update(f.relative_to(root).as_posix().encode())
            digest.update(f.read_bytes())
    return digest.hexdigest()


def configure() -> None:
    """Point numba's cache at the directory of the current kernel sources (module docstring)."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        if "numba" in sys.modules:
            import numba.core.config

            numba.core.config.CACHE_DIR = os.environ["NUMBA_CACHE_DIR"]
        return
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "saucer-sitl"
    path = base / f"numba-{source_digest(_PACKAGES, recursive=True)[:16]}"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # read-only home: numba falls back to its defaults
    os.environ["NUMBA_CACHE_DIR"] = str(path)
    if "numba" in sys.modules:  # imported earlier (e.g. by a pytest plugin): set it live
        import numba.core.config

        numba.core.config.CACHE_DIR = str(path)


def is_cold(path: str | None = None, source_dir: Path = ROOT / "autopilot", pattern: str = "*.nbi") -> bool:
    """True when the kernel cache (``path``, default the configured one) holds no compiled
    kernel of ``source_dir`` (the autopilot's, the most to compile) yet: its first run compiles
    them, a minute or more on 2 cores. numba keeps each source folder's kernels in a subfolder
    named after that folder's absolute path (``numba.core.caching._CacheLocator
    .get_suitable_cache_subpath``), so another checkout's kernels do not count. ``pattern``: which
    index files count (``simulator.*.nbi``: the simulator's own, not the link kernels the
    autopilot process compiled into ``sitl/`` meanwhile)."""
    path = path or os.environ.get("NUMBA_CACHE_DIR")
    if not path:
        return False
    folder = source_dir.resolve()
    sub = Path(path) / f"{folder.name}_{hashlib.sha1(str(folder).encode()).hexdigest()}"
    return not any(sub.glob(pattern))


configure()
