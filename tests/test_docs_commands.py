"""The documentation cannot rot: every ``saucer-sitl …`` command shown in README.md and
docs/*.md is checked, the runnable ones are run, and every relative link resolves.

**Which text is a command.** In a fenced code block, each line (``\\``-continued lines
joined, a leading ``$ `` dropped, split at ``&&``, ``;`` and `` | ``) that begins with
``saucer-sitl`` followed by a lowercase word; in prose, each inline code span that does.
``saucer-sitl fly: …`` (a word ending in ``:``) is printed output, not a command.
Placeholders are upper-case words (``RUN_DIR``, ``DIR``, ``B``, ``NAME=VALUE``,
``DEVICE,BAUD``), ``[optional parts]``, ``a|b|c`` alternatives and ``…``.

**What every command must pass** (:func:`static_problems`): its subcommand exists and its
``--help`` exits 0; every option it shows is one of that subcommand's options; a value
shown for an option with choices is one of them (each of ``a|b|c``); a command without
placeholders parses, exactly as written, with the real parser (types included).

**Which commands are also run** (:data:`RULES`, first match by subcommand and the options
shown; anything not matched is only checked as above — ``sim``, ``autopilot`` (a peer,
a serial device or a board), ``relay`` (runs until stopped), ``compare``, ``bench``,
``faults`` and flying ``campaign``s (minutes of flights), and anything new, e.g. commands
that need a PX4 directory):

* ``fly`` in lockstep, showing only options of :data:`FLY_RUN_OPTIONS`: shortened to
  ``--duration 2`` (2 s of simulated time), ``--out`` a temporary directory. The front
  page's ``saucer-sitl fly`` runs as written, two processes over UDP, in a subprocess;
  every other lockstep ``fly`` runs with ``--in-process`` added
  (the same cores, bit-identical to two processes, tested elsewhere) in this process.
  Real time, ``--link pty``, ``--rerun``, ``--signing-key-file``, ``--gcs`` and any other
  option's flights are only checked.
* ``report``, ``export``, ``replay``: their run directory (whatever the doc names it) is the
  one the two-process flight above left; ``replay … --param …`` must exit 1 (the documented
  status: the changed parameter's first effect is reported as a difference).
* ``campaign … --list``: expands the cases, flies nothing.

Commands that reduce to the same command line run once. Commands run in this process go
through :func:`scripts.cli.main`, which returns the exit status the console script exits
with. The running part is marked e2e.
"""

from __future__ import annotations

import argparse
import re
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from scripts import cli

REPO = Path(__file__).resolve().parent.parent

#: Pages written on other branches (px4fly, px4sim, gcs) and linked before they are merged:
#: a link to one of these may dangle until then. Delete an entry once its page is on main.
PENDING_PAGES: set[str] = set()

RUN, CHECK = "run", "check"

#: The options a lockstep ``fly`` may show and still be run (shortened): anything else —
#: ``--real-time`` (the wall clock; a loaded machine may fail it), ``--link`` (a pty pair and a
#: relay), ``--rerun``/``--viewer``, ``--signing-key-file``, ``--gcs``, any new option — is
#: only checked.
FLY_RUN_OPTIONS = frozenset({"--in-process", "--json", "--quiet", "--out", "--duration", "--rate",
                             "--controller", "--protocol", "--param", "--no-gcs", "--no-hil-signing",
                             "--pin-cpu", "--nice"})

#: (subcommand, options that select the rule (all present), options it allows (None: any),
#: mode, expected exit status, why). First match wins; no match: CHECK.
RULES: tuple[tuple[str, frozenset[str], frozenset[str] | None, str, int, str], ...] = (
    ("fly", frozenset(), FLY_RUN_OPTIONS, RUN, 0, "lockstep, shortened to --duration 2"),
    ("report", frozenset(), None, RUN, 0, "on the flight's run directory"),
    ("export", frozenset(), None, RUN, 0, "on the flight's run directory"),
    ("replay", frozenset({"--param"}), None, RUN, 1, "a changed parameter is reported as a difference"),
    ("replay", frozenset(), None, RUN, 0, "on the flight's run directory"),
    ("campaign", frozenset({"--list"}), None, RUN, 0, "expands the cases, flies nothing"),
)

