"""Plain-text tables and number formats for the terminal (centimetres at the display edge)."""

from __future__ import annotations

import math


def cm(value_m: float, digits: int = 3, sign: bool = False) -> str:
    """A length in metres shown in centimetres."""
    if value_m is None or not math.isfinite(value_m):
        return "-"
    return f"{value_m * 100:{'+' if sign else ''}.{digits}f}"


def with_interval(interval, digits: int = 3, sign: bool = False) -> str:
    """``mean [low, high]`` of a metres :class:`~ikf.estimation.metrics.Interval`, in cm."""
    mean, low, high = interval
    if low == high:
        return cm(mean, digits, sign)
    return f"{cm(mean, digits, sign)} [{cm(low, digits, sign)}, {cm(high, digits, sign)}]"


def table(headers: list[str], rows: list[list[str]], right: set[int] | None = None) -> str:
    """A fixed-width text table; columns in ``right`` are right-aligned (default: all but the first)."""
    right = set(range(1, len(headers))) if right is None else right
    widths = [max(len(str(x)) for x in col) for col in zip(headers, *rows)]

    def line(cells):
        return "  ".join(str(c).rjust(w) if i in right else str(c).ljust(w)
                         for i, (c, w) in enumerate(zip(cells, widths))).rstrip()

    rule = "  ".join("-" * w for w in widths)
    return "\n".join([line(headers), rule] + [line(r) for r in rows])
