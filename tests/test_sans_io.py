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
from test_layering import core_modules, layer

ROOT = Path(__file__).resolve().parents[1]

#: Every core module, found by walking the packages with the layering test's rules
#: (tests/test_layering.py: :func:`layer`): not a shell, the harness, the link's endpoints,
#: telemetry or the command line. A new core module is checked without being listed here.
CORE = core_modules(ROOT)
#: Cores a hand-kept list once left out (issue 23): the walk must find them.
ONCE_OMITTED = ("autopilot.ins", "autopilot.predictor", "autopilot.link_monitor", "autopilot.gcs_filter",
                "autopilot.command_filter", "sitl.link.framing", "sitl.parameters", "sitl.link.ratelimit",
                "sitl.history")
#: Fresh interpreters probed at once (each pays numba's import; all at once would not fit a
#: small machine's memory).
PROBES_AT_ONCE = 8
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
    out = {}
    for i in range(0, len(CORE), PROBES_AT_ONCE):
        procs = {mod: subprocess.Popen([sys.executable, "-c", code, mod], cwd=ROOT, env=env,
                                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                 for mod in CORE[i:i + PROBES_AT_ONCE]}
        for mod, p in procs.items():
            try:
                stdout, stderr = p.communicate(timeout=300)
            finally:
                if p.poll() is None:
                    p.kill()
                    p.wait()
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


def test_the_walk_finds_every_core():
    assert set(ONCE_OMITTED) <= set(CORE)
    assert len(CORE) > 50          # the walk found the packages (not an empty or partial tree)
    for mod in ("sitl.process", "autopilot.process", "sitl.shell", "sitl.link.endpoints", "sitl.flight.launcher",
                "sitl.campaign.runner", "sitl.px4"):
        assert mod not in CORE, mod


def test_a_new_core_module_is_checked_without_being_listed(tmp_path):
    """The list is derived: a core module added to a tree is in it, and its I/O import is found."""
    for rel, text in {"sitl/__init__.py": "", "sitl/link/__init__.py": "", "sitl/process.py": "import asyncio\n",
                      "sitl/link/endpoints.py": "import socket\n", "sitl/link/newcodec.py": "import socket\n",
                      "autopilot/__init__.py": "", "autopilot/newlaw.py": "def f():\n    import time\n",
                      "sitl/flight/__init__.py": "", "sitl/flight/x.py": "import time\n"}.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    cores = core_modules(tmp_path)
    assert cores == ["autopilot", "autopilot.newlaw", "sitl", "sitl.link", "sitl.link.newcodec"]
    bad = {m for m in cores
           if _imports(ast.parse(tmp_path.joinpath(*m.split(".")).with_suffix(".py").read_text()
                                 if tmp_path.joinpath(*m.split(".")).with_suffix(".py").exists()
                                 else tmp_path.joinpath(*m.split("."), "__init__.py").read_text())) & FORBIDDEN}
    assert bad == {"autopilot.newlaw", "sitl.link.newcodec"}
    assert layer("sitl.link.endpoints") == "link-io" and layer("sitl.process") == "shell"