#: Subcommands whose positional arguments are run directories.
RUN_DIR_ARGS = {"report", "export", "replay"}
FLIGHT_SECONDS = "2"


def doc_files(root: Path = REPO) -> list[Path]:
    return [root / "README.md", *sorted((root / "docs").glob("*.md"))]


# ----------------------------------------------------------------------------- finding commands

@dataclass(frozen=True)
class DocCommand:
    where: str          # file:line
    text: str           # as shown, after "saucer-sitl "

    def __str__(self) -> str:
        return f"{self.where}: saucer-sitl {self.text}"


_FENCE = re.compile(r"^\s*(```|~~~)")
_COMMAND = re.compile(r"saucer-sitl\s+([a-z][a-z0-9-]*)(?=\s|$)")


def _segments(line: str) -> list[str]:
    line = re.sub(r"(^|\s)#.*$", "", line.strip())     # a shell comment
    if line.startswith("$ "):
        line = line[2:]
    return [s.strip() for s in re.split(r"&&|;|\s\|\s", line)]


def _as_command(segment: str) -> str | None:
    segment = segment.strip().rstrip("&").strip()
    if not _COMMAND.match(segment):
        return None
    return " ".join(segment[len("saucer-sitl"):].split())


def extract_commands(text: str, name: str) -> list[DocCommand]:
    """Every ``saucer-sitl`` command in one Markdown text (fenced blocks and inline code)."""
    out: list[DocCommand] = []
    lines = text.splitlines()
    prose: list[str] = []           # the text outside fences, fences blanked (line numbers kept)
    in_fence, i = False, 0
    while i < len(lines):
        line = lines[i]
        if _FENCE.match(line):
            in_fence = not in_fence
            prose.append("")
            i += 1
            continue
        if not in_fence:
            prose.append(line)
            i += 1
            continue
        start, joined = i, line
        while joined.rstrip().endswith("\\") and i + 1 < len(lines):
            i += 1
            joined = joined.rstrip()[:-1] + " " + lines[i].strip()
            prose.append("")
        prose.append("")
        for seg in _segments(joined):
            cmd = _as_command(seg)
            if cmd is not None:
                out.append(DocCommand(f"{name}:{start + 1}", cmd))
        i += 1
    body = "\n".join(prose)
    for m in re.finditer(r"`([^`]+)`", body):
        span = " ".join(m.group(1).replace("\\|", "|").split())
        cmd = _as_command(span)
        if cmd is not None:
            out.append(DocCommand(f"{name}:{body.count(chr(10), 0, m.start()) + 1}", cmd))
    return out


def all_commands(root: Path = REPO) -> list[DocCommand]:
    cmds: list[DocCommand] = []
    for f in doc_files(root):
        cmds += extract_commands(f.read_text(encoding="utf-8"), str(f.relative_to(root)))
    return cmds


# ----------------------------------------------------------------------------- checking them

def _subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = cli.build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def _tokens(cmd: DocCommand) -> list[str]:
    return shlex.split(cmd.text, comments=True)


def _bare(tok: str) -> str:
    return tok.strip("[]").removesuffix("…").removesuffix("...")


def is_placeholder(tok: str) -> bool:
    """An upper-case word (``DIR``, ``NAME=VALUE``, ``DEVICE,BAUD``), an optional part,
    alternatives or an ellipsis: a shape, not a value."""
    if any(c in tok for c in "[]|…") or "..." in tok:
        return True
    parts = re.split(r"[,:=@]", tok)
    return all(re.fullmatch(r"[A-Z][A-Z_]*", p) for p in parts)


def _option(sub: argparse.ArgumentParser, flag: str) -> argparse.Action | None:
    return sub._option_string_actions.get(flag)


def _takes_value(action: argparse.Action) -> bool:
    return action.nargs != 0


