"""report.html in a real browser (headless Chromium, Debian package ``chromium``): every table and image is
there and rendered, and every table fits the page's content width at 1400 px. Slow (it trains and evaluates
two tiny runs); CI runs it (``make test-browser``)."""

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
from vertiadaptor.navigate import table as navigate_table

pytestmark = pytest.mark.slow
WINDOW = (1400, 3000)
# appended to a copy of the report: after load, the window's and the page's width, the body's content box, every
# table's row count, rendered box and scroll width, the cells whose text spills out of them, every image's natural
# and rendered width, written into an attribute that --dump-dom prints
CHECK = """<script>window.addEventListener("load", () => {
  const box = e => { const r = e.getBoundingClientRect(); return [r.width, r.height]; };
  const body = document.body.getBoundingClientRect(), style = getComputedStyle(document.body);
  document.body.dataset.check = JSON.stringify({
    window: {inner: window.innerWidth, scroll: document.documentElement.scrollWidth},
    content: [body.left + parseFloat(style.paddingLeft), body.right - parseFloat(style.paddingRight)],
    tables: [...document.querySelectorAll("table")].map(t => ({
      key: t.dataset.key, rows: t.rows.length, box: box(t),
      edges: [t.getBoundingClientRect().left, t.getBoundingClientRect().right],
      scroll: [t.scrollWidth, t.clientWidth],
      spilled: [...t.querySelectorAll("th, td")].filter(c => c.scrollWidth > c.clientWidth + 1)
                                                .map(c => c.textContent)})),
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


def _layout(browser: str, directory, tmp_path) -> dict:
    """What CHECK reports of ``directory/report.html`` in a window of WINDOW's size; the page is asserted no
    wider than the window."""
    (tmp_path / "check.html").write_text((directory / "report.html").read_text().replace("</body>",
                                                                                       CHECK + "</body>"))
    dom = _run(browser, tmp_path, f"--window-size={WINDOW[0]},{WINDOW[1]}", "--virtual-time-budget=10000",
               "--dump-dom", (tmp_path / "check.html").as_uri())
    check = json.loads(html.unescape(re.search(r'data-check="([^"]*)"', dom).group(1)))
    assert check["window"] == {"inner": WINDOW[0], "scroll": WINDOW[0]}  # nothing widens the page
    assert check["content"][1] - check["content"][0] > 0.9 * WINDOW[0]
    return check


def _assert_within_the_content_width(table: dict, content: list[float]) -> None:
    """A table inside the body's content box, nothing scrolled inside it, no text spilling out of a cell."""
    left, right = content
    assert left - 0.5 <= table["edges"][0] and table["edges"][1] <= right + 0.5, (table["key"], table["edges"])
    assert table["scroll"][0] <= table["scroll"][1] and not table["spilled"], table


def _report(directory, out, capsys) -> dict:
    assert cli.main(["report", str(directory), "--out", str(out), "--json"]) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_report_html_renders_every_table_and_image_in_chromium(evaluated_dir, tmp_path, capsys):
    browser = _chromium()
    summary = _report(evaluated_dir, tmp_path, capsys)
    assert {"accuracy", "paired", "tuning", "examples_sweep"} <= set(summary["tables"])
    assert {"one_step", "error_vs_step", "trajectories", "examples_sweep"} <= set(summary["figures"])
    check = _layout(browser, tmp_path, tmp_path)

    md_rows = [len(block.split("\n")) - 1 for block in re.findall(r"^\|.*\|(?:\n\|.*\|)+", (tmp_path / "report.md")
                                                                  .read_text(), flags=re.MULTILINE)]
    assert [t["key"] for t in check["tables"]] == summary["tables"]
    for table, rows in zip(check["tables"], md_rows):  # header + body rows, as in report.md (less its |---| line)
        assert table["rows"] == rows and min(table["box"]) > 0, table
        _assert_within_the_content_width(table, check["content"])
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


def test_the_embedding_and_navigation_tables_and_long_settings_fit_too(results_dir, results, tmp_path, capsys):
    """The hand-written results with tuned settings as long as the neural ODE's, an embedding check and
    navigation results beside them: the tables the evaluated runs do not give fit the content width too."""
    browser = _chromium()
    long = {"holdout": 0.2, "freeze_conditioning": True, "pull": 1e-3, "lr": 1e-4, "steps": 500}
    results["tuning"]["mlp-tuned"]["0"] = {"overrides": long, "table": [{"overrides": {**long, "lr": lr},
                                                                        "mse": 0.02} for lr in (1e-4, 3e-4)]}
    (results_dir / "results.json").write_text(json.dumps(results))
    probe = {"samples": {"train": 300, "unseen": 200},
             "probes": {"semantic_class": {"accuracy": 0.4053, "ceiling": 0.546, "per_class": {
                 "dirt": {"train": 80, "unseen": 68, "accuracy": 1.0}}},
                        "semantic_hardness": {"skipped": "no deformable samples in the unseen worlds"}},
             "reconstruction": {"units": "normalised", "unseen": {"elevation": {"dirt": {"n": 68, "mse": 0.002245,
                                                                                         "mse_rel": 0.1128}}}}}
    (results_dir / "probe.json").write_text(json.dumps(probe))
    trials = [{"level": lv, "method": m, "success": ok, "failure": None if ok else "rolled over", "time_s": t,
               "plan_ms": {"mean": 40.0, "steps": 100}, "abs_roll_rad": {"mean": 0.05, "std": 0.01, "n": 100},
               "abs_pitch_rad": {"mean": 0.1, "std": 0.02, "n": 100}}
              for lv, m, ok, t in (("low", "VA*", True, 30.0), ("low", "MAML*", False, 60.0),
                                   ("high", "VA*", True, 41.0))]
    (results_dir / "navigation.json").write_text(json.dumps({"table": navigate_table.navigation_table(trials),
                                                             "trials": trials}))
    summary = _report(results_dir, tmp_path, capsys)
    assert {"accuracy", "tuning", "probe", "probe_per_class", "reconstruction", "navigation"} <= set(summary["tables"])
    check = _layout(browser, tmp_path, tmp_path)
    assert [t["key"] for t in check["tables"]] == summary["tables"]
    for table in check["tables"]:
        _assert_within_the_content_width(table, check["content"])
