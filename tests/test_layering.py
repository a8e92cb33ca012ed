"""Dependencies point one way: cores ← shells ← command line; telemetry observes the cores.

The layering of sitl/__init__.py and autopilot/__init__.py, checked on the sources (every
import, a function's lazy ones included): the sans-IO cores import no shell, no telemetry
and no command line; sitl, the base layer, imports nothing of autopilot; telemetry imports
no shell and no command line; no shell imports the other.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: The I/O side of each package: asyncio shells, sockets and serial devices, and the
#: harnesses that read run directories. Every other module of sitl/ and autopilot/ is a core.
SHELLS = {"sitl.process", "sitl.shell", "sitl.endpoints", "sitl.serial_link", "autopilot.process",
          "autopilot.replay"}
#: What a core must never import (a name or anything below it).
NOT_IN_CORES = ("sitl.process", "sitl.shell", "sitl.endpoints", "sitl.serial_link", "autopilot.process",
                "autopilot.replay", "telemetry", "scripts")


def modules(package: str) -> dict[str, Path]:
    """Dotted name -> source file of every module of ``package`` (subpackages included)."""
    out = {}
    for f in sorted((ROOT / package).rglob("*.py")):
        parts = f.relative_to(ROOT).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return out


def imported(source: str, module: str) -> set[str]:
    """Every module ``source`` (of ``module``) imports, as dotted names: top-level and lazy
    imports, ``from a import b`` as both ``a`` and ``a.b``, relative imports resolved."""
    names: set[str] = set()
    package = module.rsplit(".", 1)[0] if "." in module else module
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*up, base] if base else up)
            names.add(base)
            names.update(f"{base}.{a.name}" for a in node.names)
    return names


def below(name: str, prefixes) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def offending(package: str, keep, forbidden) -> dict[str, list[str]]:
    out = {}
    for mod, path in modules(package).items():
        if keep(mod):
            bad = sorted(n for n in imported(path.read_text(), mod) if below(n, forbidden))
            if bad:
                out[mod] = bad
    return out


@pytest.mark.parametrize("package", ["sitl", "autopilot"])
def test_the_cores_import_no_shell_no_telemetry_and_no_command_line(package):
    assert offending(package, lambda m: m not in SHELLS, NOT_IN_CORES) == {}


def test_sitl_the_base_layer_imports_nothing_of_autopilot():
    assert offending("sitl", lambda m: True, ("autopilot",)) == {}


def test_telemetry_observes_and_imports_no_shell_and_no_command_line():
    assert offending("telemetry", lambda m: True, tuple(SHELLS) + ("scripts",)) == {}


def test_neither_shell_imports_the_other():
    assert offending("sitl", lambda m: m == "sitl.process", ("autopilot.process",)) == {}
    assert offending("autopilot", lambda m: m == "autopilot.process", ("sitl.process",)) == {}


def test_the_scanner_sees_lazy_relative_and_from_imports():
    src = ("import os\nfrom telemetry import rundir\n"
           "def f():\n    from sitl.process import warm_up\n    from . import core\n")
    names = imported(src, "autopilot.x")
    assert {"telemetry", "telemetry.rundir", "sitl.process", "sitl.process.warm_up", "autopilot",
            "autopilot.core"} <= names
    assert below("sitl.process.warm_up", NOT_IN_CORES) and not below("sitl.processes", NOT_IN_CORES)
