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
