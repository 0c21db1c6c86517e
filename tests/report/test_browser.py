"""report.html in a real browser (headless Chromium, Debian package ``chromium``): every table and image is
there and rendered. Slow (it trains and evaluates two tiny runs); CI runs it (``make test-browser``)."""

from __future__ import annotations

import html
import io
import json
import re
import shutil
import subprocess

import numpy as np
import pytest
from PIL import Image

from vertiadaptor import cli

pytestmark = pytest.mark.slow
WINDOW = (1280, 2400)
# appended to a copy of the report: after load, every table's row count and rendered box, every image's natural
# and rendered width, written into an attribute that --dump-dom prints
CHECK = """<script>window.addEventListener("load", () => {
  const box = e => { const r = e.getBoundingClientRect(); return [r.width, r.height]; };
  document.body.dataset.check = JSON.stringify({
    tables: [...document.querySelectorAll("table")].map(t => ({key: t.dataset.key, rows: t.rows.length, box: box(t)})),
    images: [...document.images].map(i => ({complete: i.complete, natural: [i.naturalWidth, i.naturalHeight],
                                             box: box(i)}))});
});</script>"""


def _chromium() -> str:
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if found is None:
        pytest.skip("no chromium on PATH (Debian: apt-get install chromium; .ci/run installs it)")
    return found


def _run(browser: str, tmp_path, *args: str) -> str:
    cmd = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
           f"--user-data-dir={tmp_path / 'profile'}", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=True).stdout


def test_report_html_renders_every_table_and_image_in_chromium(evaluated_dir, tmp_path, capsys):
    browser = _chromium()
    assert cli.main(["report", str(evaluated_dir), "--out", str(tmp_path), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {"accuracy", "paired", "tuning", "examples_sweep"} <= set(summary["tables"])
    assert {"one_step", "error_vs_step", "trajectories", "examples_sweep"} <= set(summary["figures"])
    page = (tmp_path / "report.html").read_text()
    (tmp_path / "check.html").write_text(page.replace("</body>", CHECK + "</body>"))
    dom = _run(browser, tmp_path, "--virtual-time-budget=10000", "--dump-dom", (tmp_path / "check.html").as_uri())
    check = json.loads(html.unescape(re.search(r'data-check="([^"]*)"', dom).group(1)))

    md_rows = [len(block.split("\n")) - 1 for block in re.findall(r"^\|.*\|(?:\n\|.*\|)+", (tmp_path / "report.md")
                                                                  .read_text(), flags=re.MULTILINE)]
    assert [t["key"] for t in check["tables"]] == summary["tables"]
    for table, rows in zip(check["tables"], md_rows):  # header + body rows, as in report.md (less its |---| line)
        assert table["rows"] == rows and min(table["box"]) > 0, table
    assert len(check["images"]) == len(summary["figures"])
    for image, key in zip(check["images"], summary["figures"]):
        png = Image.open(tmp_path / "figures" / f"{key}.png")
        assert image["complete"] and image["natural"] == list(png.size) and min(image["box"]) > 0, (key, image)

    shot = tmp_path / "shot.png"
    _run(browser, tmp_path, f"--window-size={WINDOW[0]},{WINDOW[1]}", f"--screenshot={shot}",
         (tmp_path / "report.html").as_uri())
    pixels = np.asarray(Image.open(io.BytesIO(shot.read_bytes())).convert("RGB"))
    assert pixels.shape[:2] == (WINDOW[1], WINDOW[0])
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 100  # text, tables and figures, not a blank page
