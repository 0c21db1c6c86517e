"""The report's one number format: every number in a table, a note or the summary is written here.

Tables are built from raw cells (numbers, :class:`Stat`, :class:`Diff`, text, :class:`Bold` around any of
them) and formatted a column at a time by :func:`format_column`, so a column never mixes formats:

* a column whose numbers are all of type ``int`` (counts: samples, queries, steps) shows them as integers
  (a float is a measurement, even when it is integral: an accuracy of ``1.00``);
* otherwise every cell is written in fixed-point notation with **3 significant digits** on the largest
  magnitude of the cell: a number alone (``0.0185``, ``0.000937``, ``1.44``, ``212``; from 1000 up the
  integer part, ``2131``), a mean with its ``± std`` and a difference with its ``[lo, hi]`` interval at
  the decimals of their largest number (``0.0434 ± 0.0034``, ``-0.0001 [-0.0101, +0.0199]``), so a spread
  is shown to the precision of the value it qualifies;
* a column with a cell whose largest magnitude is below 1e-4 or at least 1e6 is written wholly in
  scientific notation, 3 significant digits a number (``1.41e-05 ± 2.04e-06``).

``–`` stands for a value the results do not hold (None or NaN).
"""

from __future__ import annotations

import dataclasses
import math

MISSING = "–"
"""what a cell shows for a value the results do not hold (or NaN)"""
DIGITS = 3
"""significant digits of a cell's largest number"""
FIXED_RANGE = (1e-4, 1e6)
"""cell magnitudes that fixed-point notation shows; a column with any other goes scientific"""


@dataclasses.dataclass(frozen=True)
class Stat:
    """``mean ± std`` (``std`` None: the mean alone, e.g. a single unit)."""

    mean: float
    std: float | None = None


@dataclasses.dataclass(frozen=True)
class Diff:
    """A signed difference with its interval ``[lo, hi]`` (None / NaN bounds: ``[–, –]``); ``holm``: it survives
    Holm's correction over its table (shown with a trailing ``*``)."""

    mean: float
    lo: float | None
    hi: float | None
    holm: bool = False


@dataclasses.dataclass(frozen=True)
class Bold:
    """A cell shown in bold (``**...**`` in Markdown, ``<b>`` in HTML)."""

    cell: object


def finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def summary(s: dict | None) -> Stat | None:
    """The cell of a ``{mean, std, n}`` summary: ``mean ± std``, the mean alone when n is 1; None without a mean."""
    if not isinstance(s, dict) or not finite(s.get("mean")):
        return None
    single = s.get("n", 1) <= 1 or not finite(s.get("std"))
    return Stat(s["mean"], None if single else s["std"])


def _numbers(cell) -> list[float]:
    if isinstance(cell, Stat):
        return [v for v in (cell.mean, cell.std) if finite(v)] if finite(cell.mean) else []
    if isinstance(cell, Diff):
        return [v for v in (cell.mean, cell.lo, cell.hi) if finite(v)] if finite(cell.mean) else []
    return [cell] if finite(cell) else []


def is_numeric(cell) -> bool:
    """Whether a cell holds a number (or is missing one), as opposed to text."""
    inner = cell.cell if isinstance(cell, Bold) else cell
    return inner is None or isinstance(inner, (Stat, Diff)) or (isinstance(inner, (int, float))
                                                                 and not isinstance(inner, bool))


def _scale(cell) -> float:
    return max((abs(v) for v in _numbers(cell)), default=0.0)


def _decimals(scale: float) -> int:
    """Decimals that give ``scale`` 3 significant digits after rounding (none from 100 up)."""
    if scale == 0:
        return 0
    exponent = int(f"{scale:.{DIGITS - 1}e}".split("e")[1])
    return max(0, DIGITS - 1 - exponent)


def _style(cells: list) -> str:
    if all(isinstance(v, int) for c in cells for v in _numbers(c)):
        return "integer"
    lo, hi = FIXED_RANGE
    return "scientific" if any(not lo <= _scale(c) < hi for c in cells if _scale(c) > 0) else "fixed"


def _write(v, style: str, decimals: int, sign: bool = False) -> str:
    if not finite(v):
        return MISSING
    plus = "+" if sign else ""
    if style == "integer":
        return f"{int(v):{plus}d}"
    if style == "scientific":
        return f"{v:{plus}.{DIGITS - 1}e}"
    return f"{v:{plus}.{decimals}f}"


def _cell(cell, style: str) -> str:
    if isinstance(cell, Bold):
        text = _cell(cell.cell, style)
        return text if text == MISSING else f"**{text}**"
    if isinstance(cell, str):
        return cell
    if isinstance(cell, bool):
        return str(cell).lower()
    if not _numbers(cell):
        return MISSING
    d = _decimals(_scale(cell))
    if isinstance(cell, Stat):
        mean = _write(cell.mean, style, d)
        return mean if cell.std is None else f"{mean} ± {_write(cell.std, style, d)}"
    if isinstance(cell, Diff):
        return f"{_write(cell.mean, style, d, sign=True)} [{_write(cell.lo, style, d, sign=True)}, " \
               f"{_write(cell.hi, style, d, sign=True)}]" + ("*" if cell.holm else "")
    return _write(cell, style, d)


def format_column(cells: list) -> list[str]:
    """The cells of one table column as text, in the column's one format (module docstring)."""
    inner = [c.cell if isinstance(c, Bold) else c for c in cells]
    style = _style([c for c in inner if not isinstance(c, str)])
    return [_cell(c, style) for c in cells]


def format_value(v) -> str:
    """One number (in a sentence), as a column holding only it would show it."""
    return format_column([v])[0]


def span(lo, hi) -> str:
    """An interval ``[lo, hi]`` (unsigned) at the decimals of its larger magnitude, as a ``± std`` is written."""
    d = _decimals(max((abs(v) for v in (lo, hi) if finite(v)), default=0.0))
    return f"[{_write(lo, 'fixed', d)}, {_write(hi, 'fixed', d)}]"


def setting(v) -> str:
    """A configuration value as given (not a measurement, so not rounded): ``0.0001``, ``100``, ``true``."""
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)
