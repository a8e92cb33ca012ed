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


@pytest.fixture(scope="session")
def env():
    e = dict(os.environ)
    e["PYTHONPATH"] = str(REPO) + os.pathsep + e.get("PYTHONPATH", "")
    return e


def took(sim, data: bytes, now: float | None = None) -> bool:
    """Feed ``data`` to a :class:`sitl.simulator.SimulatorCore`; True when it was taken as the
    actuator (the core's ``replies`` counted it: ``receive`` returns nothing, aioquic's shape)."""
    n = sim.replies
    sim.receive(data, now)
    return sim.replies == n + 1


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
