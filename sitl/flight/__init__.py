"""The flight harness: the closed loop flown in one process, as two processes (launcher), or
through a modelled link (relay, in memory), and what is measured on it.

The harness layer: it may import the cores, their shells and ``telemetry``; nothing in the
cores imports it (``tests/test_layering.py``).
"""
