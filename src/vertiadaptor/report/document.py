"""The report as data: sections of paragraphs, tables and figures, rendered to Markdown and HTML (render.py).

Tables are built by :func:`table` from raw cells, formatted a column at a time by ``numbers.format_column``,
so report.md and report.html show the same strings.
"""

from __future__ import annotations

import dataclasses

from .numbers import format_column, is_numeric


@dataclasses.dataclass
class Paragraph:
    text: str


@dataclasses.dataclass
class Table:
    """One table: ``key`` names it in the HTML (``data-key``) and the tests; ``rows`` are formatted cells;
    ``numeric`` says which columns hold numbers (right-aligned in HTML), ``wraps`` which hold text long enough
    to wrap (other text cells never wrap in HTML); ``footnotes`` follow the note, each starting with the
    marker it explains."""

    key: str
    title: str
    header: list[str]
    rows: list[list[str]]
    note: str = ""
    numeric: list[bool] = dataclasses.field(default_factory=list)
    wraps: list[bool] = dataclasses.field(default_factory=list)
    footnotes: list[str] = dataclasses.field(default_factory=list)


MARKERS = "ᵃᵇᶜᵈᵉᶠᵍʰⁱʲᵏˡᵐⁿᵒᵖʳˢᵗᵘᵛʷˣʸᶻ"
"""footnote markers, in order (doubled after the last)"""
WRAP_CHARS = 24
"""text cells up to this long never wrap (method names, levels, settings of one or two values)"""


def marker(i: int) -> str:
    """The ``i``-th footnote marker of a table (from 0)."""
    return MARKERS[i % len(MARKERS)] * (i // len(MARKERS) + 1)


def table(key: str, title: str, header: list[str], rows: list[list], note: str = "",
          footnotes: list[str] | None = None) -> Table:
    """A table from raw cells (numbers, ``Stat``, ``Diff``, text, ``Bold``), every column in its one format."""
    columns = [format_column([row[i] for row in rows]) for i in range(len(header))]
    numeric = [bool(rows) and all(is_numeric(row[i]) for row in rows) for i in range(len(header))]
    wraps = [not num and any(len(c) > WRAP_CHARS for c in column) for num, column in zip(numeric, columns)]
    return Table(key, title, header, [list(cells) for cells in zip(*columns)], note, numeric,
                 wraps, list(footnotes or []))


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
