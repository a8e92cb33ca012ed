"""Each test module's measured seconds (``module_seconds.json``), by which ``conftest.py``
hands modules out longest first (pytest-split keeps its ``.test_durations`` the same way).

Refresh it from a whole run of the suite::

    python -m pytest -q --junitxml=/tmp/suite.xml -o junit_family=xunit1
    python tests/module_seconds.py /tmp/suite.xml

Only the order depends on it: a module missing from the file (a new one) is estimated from
its count of end-to-end tests, and a stale figure costs balance, never a result.
"""

from __future__ import annotations

import json
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

FILE = Path(__file__).with_name("module_seconds.json")
E2E_SECONDS = 15.0      # an unmeasured module: per end-to-end test (the suite's median is 12-20 s)
TEST_SECONDS = 0.2      # and per other test


def load() -> dict[str, float]:
    """{``tests/test_x.py``: seconds}; empty when the file is missing or unreadable."""
    try:
        return {str(k): float(v) for k, v in json.loads(FILE.read_text()).items()}
    except (OSError, ValueError, AttributeError):
        return {}


def estimate(tests: int, e2e: int) -> float:
    """Seconds guessed for a module not in the file."""
    return E2E_SECONDS * e2e + TEST_SECONDS * (tests - e2e)


def from_junit(path: str | Path) -> dict[str, float]:
    """Sum each module's test times (setup and teardown included) from a JUnit XML report."""
    seconds: dict[str, float] = {}
    for case in ET.parse(path).getroot().iter("testcase"):
        module = case.get("file") or case.get("classname", "").replace(".", "/") + ".py"
        seconds[module] = seconds.get(module, 0.0) + float(case.get("time") or 0.0)
    return seconds


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python tests/module_seconds.py JUNIT_XML (from pytest --junitxml=... -o junit_family=xunit1)")
    measured = from_junit(sys.argv[1])
    FILE.write_text(json.dumps({k: round(v, 1) for k, v in sorted(measured.items())}, indent=1) + "\n")
    print(f"{FILE}: {len(measured)} modules, {sum(measured.values()):.0f} s in all", file=sys.stderr)
