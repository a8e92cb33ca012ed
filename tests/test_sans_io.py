"""The core blocks are sans-I/O: no event loop, sockets, clocks or telemetry.

Two checks per module:

1. Import it in a fresh interpreter and assert that ``asyncio`` and ``rerun`` are absent from
   ``sys.modules`` (one shared interpreter answers for the modules it finds clean, which a fresh
   one would too: :func:`probe_imports`).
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

# One interpreter importing the modules in turn, a line after each: while none of ``names`` is
# loaded, a module whose import loads none is as clean as in a fresh interpreter (its whole
# closure is in ``sys.modules``, and what was there before holds none of them either). It stops
# at the first module that loads one or fails; that one and the rest get fresh interpreters.
_SEQUENTIAL_PROBE = """
import importlib, json, sys, traceback
for mod in sys.argv[1:]:
    try:
        importlib.import_module(mod)
    except BaseException:
        print(json.dumps({{"mod": mod, "error": traceback.format_exc()}}), flush=True)
        break
    found = sorted(m for m in sys.modules if m.split('.')[0] in {names!r})
    print(json.dumps({{"mod": mod, "found": found}}), flush=True)
    if found:
        break
"""


def _communicate(p: subprocess.Popen) -> tuple[int, str, str]:
    try:
        stdout, stderr = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    return p.returncode, stdout, stderr


def probe_imports(mods: list[str], root: Path, names: tuple[str, ...]) -> dict[str, tuple[int, str, str]]:
    """``{mod: (exit code, stdout, stderr)}`` of a fresh interpreter importing ``mod`` from ``root``,
    stdout's last line the JSON list of ``names`` then in ``sys.modules``.

    The modules found clean by one shared interpreter (:data:`_SEQUENTIAL_PROBE`, one numba
    import instead of one per module: 42 s of CI's setup) get the answer a fresh one gives,
    ``[]``; from the first that is not, each is probed alone, :data:`PROBES_AT_ONCE` at a time."""
    env = {**os.environ, "PYTHONPATH": str(root)}
    fmt = {"names": set(names)}
    rc, stdout, _ = _communicate(subprocess.Popen(
        [sys.executable, "-c", _SEQUENTIAL_PROBE.format(**fmt), *mods], cwd=root, env=env,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    clean = []
    for line in stdout.splitlines():
        if not line.startswith('{"mod": '):
            continue                       # a module's own output
        rec = json.loads(line)
        if rec.get("found") != []:
            break
        clean.append(rec["mod"])
    out = {mod: (0, json.dumps([]) + "\n", "") for mod in clean}
    rest = mods[len(clean):]
    code = _PROBE.format(**fmt)
    for i in range(0, len(rest), PROBES_AT_ONCE):
        procs = {mod: subprocess.Popen([sys.executable, "-c", code, mod], cwd=root, env=env,
                                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                 for mod in rest[i:i + PROBES_AT_ONCE]}
        for mod, p in procs.items():
            out[mod] = _communicate(p)
    return out


@pytest.fixture(scope="module")
def imported_in_fresh_process():
    """Every core module's import, as a fresh interpreter sees it (:func:`probe_imports`)."""
    return probe_imports(list(CORE), ROOT, ABSENT_AFTER_IMPORT)


@pytest.mark.parametrize("mod", CORE)
def test_import_pulls_in_no_event_loop_or_telemetry(mod, imported_in_fresh_process):
    rc, stdout, stderr = imported_in_fresh_process[mod]
    assert rc == 0, stderr
    assert json.loads(stdout.strip().splitlines()[-1]) == []


def test_the_shared_probe_finds_each_module_that_pulls_in_an_event_loop(tmp_path):
    """A module that imports asyncio is found, and so is one after it that does too (probed
    alone: the shared interpreter already holds asyncio); the clean ones pass, one that fails to
    import fails."""
    pid = "import os\nopen(__file__ + '.pid', 'a').write(f'{os.getpid()}\\n')\n"
    files = {"pkg/__init__.py": "", "pkg/a.py": pid, "pkg/b.py": "def f():\n    pass\nimport asyncio\n",
             "pkg/c.py": "import pkg.a\n" + pid, "pkg/d.py": "from pkg import b\n", "pkg/e.py": "import pkg.c\n" + pid,
             "pkg/f.py": "raise ImportError('no')\n", "pkg/g.py": "import asyncio.events\n"}
    for rel, text in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    mods = ["pkg", "pkg.a", "pkg.b", "pkg.c", "pkg.d", "pkg.e", "pkg.f", "pkg.g"]
    got = probe_imports(mods, tmp_path, ABSENT_AFTER_IMPORT)
    assert set(got) == set(mods)
    ok = {m for m, (rc, out, _) in got.items() if rc == 0 and json.loads(out.strip().splitlines()[-1]) == []}
    assert ok == {"pkg", "pkg.a", "pkg.c", "pkg.e"}
    assert got["pkg.f"][0] != 0 and "ImportError" in got["pkg.f"][2]
    assert "asyncio" in json.loads(got["pkg.d"][1].strip().splitlines()[-1])
    # all clean: one interpreter answered for every module (each wrote its pid once, the same)
    for m in "ace":
        (tmp_path / "pkg" / f"{m}.py.pid").unlink()
    got = probe_imports(["pkg.a", "pkg.c", "pkg.e"], tmp_path, ABSENT_AFTER_IMPORT)
    assert {m for m, (rc, out, _) in got.items() if rc == 0 and out == "[]\n"} == {"pkg.a", "pkg.c", "pkg.e"}
    pids = {m: (tmp_path / "pkg" / f"{m}.py.pid").read_text().split() for m in "ace"}
    assert len(set(sum(pids.values(), []))) == 1 and all(len(p) == 1 for p in pids.values()), pids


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