def static_problems(cmd: DocCommand, subs: dict[str, argparse.ArgumentParser] | None = None) -> list[str]:
    """What is wrong with a documented command, checked against the real parser."""
    subs = subs if subs is not None else _subparsers()
    try:
        toks = _tokens(cmd)
    except ValueError as exc:
        return [f"{cmd}: cannot be split into words ({exc})"]
    name, rest = toks[0], toks[1:]
    if name not in subs:
        return [f"{cmd}: no subcommand {name!r} (have: {', '.join(sorted(subs))})"]
    sub, problems, concrete = subs[name], [], True
    last = _option(sub, rest[-1]) if rest else None
    if last is not None and _takes_value(last):
        concrete = False        # an option named in prose ("`saucer-sitl sim --max-catchup`")
    positionals = [a for a in sub._actions if not a.option_strings and a.nargs not in ("?", "*")]
    if positionals and not any(not _bare(t).startswith("-") for t in rest):
        concrete = False        # the subcommand named in prose ("`saucer-sitl report`")
    for k, raw in enumerate(rest):
        tok = _bare(raw)
        if raw != tok or is_placeholder(raw):
            concrete = False
        if not tok.startswith("-") or tok == "-":
            continue
        flag = tok.split("=", 1)[0]
        action = _option(sub, flag)
        if action is None:
            problems.append(f"{cmd}: {name} has no option {flag}")
            continue
        if action.choices is not None and _takes_value(action) and k + 1 < len(rest):
            value = rest[k + 1].strip("[]")
            if not value.startswith("-") and not re.fullmatch(r"[A-Z][A-Z_]*", value):
                for alt in value.split("|"):
                    if alt not in action.choices:
                        problems.append(f"{cmd}: {flag} {alt!r} is not one of {list(action.choices)}")
    if concrete and not problems:
        try:
            sub.parse_args(rest)
        except SystemExit as exc:
            if exc.code != 0:
                problems.append(f"{cmd}: does not parse (exit {exc.code})")
    return problems


def rule_for(name: str, flags: set[str]):
    for rule in RULES:
        if rule[0] == name and rule[1] <= flags and (rule[2] is None or flags <= rule[2]):
            return rule
    return None


@dataclass(frozen=True)
class Run:
    argv: tuple[str, ...]       # with "<out>" for a fresh directory, "<flight>" for the flight's
    expected: int
    source: DocCommand


_OUTPUT_ONLY = ("--json", "--quiet")       # change what is printed, not what is flown


def _extra(argv: tuple[str, ...] | list[str]) -> list[str]:
    """A fly command's words besides --out, --duration and the output-only options."""
    out, k = [], 1
    while k < len(argv):
        if argv[k] in ("--out", "--duration"):
            k += 2
            continue
        if argv[k] not in _OUTPUT_ONLY:
            out.append(argv[k])
        k += 1
    return out


def runnable(cmd: DocCommand, subs: dict[str, argparse.ArgumentParser]) -> Run | None:
    """The command as the test runs it, or None when it is only checked (see RULES)."""
    toks = _tokens(cmd)
    name, sub, rest = toks[0], subs[toks[0]], toks[1:]
    flags = {_bare(t).split("=", 1)[0] for t in rest if _bare(t).startswith("-")}
    rule = rule_for(name, flags)
    if rule is None or rule[3] != RUN or any(_bare(t) != t for t in rest):
        return None
    argv, k, positional = [name], 0, 0
    while k < len(rest):
        tok = rest[k]
        action = _option(sub, tok) if tok.startswith("-") else None
        if action is not None and _takes_value(action) and k + 1 < len(rest):
            value = rest[k + 1]
            if tok == "--out":
                value = "<out>"
            elif tok == "--duration":
                value = FLIGHT_SECONDS
            argv += [tok, value]
            k += 2
            continue
        if action is None and not tok.startswith("-"):
            positional += 1
            if name in RUN_DIR_ARGS:
                tok = "<flight>"
        argv.append(tok)
        k += 1
    if name in RUN_DIR_ARGS and positional == 0:
        return None             # the subcommand named in prose, no run directory
    if any(is_placeholder(t) for t in argv[1:] if t not in ("<out>", "<flight>")):
        return None
    if name == "fly":
        if "--duration" not in argv:
            argv += ["--duration", FLIGHT_SECONDS]
        if "--out" not in argv:
            argv += ["--out", "<out>"]
        if _extra(argv) and "--in-process" not in argv:
            argv.insert(1, "--in-process")
    return Run(tuple(argv), rule[4], cmd)


