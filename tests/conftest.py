import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def cli(*args: str) -> list[str]:
    """Command line running ``saucer-sitl`` with this interpreter."""
    return [sys.executable, "-m", "scripts.cli", *args]


@pytest.fixture
def procs():
    """Child processes started by a test; always terminated and reaped."""
    started: list[subprocess.Popen] = []
    yield started
    for p in started:
        if p.poll() is None:
            p.terminate()
    for p in started:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=5)


def repo_env() -> dict[str, str]:
    """This environment with the repository first on PYTHONPATH (for child processes)."""
    e = dict(os.environ)
    e["PYTHONPATH"] = str(REPO) + os.pathsep + e.get("PYTHONPATH", "")
    return e


@pytest.fixture(scope="session")
def env():
    return repo_env()


def took(sim, data: bytes, now: float | None = None) -> bool:
    """Feed ``data`` to a :class:`sitl.simulator.SimulatorCore`; True when it was taken as the
    actuator (the core's ``replies`` counted it: ``receive`` returns nothing, aioquic's shape)."""
    n = sim.replies
    sim.receive(data, now)
    return sim.replies == n + 1


def pytest_sessionstart(session):
    """The README's test command (the whole suite, on a cold kernel cache: a fresh clone, or
    the first run after an edit of the kernels) compiles every kernel once, before the workers
    start, with ``saucer-sitl warm --all`` (both CPUs, about a minute). Otherwise the first
    tests of both workers each start processes that compile the same kernels side by side, and
    a test waiting for a peer's start-up waits for that. A warm that fails leaves the tests to
    compile for themselves, as they can."""
    config = session.config
    if hasattr(config, "workerinput") or config.option.collectonly:
        return
    if config.args_source != pytest.Config.ArgsSource.TESTPATHS:
        return                                  # chosen tests: they compile what they need
    from sitl import numba_cache

    if not numba_cache.is_cold():
        return
    tr = config.pluginmanager.get_plugin("terminalreporter")
    say = tr.write_line if tr else print
    say(f"conftest: cold kernel cache ({os.environ.get('NUMBA_CACHE_DIR')}): saucer-sitl warm --all first")
    try:
        r = subprocess.run(cli("warm", "--all", "--json"), cwd=REPO, capture_output=True, text=True, timeout=900,
                           env=repo_env())
        say(f"conftest: warm {'done' if r.returncode == 0 else f'failed (exit {r.returncode})'}: "
            + (r.stderr.strip().splitlines() or [""])[-1])
    except subprocess.TimeoutExpired:
        say("conftest: warm took over 900 s; the tests compile for themselves")


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist (``addopts`` in pyproject.toml: whole modules per worker, xdist's
    own reordering by test count off), hand out the modules longest first, by their measured
    seconds (``tests/module_seconds.json``, :mod:`module_seconds`; an unmeasured module estimated
    from its end-to-end tests), so no long module is left alone at the tail; within a module,
    the order is kept."""
    if not hasattr(config, "workerinput"):
        return
    from module_seconds import estimate, load

    measured = load()
    tests: dict[str, int] = {}
    e2e: dict[str, int] = {}
    first: dict[str, int] = {}
    for i, item in enumerate(items):
        path = item.nodeid.split("::", 1)[0]
        first.setdefault(path, i)
        tests[path] = tests.get(path, 0) + 1
        e2e[path] = e2e.get(path, 0) + (item.get_closest_marker("e2e") is not None)
    seconds = {p: measured.get(p, estimate(tests[p], e2e[p])) for p in tests}
    items.sort(key=lambda it: (-seconds[p := it.nodeid.split("::", 1)[0]], first[p]))
