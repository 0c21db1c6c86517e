"""report.html escapes every attribute it writes: a navigation figure whose file name holds quotes and an event
handler stays one attribute value, it adds no attribute to the page."""

from __future__ import annotations

import html.parser
import importlib.util
import json
from pathlib import Path

from PIL import Image

from vertiadaptor.cli import main

HOSTILE = 'paths-x" onmouseover="alert(1)'


def _make_results():
    """``make_results`` of the report tests' conftest (a results file to the schema of docs/evaluation.md)."""
    conftest = Path(__file__).parents[1] / "report" / "conftest.py"
    spec = importlib.util.spec_from_file_location("report_results", conftest)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.make_results()


class _Attributes(html.parser.HTMLParser):
    """Every (tag, attribute name, value) of a page."""

    def __init__(self):
        super().__init__()
        self.found: list[tuple[str, str, str | None]] = []

    def handle_starttag(self, tag, attrs):
        self.found += [(tag, name, value) for name, value in attrs]


def test_a_figure_name_with_quotes_adds_no_attribute_to_the_page(tmp_path, capsys):
    (tmp_path / "results.json").write_text(json.dumps(_make_results()))
    (tmp_path / "navigation.json").write_text(json.dumps({"trials": "none yet"}))
    (tmp_path / "figures").mkdir()
    Image.new("RGB", (8, 8), (200, 100, 50)).save(tmp_path / "figures" / f"{HOSTILE}.png")
    assert main(["report", str(tmp_path), "--out", str(tmp_path / "out"), "--json"]) == 0
    capsys.readouterr()
    parser = _Attributes()
    parser.feed((tmp_path / "out" / "report.html").read_text())
    names = {name for _, name, _ in parser.found}
    assert "onmouseover" not in names and names <= {"lang", "charset", "data-key", "class", "alt", "src"}
    assert ("figure", "data-key", f"navigation-{HOSTILE}") in parser.found  # the name whole, in one value
    assert ("img", "alt", f"{HOSTILE}.png (vertiadaptor navigate).") in parser.found