def _key(run: Run) -> tuple[str, ...]:
    """Runs with the same key fly the same thing: run once."""
    if run.argv[0] == "fly":
        return ("fly", *sorted(_extra(run.argv)))
    return (run.argv[0], *sorted(t for t in run.argv[1:] if t not in _OUTPUT_ONLY))


def _is_headline(run: Run) -> bool:
    return run.argv[0] == "fly" and not _extra(run.argv)


# ----------------------------------------------------------------------------- links

_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def _strip_fences(text: str) -> str:
    return re.sub(r"^\s*(```|~~~).*?^\s*(```|~~~)[^\n]*$", "", text, flags=re.S | re.M)


def _strip_code(text: str) -> str:
    return re.sub(r"`[^`]*`", "", _strip_fences(text))


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(md: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for line in _strip_fences(md.read_text(encoding="utf-8")).splitlines():
        m = re.match(r"#{1,6}\s+(.*?)\s*#*\s*$", line)
        if m:
            s = slug(m.group(1))
            n = seen.get(s, 0)
            seen[s] = n + 1
            out.add(s if n == 0 else f"{s}-{n}")
    return out


def link_problems(root: Path = REPO, pending: set[str] = PENDING_PAGES) -> list[str]:
    problems = []
    for f in doc_files(root):
        for m in _LINK.finditer(_strip_code(f.read_text(encoding="utf-8"))):
            target = m.group(1)
            if re.match(r"[a-z]+:", target):
                continue
            path, _, anchor = target.partition("#")
            dest = (f.parent / path).resolve() if path else f
            rel = dest.relative_to(root.resolve()).as_posix() if dest.is_relative_to(root.resolve()) else str(dest)
            where = f"{f.relative_to(root)}: ({target})"
            if not dest.exists():
                if rel not in pending:
                    problems.append(f"{where}: no file {rel}")
                continue
            if anchor and dest.suffix == ".md" and anchor not in anchors(dest):
                problems.append(f"{where}: no heading #{anchor} in {rel}")
    return problems


# ----------------------------------------------------------------------------- tests

def test_docs_show_commands():
    cmds = all_commands()
    assert len(cmds) > 40, "the command extraction finds (almost) nothing: the docs or the finder changed"
    assert any(c.text == "fly" for c in cmds if c.where.startswith("README.md")), \
        "the front page's `saucer-sitl fly` is gone"


def test_documented_commands_exist(capsys):
    """Each documented command's subcommand, options and choices exist; concrete ones parse;
    ``saucer-sitl SUB --help`` exits 0 for each subcommand shown."""
    subs = _subparsers()
    cmds = all_commands()
    problems = [p for c in cmds for p in static_problems(c, subs)]
    for name in sorted({_tokens(c)[0] for c in cmds} & set(subs)):
        with pytest.raises(SystemExit) as exc:
            cli.main([name, "--help"])
        if exc.value.code != 0:
            problems.append(f"saucer-sitl {name} --help: exit {exc.value.code}")
    capsys.readouterr()
    assert not problems, "documented commands that no longer exist:\n" + "\n".join(problems)


def test_relative_links_resolve():
    problems = link_problems()
    assert not problems, "broken links in the docs:\n" + "\n".join(problems)


def test_rules_still_select_documented_commands():
    """The rule table is not dead: the front page's flight and each run-dir command are run."""
    subs = _subparsers()
    runs = [r for r in (runnable(c, subs) for c in all_commands()) if r is not None]
    assert any(_is_headline(r) for r in runs)
    assert {r.argv[0] for r in runs} >= {"fly", "report", "export", "replay"}


def test_checker_catches_rot(tmp_path):
    """A command, option or choice that does not exist, a bad value and a dangling link fail."""
    (tmp_path / "docs").mkdir()
    (tmp_path / "README.md").write_text(
        "Fly with `saucer-sitl levitate --high` or `saucer-sitl fly --warp 9`, or `saucer-sitl "
        "fly --protocol state|lqr`; see [the page](docs/nowhere.md) and [here](docs/a.md#nothing).\n",
        encoding="utf-8")
    (tmp_path / "docs" / "a.md").write_text(
        "# A\n\n```sh\n$ saucer-sitl fly --rate fast\nsaucer-sitl fly: this line is output\n"
        "saucer-sitl replay run \\\n    --no-such-flag\n```\n", encoding="utf-8")
    cmds = all_commands(tmp_path)
    assert sorted(c.text for c in cmds) == sorted(["fly --rate fast", "replay run --no-such-flag",
                                                   "levitate --high", "fly --warp 9", "fly --protocol state|lqr"])
    problems = {c.text: static_problems(c) for c in cmds}
    assert "no subcommand 'levitate'" in problems["levitate --high"][0]
    assert "has no option --warp" in problems["fly --warp 9"][0]
    assert "'lqr' is not one of" in problems["fly --protocol state|lqr"][0]
    assert "does not parse" in problems["fly --rate fast"][0]
    assert "has no option --no-such-flag" in problems["replay run --no-such-flag"][0]
    links = link_problems(tmp_path, pending=set())
    assert any("no file docs/nowhere.md" in p for p in links)
    assert any("no heading #nothing" in p for p in links)
    # and a pending page is allowed to be missing only while it is listed
    assert not any("nowhere" in p for p in link_problems(tmp_path, pending={"docs/nowhere.md"}))


@pytest.mark.e2e
def test_documented_commands_run(tmp_path, capsys, env):
    """Run every documented command the rules select, shortened (see the module docstring)."""
    subs = _subparsers()
    runs: dict[tuple[str, ...], Run] = {}
    for c in all_commands():
        r = runnable(c, subs)
        if r is not None:
            runs.setdefault(_key(r), r)
    headline_key = ("fly",)
    assert headline_key in runs, "the front page's `saucer-sitl fly` is not run"
    flight = tmp_path / "flight"
    order = [runs.pop(headline_key)] + sorted(runs.values(), key=lambda r: (r.argv[0] != "fly", r.argv))
    failures, timings = [], []
    for n, r in enumerate(order):
        out = tmp_path / f"out{n}"
        argv = [str(flight if (n == 0 and t == "<out>") else out if t == "<out>" else flight if t == "<flight>"
                    else t) for t in r.argv]
        t0 = time.monotonic()
        if n == 0:      # two processes over UDP, as the front page runs it
            p = subprocess.run([sys.executable, "-m", "scripts.cli", *argv], cwd=tmp_path, env=env,
                               capture_output=True, text=True, timeout=300)
            status, err = p.returncode, p.stderr
        else:
            status = cli.main(argv)
            err = capsys.readouterr().err
        timings.append(f"{time.monotonic() - t0:6.1f} s  saucer-sitl {' '.join(argv)}")
        if status != r.expected:
            failures.append(f"{r.source}\n  ran: saucer-sitl {' '.join(argv)}\n  exit {status}, "
                            f"expected {r.expected}\n  {err[-1500:]}")
        if n == 0 and status != 0:
            break       # the rest need its run directory
    print("\n".join(timings))
    assert not failures, "documented commands that fail:\n" + "\n".join(failures)


def test_run_check_catches_a_failing_command(tmp_path, capsys):
    """A documented command that still parses but no longer does its job fails the run check:
    ``export`` of a directory without histories exits 2, not the 0 the rules expect."""
    (tmp_path / "docs").mkdir()
    (tmp_path / "README.md").write_text("`saucer-sitl export RUN_DIR --csv`\n", encoding="utf-8")
    (cmd,) = all_commands(tmp_path)
    assert static_problems(cmd) == []
    run = runnable(cmd, _subparsers())
    assert run is not None and run.argv == ("export", "<flight>", "--csv") and run.expected == 0
    empty = tmp_path / "empty"
    empty.mkdir()
    status = cli.main([str(empty) if t == "<flight>" else t for t in run.argv])
    capsys.readouterr()
    assert status == 2 != run.expected
