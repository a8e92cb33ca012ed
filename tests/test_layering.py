"""Dependencies point one way (issue 14): cores ← shells ← harness ← command line, and
``telemetry`` observes the cores without being imported by them.

Every module's imports are read from its source (``ast``: also the imports inside functions,
and ``__import__`` / ``importlib.import_module`` of a literal name), nothing is imported.
The rules:

* a core module (``sitl/*`` but the harness ``sitl/flight/``, ``sitl/campaign/``,
  ``sitl/px4/`` (but its link core, :data:`PX4_CORES`); ``autopilot/*``; not a shell)
  imports neither ``scripts``, ``telemetry``, the harness, a shell, what the shells share
  (``sitl.shell``), nor the link's I/O (its endpoints: sockets and serial devices); a
  ``sitl`` module imports no ``autopilot`` module;
* the autopilot imports from ``sitl`` only the link (``sitl.link``), the parameter blocks
  (``sitl.parameters``), the aircraft's nominal model (``sitl.aircraft``) and the scenario's
  schedule (``sitl.scenario``), ``sitl.numba_cache``, which every package runs first, and
  ``sitl.kernel_entry``, how both cores call their compiled kernels past numba's dispatcher;
* a shell (the I/O wrapper of a core: :data:`SHELLS`) imports neither ``scripts``, the
  harness, nor another shell; of ``telemetry`` only the writers (tlog, journal, run
  directory), which is how a process records what it does;
* ``telemetry`` imports neither ``scripts`` nor the harness;
* no module outside ``scripts/`` imports ``scripts``;
* a subcommand module of ``scripts/`` imports no other one (``scripts.common`` is shared,
  ``scripts.cli`` dispatches and may import them all);
* the launcher builds child command lines from values, never by searching argv strings
  (``cmd[cmd.index("udpin:…")] = …``, ``"--rerun" in args``): :func:`argv_searches`.

:func:`layer` says which layer a module is in; tests/test_sans_io.py checks every core it
finds, so a new core module is checked without being listed.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("sitl", "autopilot", "telemetry", "scripts")
HARNESS = ("sitl.flight", "sitl.campaign", "sitl.px4")
#: The processes' I/O wrappers: the simulator, the simulator driving a board, the autopilot,
#: and the stand-in board (a process of its own on a serial line).
SHELLS = ("sitl.process", "autopilot.process", "sitl.board_process", "sitl.boards.px4_standin",
          "sitl.px4.sim_process")
#: The PX4 SITL link's sans-IO cores inside the PX4 harness package (their shell is in SHELLS):
#: the link, the airframe's channel map, and the ground station PX4 needs with its lockstep turns.
PX4_CORES = ("sitl.px4.sim_link", "sitl.px4.airframe", "sitl.px4.gcs", "sitl.px4.gcs_turns")
#: What the simulator shells share (ending a run, the warm-up; the shell's side of a peer that
#: goes away and comes back, sitl.reconnect): shells import it, cores not.
SHELL_SHARED = ("sitl.shell", "sitl.reconnect")
#: The link's I/O: UDP endpoints, serial devices and how a shell waits on them (imported by shells and the harness).
LINK_IO = ("sitl.link.endpoints", "sitl.link.serial_link", "sitl.link.tcp_link", "sitl.link.wait",
           "sitl.link.deadline")
#: What the autopilot may import from sitl (the module docstring).
AUTOPILOT_FROM_SITL = ("sitl.link", "sitl.parameters", "sitl.aircraft", "sitl.scenario", "sitl.numba_cache",
                       "sitl.kernel_entry")
#: The telemetry a shell may import: its writers.
TELEMETRY_WRITERS = ("telemetry.tlog", "telemetry.journal", "telemetry.rundir")
SHARED_CLI = ("scripts", "scripts.common")     # the package and the shared module
DISPATCH = "scripts.cli"

#: Edges that break the rules today (importer, imported), each a debt with its reason; the
#: test fails once the edge is gone, so the list cannot go stale (and the rule turns strict).
KNOWN_UPWARD: dict[tuple[str, str], str] = {}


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


def layer(name: str) -> str:
    """The layer of module ``name``: "cli", "telemetry", "harness", "shell" (a shell, or what
    the shells share), "link-io" (the link's endpoints) or "core"."""
    top = name.split(".")[0]
    if top in ("scripts", "telemetry"):
        return "cli" if top == "scripts" else "telemetry"
    if _within(name, PX4_CORES):
        return "core"
    if _within(name, SHELLS + SHELL_SHARED):
        return "shell"
    if _within(name, HARNESS):
        return "harness"
    if _within(name, LINK_IO):
        return "link-io"
    return "core"


def broken_rule(importer: str, imported: str) -> str | None:
    """Which rule the edge importer → imported breaks, or None."""
    top = importer.split(".")[0]
    if top != "scripts" and _within(imported, ("scripts",)):
        return "only the command line imports scripts"
    kind = layer(importer)
    if top == "sitl" and kind != "harness" and _within(imported, ("autopilot",)):
        return "a sitl module imports autopilot"
    if kind in ("core", "shell", "link-io"):
        if _within(imported, ("telemetry",)) and kind != "shell":
            return "a core imports telemetry"
        if _within(imported, ("telemetry",)) and not _within(imported, TELEMETRY_WRITERS):
            return "a shell imports telemetry other than its writers"
        if layer(imported) == "harness":
            return "a core imports the harness"
        shell = [s for s in SHELLS if _within(imported, (s,))]   # a shell package's modules share it
        if shell and not _within(importer, shell):
            return "a shell imports another shell" if kind == "shell" else "a core imports a shell"
        if _within(imported, SHELL_SHARED) and kind != "shell":
            return "a core imports what the shells share"
        if _within(imported, LINK_IO) and kind == "core":
            return "a core imports the link's I/O"
    if (top == "autopilot" and _within(imported, ("sitl",)) and imported != "sitl"
            and not _within(imported, AUTOPILOT_FROM_SITL)):
        return ("the autopilot imports from sitl only the link, the parameter blocks, the aircraft's "
                "nominal model and the scenario's schedule")
    if top == "telemetry" and layer(imported) == "harness":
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


def modules(root: Path, packages=PACKAGES) -> list[str]:
    """Every module under ``root`` in ``packages`` (packages too), by absolute name."""
    return sorted(module_name(root, path) for pkg in packages for path in (root / pkg).rglob("*.py"))


def core_modules(root: Path = ROOT) -> list[str]:
    """The sans-IO cores: every module of ``sitl`` and ``autopilot`` whose :func:`layer` is "core"."""
    return [m for m in modules(root, ("sitl", "autopilot")) if layer(m) == "core"]


#: A child command line edited by searching its strings: ``X.index("...")`` or ``"--flag" in X``.
_ARGV_NAMES = ("cmd", "args", "argv")


def argv_searches(root: Path, paths=("sitl/flight/launcher.py",)) -> list[tuple[str, int]]:
    """(file, line) of each place in ``paths`` that finds a command-line argument by its text:
    ``NAME.index(...)`` or ``"literal" in NAME`` / ``not in`` on a list named like a command
    line (``*cmd``, ``*args``, ``*argv``). Command lines are built from values instead."""
    out = []
    for rel in paths:
        path = root / rel
        if not path.exists():
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "index"
                    and isinstance(node.func.value, ast.Name) and node.func.value.id.endswith(_ARGV_NAMES)):
                out.append((rel, node.lineno))
            elif (isinstance(node, ast.Compare) and isinstance(node.left, ast.Constant)
                  and isinstance(node.left.value, str) and any(isinstance(o, (ast.In, ast.NotIn)) for o in node.ops)
                  and any(isinstance(c, ast.Name) and c.id.endswith(_ARGV_NAMES) for c in node.comparators)):
                out.append((rel, node.lineno))
    return out


