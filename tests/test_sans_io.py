"""The core blocks are sans-I/O: no event loop, sockets, clocks or telemetry.

Two checks per module:

1. Import it in a fresh interpreter and assert that ``asyncio`` and ``rerun`` are absent from
   ``sys.modules``.
2. ``socket`` and ``time`` cannot be checked that way: numpy imports ``time`` and numba
   imports ``socket`` (and ``time``) unavoidably, so they are in ``sys.modules`` whatever the
   core does. Instead the module's own source is parsed and must contain no import of
   asyncio, socket, time or rerun (at any nesting level, including ``from x import`` forms
   and lazy imports inside functions).
"""

from __future__ import annotations

import ast
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

CORE = [
    "sitl.aircraft", "sitl.plant", "sitl.integrators", "sitl.disturbances", "sitl.hil", "sitl.sensors",
    "sitl.scenario", "sitl.simulator", "autopilot.differentiator", "autopilot.eso", "autopilot.backstepping",
    "autopilot.reference", "autopilot.estimator", "autopilot.eso_backstepping", "autopilot.acfb",
    "autopilot.pid", "autopilot.controller", "autopilot.ground_station", "sitl.signing", "sitl.stream",
    "sitl.hil_link", "sitl.board", "sitl.px4.sim_link", "sitl.px4.airframe",
    "autopilot.core", *(f"autopilot.ground_station.{m}" for m in (
        "link", "params", "commands", "targets", "missions", "streams", "statustext", "ftp", "events", "wire")),
]
FORBIDDEN = {"asyncio", "socket", "time", "rerun"}
ABSENT_AFTER_IMPORT = ("asyncio", "rerun")

_PROBE = """
import importlib, json, sys
importlib.import_module(sys.argv[1])
print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in {names!r})))
"""


@pytest.fixture(scope="module")
def imported_in_fresh_process():
    """Start every probe at once (each pays numba's import cost), then collect."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    code = _PROBE.format(names=set(ABSENT_AFTER_IMPORT))
    procs = {mod: subprocess.Popen([sys.executable, "-c", code, mod], cwd=ROOT, env=env,
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for mod in CORE}
    out = {}
    for mod, p in procs.items():
        stdout, stderr = p.communicate(timeout=120)
        out[mod] = (p.returncode, stdout, stderr)
    return out


@pytest.mark.parametrize("mod", CORE)
def test_import_pulls_in_no_event_loop_or_telemetry(mod, imported_in_fresh_process):
    rc, stdout, stderr = imported_in_fresh_process[mod]
    assert rc == 0, stderr
    assert json.loads(stdout.strip().splitlines()[-1]) == []


def _imports(tree: ast.AST) -> set[str]:
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
              and node.func.attr == "import_module" and node.args
              and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            names.add(node.args[0].value.split(".")[0])
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
              and node.func.id == "__import__" and node.args
              and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            names.add(node.args[0].value.split(".")[0])
    return names


@pytest.mark.parametrize("mod", CORE)
def test_source_imports_no_io_modules(mod):
    spec = importlib.util.find_spec(mod)
    assert spec is not None and spec.origin is not None
    path = Path(spec.origin)
    assert ROOT in path.parents  # the repository's module, not an installed copy
    tree = ast.parse(path.read_text(), filename=str(path))
    assert _imports(tree) & FORBIDDEN == set()


def test_import_scanner_detects_forbidden_imports():
    src = ("import os\nimport time as t\nfrom socket import socket\n"
           "def f():\n    import asyncio.events\n    return __import__('rerun')\n")
    assert _imports(ast.parse(src)) & FORBIDDEN == FORBIDDEN
