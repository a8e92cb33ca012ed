"""Dependencies point one way (issue 14): cores ← shells ← harness ← command line, and
``telemetry`` observes the cores without being imported by them.

Every module's imports are read from its source (``ast``: also the imports inside functions,
and ``__import__`` / ``importlib.import_module`` of a literal name), nothing is imported.
The rules:

* a core module (``sitl/*`` but the harness ``sitl/flight/`` and ``sitl/campaign/``;
  ``autopilot/*``) imports neither ``scripts``, ``telemetry``, the harness, nor a shell
  (``sitl.process``, ``autopilot.process``) other than itself; a ``sitl`` core imports no
  ``autopilot`` module;
* a shell (the I/O wrapper of a core) imports neither ``scripts``, the harness, nor the
  other shell; it may import ``telemetry``'s writers (tlog, journal, run directory), which
  is how a process records what it does;
* ``telemetry`` imports neither ``scripts`` nor the harness (but the campaign's row format,
  ``sitl.campaign.spec``, which its campaign report reads);
* no module outside ``scripts/`` imports ``scripts``;
* a subcommand module of ``scripts/`` imports no other one (``scripts.common`` is shared,
  ``scripts.cli`` dispatches and may import them all).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("sitl", "autopilot", "telemetry", "scripts")
HARNESS = ("sitl.flight", "sitl.campaign")
SHELLS = ("sitl.process", "autopilot.process", "sitl.board_process", "sitl.px4.sim_process")
SHARED_CLI = ("scripts", "scripts.common")     # the package and the shared module
DISPATCH = "scripts.cli"
#: Harness modules telemetry may read: the campaign's file and row format (its report's input).
CONTRACTS = ("sitl.campaign.spec",)

#: Edges that break the rules today (importer, imported): none. An entry here is a debt with
#: a reason beside it, and the test fails once the edge is gone so the list cannot go stale.
KNOWN_UPWARD: set[tuple[str, str]] = set()


def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_module(root: Path, name: str) -> bool:
    p = root.joinpath(*name.split("."))
    return p.with_suffix(".py").is_file() or (p / "__init__.py").is_file()


def imports_of(root: Path, path: Path) -> set[str]:
    """Modules ``path`` imports anywhere in its source, by absolute name; ``from P import m``
    names the submodule ``P.m`` when that is a module."""
    me = module_name(root, path)
    package = me if path.name == "__init__.py" else me.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*up, base] if base else up)
            for a in node.names:
                sub = f"{base}.{a.name}"
                out.add(sub if _is_module(root, sub) else base)
        elif (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)
              and ((isinstance(node.func, ast.Name) and node.func.id == "__import__")
                   or (isinstance(node.func, ast.Attribute) and node.func.attr == "import_module"))):
            out.add(node.args[0].value)
    return {m for m in out if m.split(".")[0] in PACKAGES}


def _within(name: str, prefixes) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def broken_rule(importer: str, imported: str) -> str | None:
    """Which rule the edge importer → imported breaks, or None."""
    top = importer.split(".")[0]
    if top != "scripts" and _within(imported, ("scripts",)):
        return "only the command line imports scripts"
    core = top == "autopilot" or (top == "sitl" and not _within(importer, HARNESS))
    if core:
        if _within(imported, ("telemetry",)) and not _within(importer, SHELLS):
            return "a core imports telemetry"
        if _within(imported, HARNESS):
            return "a core imports the harness"
        if _within(imported, SHELLS) and not _within(importer, (imported,)):
            return "a core imports a shell"
        if top == "sitl" and _within(imported, ("autopilot",)):
            return "a sitl core imports autopilot"
    if top == "telemetry" and _within(imported, HARNESS) and imported not in CONTRACTS:
        return "telemetry imports the harness"
    if (top == "scripts" and importer not in (*SHARED_CLI, DISPATCH) and _within(imported, ("scripts",))
            and imported not in SHARED_CLI and imported != importer):
        return "a subcommand imports another subcommand"
    return None


def violations(root: Path) -> dict[tuple[str, str], str]:
    """Every edge under ``root`` that breaks a rule, with the rule."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            importer = module_name(root, path)
            for imported in imports_of(root, path):
                rule = broken_rule(importer, imported)
                if rule is not None:
                    out[(importer, imported)] = rule
    return out


def test_dependencies_point_one_way():
    found = violations(ROOT)
    new = {e: r for e, r in found.items() if e not in KNOWN_UPWARD}
    assert not new, "imports against the layering:\n" + "\n".join(f"  {a} -> {b}: {r}" for (a, b), r in new.items())
    gone = KNOWN_UPWARD - set(found)
    assert not gone, f"no longer imported, drop them from KNOWN_UPWARD: {sorted(gone)}"


def _tree(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    for pkg in PACKAGES:
        (root / pkg).mkdir(exist_ok=True)
        (root / pkg / "__init__.py").touch()
    return root


@pytest.mark.parametrize(("files", "edge", "rule"), [
    ({"sitl/plant2.py": "def f():\n    from telemetry import history\n", "telemetry/history.py": ""},
     ("sitl.plant2", "telemetry.history"), "a core imports telemetry"),
    ({"autopilot/law.py": "import sitl.process\n", "sitl/process.py": ""},
     ("autopilot.law", "sitl.process"), "a core imports a shell"),
    ({"sitl/hil2.py": "from autopilot import core\n", "autopilot/core.py": ""},
     ("sitl.hil2", "autopilot.core"), "a sitl core imports autopilot"),
    ({"sitl/hil3.py": "from sitl.flight import launcher\n", "sitl/flight/__init__.py": "",
      "sitl/flight/launcher.py": ""}, ("sitl.hil3", "sitl.flight.launcher"), "a core imports the harness"),
    ({"telemetry/x.py": "import importlib\nimportlib.import_module('scripts.fly')\n", "scripts/fly.py": ""},
     ("telemetry.x", "scripts.fly"), "only the command line imports scripts"),
    ({"scripts/fly.py": "from scripts.sim import run_cli\n", "scripts/sim.py": ""},
     ("scripts.fly", "scripts.sim"), "a subcommand imports another subcommand"),
    ({"sitl/flight/x.py": "from . import y\n", "sitl/flight/__init__.py": "", "sitl/flight/y.py": "",
      "scripts/z.py": "from sitl.flight import x\n"}, None, None),
])
def test_the_check_fails_on_an_upward_import(tmp_path, files, edge, rule):
    found = violations(_tree(tmp_path, files))
    if edge is None:        # harness modules importing each other, a subcommand the harness: fine
        assert found == {}
    else:
        assert found == {edge: rule}


def test_the_allowed_directions_pass(tmp_path):
    harness = "from autopilot import core\nimport sitl.process\nfrom telemetry import rundir\n"
    files = {"sitl/flight/__init__.py": "", "sitl/flight/launcher.py": harness,
             "autopilot/core.py": "from sitl import hil\n", "sitl/hil.py": "",
             "telemetry/rundir.py": "from autopilot import core\n", "sitl/process.py": "from sitl import hil\n",
             "scripts/cli.py": "from scripts import fly, common\n",
             "scripts/fly.py": "from scripts.common import emit\n",
             "scripts/common.py": "from sitl.flight import launcher\n"}
    assert violations(_tree(tmp_path, files)) == {}