def test_dependencies_point_one_way():
    found = violations(ROOT)
    new = {e: r for e, r in found.items() if e not in KNOWN_UPWARD}
    assert not new, "imports against the layering:\n" + "\n".join(f"  {a} -> {b}: {r}" for (a, b), r in new.items())
    gone = set(KNOWN_UPWARD) - set(found)
    assert not gone, f"no longer imported, drop them from KNOWN_UPWARD (the rule is strict now): {sorted(gone)}"


def test_the_launcher_builds_command_lines_from_values():
    assert argv_searches(ROOT) == []


def test_the_argv_search_check_fails_on_a_small_tree(tmp_path):
    f = tmp_path / "sitl" / "flight" / "launcher.py"
    f.parent.mkdir(parents=True)
    f.write_text('ap_cmd = ["x", "udpin:h"]\nap_cmd[ap_cmd.index("udpin:h")] = "y"\n'
                 'def f(child_args):\n    if "--rerun" in child_args and "--id" not in child_args:\n        pass\n'
                 'ok = "a" in {"a": 1}\n')
    assert argv_searches(tmp_path) == [("sitl/flight/launcher.py", 2), ("sitl/flight/launcher.py", 4),
                                       ("sitl/flight/launcher.py", 4)]


def _tree(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    for pkg in PACKAGES:
        (root / pkg).mkdir(exist_ok=True)
        (root / pkg / "__init__.py").touch()
    return root


AUTOPILOT_RULE = ("the autopilot imports from sitl only the link, the parameter blocks, the aircraft's nominal "
                  "model and the scenario's schedule")


@pytest.mark.parametrize(("files", "edge", "rule"), [
    ({"sitl/plant2.py": "def f():\n    from telemetry import history\n", "telemetry/history.py": ""},
     ("sitl.plant2", "telemetry.history"), "a core imports telemetry"),
    ({"autopilot/law.py": "import sitl.process\n", "sitl/process.py": ""},
     ("autopilot.law", "sitl.process"), "a core imports a shell"),
    ({"autopilot/law.py": "from autopilot.process import shell\n", "autopilot/process/__init__.py": "",
      "autopilot/process/shell.py": ""}, ("autopilot.law", "autopilot.process.shell"), "a core imports a shell"),
    ({"autopilot/process/shell.py": "from autopilot.process import warmup\n", "autopilot/process/__init__.py": "",
      "autopilot/process/warmup.py": "import telemetry.rundir\n", "telemetry/rundir.py": ""}, None, None),
    ({"sitl/hil2.py": "from autopilot import core\n", "autopilot/core.py": ""},
     ("sitl.hil2", "autopilot.core"), "a sitl module imports autopilot"),
    ({"autopilot/warm.py": "from sitl.simulator import SimulatorCore\n", "sitl/simulator.py": ""},
     ("autopilot.warm", "sitl.simulator"), AUTOPILOT_RULE),
    ({"autopilot/process.py": "from sitl.shell import warm_up_exchange\n", "sitl/shell.py": ""},
     ("autopilot.process", "sitl.shell"), AUTOPILOT_RULE),
    ({"autopilot/ins.py": "from sitl import sensors\n", "sitl/sensors.py": ""},
     ("autopilot.ins", "sitl.sensors"), AUTOPILOT_RULE),
    ({"sitl/process.py": "from telemetry import report\n", "telemetry/report.py": ""},
     ("sitl.process", "telemetry.report"), "a shell imports telemetry other than its writers"),
    ({"telemetry/campaign_report.py": "from sitl.campaign.spec import format_value\n",
      "sitl/campaign/__init__.py": "", "sitl/campaign/spec.py": ""},
     ("telemetry.campaign_report", "sitl.campaign.spec"), "telemetry imports the harness"),
    ({"sitl/board.py": "from sitl.link import endpoints\n", "sitl/link/__init__.py": "",
      "sitl/link/endpoints.py": ""}, ("sitl.board", "sitl.link.endpoints"), "a core imports the link's I/O"),
    ({"sitl/simulator.py": "from sitl.shell import settle\n", "sitl/shell.py": ""},
     ("sitl.simulator", "sitl.shell"), "a core imports what the shells share"),
    ({"sitl/process.py": "from autopilot import process\n", "autopilot/process.py": ""},
     ("sitl.process", "autopilot.process"), "a sitl module imports autopilot"),
    ({"sitl/board_process.py": "import sitl.process\n", "sitl/process.py": ""},
     ("sitl.board_process", "sitl.process"), "a shell imports another shell"),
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
    if edge is None:        # harness or shell modules importing each other, a subcommand the harness: fine
        assert found == {}
    else:
        assert found == {edge: rule}


def test_the_allowed_directions_pass(tmp_path):
    harness = "from autopilot import core\nimport sitl.process\nfrom telemetry import rundir, report\n"
    files = {"sitl/flight/__init__.py": "", "sitl/flight/launcher.py": harness,
             "autopilot/core.py": "from sitl.link import hil\nfrom sitl import aircraft, parameters, scenario\n",
             "sitl/link/__init__.py": "", "sitl/link/hil.py": "", "sitl/link/endpoints.py": "",
             "sitl/aircraft.py": "", "sitl/parameters.py": "", "sitl/scenario.py": "", "sitl/shell.py": "",
             "autopilot/process.py": "from sitl.link import endpoints\nfrom telemetry import tlog, journal\n",
             "telemetry/tlog.py": "", "telemetry/journal.py": "", "telemetry/report.py": "",
             "telemetry/rundir.py": "from autopilot import core\n",
             "sitl/process.py": "from sitl.link import hil, endpoints\nfrom sitl import shell\n",
             "scripts/cli.py": "from scripts import fly, common\n",
             "scripts/fly.py": "from scripts.common import emit\n",
             "scripts/common.py": "from sitl.flight import launcher\n"}
    assert violations(_tree(tmp_path, files)) == {}
