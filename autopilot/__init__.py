"""The autopilot: estimator, ESO-backstepping law and comparators, and its process.

Layering (see sitl/__init__.py; tests/test_layering.py checks it): the sans-IO cores
(:mod:`autopilot.core`, the estimator, the controllers and their blocks, the
ground-station link :mod:`autopilot.ground_station`, the filters) import sitl's contracts
(:mod:`sitl.link.hil`, :mod:`sitl.link.framing`, :mod:`sitl.link.signing`, :mod:`sitl.parameters`) and
never a shell, telemetry, the harness (:mod:`sitl.flight`, :mod:`sitl.campaign`) or
scripts. The shell :mod:`autopilot.process` may import telemetry's writers (journal, tlog,
run directory) and :mod:`sitl.shell`, never :mod:`sitl.process`.
"""

from sitl import numba_cache as _numba_cache  # noqa: F401  (before numba is imported)
