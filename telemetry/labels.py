"""How values read in labels and tables: one spelling for the campaign's files, its table
and its report (so the report, a telemetry module, needs nothing of the campaign harness)."""

from __future__ import annotations


def format_value(v, digits: int = 6) -> str:
    """A factor's value as labels and tables show it: signs as ``+-0`` (``[1, -1, 0]`` →
    ``+-0``), floats to ``digits`` significant digits."""
    if isinstance(v, list):
        return "".join("+" if s > 0 else ("-" if s < 0 else "0") for s in v)
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)
