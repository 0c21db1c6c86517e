"""Markdown and self-contained HTML (inline CSS, figures as base64 PNG, no external references) of a report."""

from __future__ import annotations

import base64
import html
import re

from .document import Figure, Paragraph, Section, Table

CSS = """
body { font-family: system-ui, sans-serif; max-width: 1400px; margin: 2em auto; padding: 0 1em; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 0.3em; font-size: 0.9em; max-width: 100%; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.55em; text-align: left; vertical-align: top; }
td { white-space: nowrap; }
td.num { white-space: normal; }
td.wraps { white-space: normal; overflow-wrap: anywhere; min-width: 12em; }
th { background: #eee; vertical-align: bottom; }
.num { text-align: right; font-variant-numeric: tabular-nums; }
caption { caption-side: top; text-align: left; font-weight: bold; padding: 0.3em 0; }
p.note { font-size: 0.85em; color: #555; margin-top: 0; max-width: 60em; }
code { font-size: 0.95em; }
figure { margin: 1em 0; } figure img { max-width: 100%; } figcaption { font-size: 0.85em; color: #555; }
"""
_BOLD = re.compile(r"\*\*(.+?)\*\*")
_CODE = re.compile(r"`([^`]+)`")


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|")


def to_markdown(title: str, sections: list[Section]) -> str:
    """The report as Markdown; figure ``k`` is linked as ``figures/k.png``."""
    lines = [f"# {title}", ""]
    for section in sections:
        lines += [f"## {section.title}", ""]
        for block in section.blocks:
            if isinstance(block, Paragraph):
                lines += [block.text, ""]
            elif isinstance(block, Table):
                lines += [f"### {block.title}", "", "| " + " | ".join(map(_md_cell, block.header)) + " |",
                          "|" + "---|" * len(block.header)]
                lines += ["| " + " | ".join(map(_md_cell, row)) + " |" for row in block.rows]
                lines += [""] + [line for text in ([block.note] if block.note else []) + block.footnotes
                                 for line in (f"*{text}*", "")]
            elif isinstance(block, Figure):
                lines += [f"![{block.caption}](figures/{block.key}.png)", "", f"*{block.caption}*", ""]
    return "\n".join(lines)


def _html_text(text: str) -> str:
    """Escaped text with the Markdown the report writes (bold, inline code) as HTML."""
    return _CODE.sub(r"<code>\1</code>", _BOLD.sub(r"<b>\1</b>", html.escape(text)))


def _tag(name: str, attributes: dict[str, str] | None = None) -> str:
    """The opening tag ``<name key="value" ...>``: the one place attributes are written, every value escaped
    (``html.escape`` with quotes), so a table key or a figure name cannot leave its attribute."""
    return f"<{name}" + "".join(f' {key}="{html.escape(value, quote=True)}"'
                                for key, value in (attributes or {}).items()) + ">"


def _html_row(tag: str, cells: list[str], block: Table) -> str:
    """One table row; cells of numeric columns carry ``class="num"`` (right-aligned), of long text
    ``class="wraps"`` (the text cells that may wrap)."""
    out = []
    for i, text in enumerate(cells):
        classes = [name for name, flags in (("num", block.numeric), ("wraps", block.wraps if tag == "td" else []))
                   if i < len(flags) and flags[i]]
        out.append(_tag(tag, {"class": " ".join(classes)} if classes else None) + f"{_html_text(text)}</{tag}>")
    return "<tr>" + "".join(out) + "</tr>"


def to_html(title: str, sections: list[Section]) -> str:
    """The report as one HTML page needing nothing else: tables carry ``data-key``, figures are inline PNGs."""
    out = ["<!DOCTYPE html>", _tag("html", {"lang": "en"}) + "<head>" + _tag("meta", {"charset": "utf-8"}),
           f"<title>{html.escape(title)}</title>",
           f"<style>{CSS}</style></head><body>", f"<h1>{html.escape(title)}</h1>"]
    for section in sections:
        out.append(f"<h2>{html.escape(section.title)}</h2>")
        for block in section.blocks:
            if isinstance(block, Paragraph):
                out.append(f"<p>{_html_text(block.text)}</p>")
            elif isinstance(block, Table):
                out.append(_tag("table", {"data-key": block.key}) + f"<caption>{html.escape(block.title)}</caption>"
                           "<thead>" + _html_row("th", block.header, block) + "</thead><tbody>")
                out += [_html_row("td", row, block) for row in block.rows]
                out.append("</tbody></table>")
                notes = ([block.note] if block.note else []) + block.footnotes
                if notes:
                    out.append(_tag("p", {"class": "note"}) + "<br>".join(map(_html_text, notes)) + "</p>")
            elif isinstance(block, Figure):
                data = base64.b64encode(block.png).decode("ascii")
                out.append(_tag("figure", {"data-key": block.key})
                           + _tag("img", {"alt": block.caption, "src": f"data:image/png;base64,{data}"})
                           + f"<figcaption>{_html_text(block.caption)}</figcaption></figure>")
    out.append("</body></html>")
    return "\n".join(out) + "\n"
