"""Plain-text tables and number formats for the terminal (centimetres at the display edge)."""

from __future__ import annotations

import math
import re

#: A number as a data file or a command line writes it: ASCII digits, optional sign, point
#: and exponent (``float`` alone would also take ``1_0`` as 10, ``inf`` and non-ASCII digits).
NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?", re.ASCII)


def parse_number(text: str) -> float:
    """``text`` as a finite float, strictly (see :data:`NUMBER`); ``ValueError`` otherwise."""
    text = text.strip()
    if NUMBER.fullmatch(text) is None:
        raise ValueError(f"not a number: {text!r:.40}")
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"too large for a float: {text!r:.40}")
    return value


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



def pandas_module():
    """pandas, or an ImportError that says how to install it (the optional ``ikf[pandas]``)."""
    try:
        import pandas
    except ImportError:
        raise ImportError("to_pandas() needs pandas, an optional dependency: pip install 'ikf[pandas]' "
                          "(or pip install pandas)") from None
    return pandas
