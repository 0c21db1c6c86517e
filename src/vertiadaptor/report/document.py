"""The report as data: sections of paragraphs, tables and figures, rendered to Markdown and HTML (render.py).

Numbers are formatted once, here, so report.md and report.html show the same
strings: ``number`` (integers as they are, else 4 significant digits), ``signed`` (with a sign),
``mean_std`` (``mean ± std``) and ``interval`` (``[lo, hi]``).
"""

from __future__ import annotations

import dataclasses
import math

MISSING = "–"
"""what a cell shows for a value the results do not hold (or NaN)"""


@dataclasses.dataclass
class Paragraph:
    text: str


@dataclasses.dataclass
class Table:
    """One table: ``key`` names it in the HTML (``data-key``) and the tests; ``rows`` are formatted cells."""

    key: str
    title: str
    header: list[str]
    rows: list[list[str]]
    note: str = ""


@dataclasses.dataclass
class Figure:
    """One PNG figure: written as ``figures/<key>.png`` beside report.md, inlined (base64) in report.html."""

    key: str
    caption: str
    png: bytes


@dataclasses.dataclass
class Section:
    title: str
    blocks: list[Paragraph | Table | Figure]


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def number(v) -> str:
    """Integers as they are; other values with 4 significant digits, in scientific notation outside
    [1e-3, 1e4); ``MISSING`` for None / NaN."""
    if not _finite(v):
        return MISSING
    if float(v).is_integer() and abs(v) < 1e12:
        return str(int(v))
    return f"{v:.4g}" if 1e-3 <= abs(v) < 1e4 else f"{v:.3e}"


def signed(v) -> str:
    """``number`` with an explicit sign (``+0.0012``, ``-0.0050``)."""
    text = number(v)
    return text if text == MISSING or text.startswith("-") else "+" + text


def mean_std(summary: dict | None) -> str:
    """``mean ± std`` of a ``{mean, std, n}`` summary (``mean`` alone when n is 1)."""
    if not isinstance(summary, dict) or not _finite(summary.get("mean")):
        return MISSING
    if summary.get("n", 1) <= 1 or not _finite(summary.get("std")):
        return number(summary["mean"])
    return f"{number(summary['mean'])} ± {number(summary['std'])}"


def interval(lo, hi) -> str:
    return f"[{signed(lo)}, {signed(hi)}]"


def bold(text: str) -> str:
    """Markdown emphasis of a cell (render.py turns it into ``<b>`` in HTML)."""
    return f"**{text}**"
