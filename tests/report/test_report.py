"""``vertiadaptor report``: every table's numbers equal the results file's, the HTML needs nothing else, the
optional inputs are read tolerantly, bad input is one error line."""

from __future__ import annotations

import base64
import contextlib
import html.parser
import io
import json
import math
import re

import numpy as np
import pytest
from PIL import Image

from vertiadaptor import cli
from vertiadaptor.navigate import table as navigate_table

LEVELS = ("low", "medium", "high", "all")
DOFS = ["x [m]", "y [m]", "z [m]", "roll [rad]", "pitch [rad]", "yaw [rad]"]
NAMES = {"va": "VA", "va-tuned": "VA (tuned)", "va-nosem": "VA-nosem", "mlp": "MLP (paper)", "mlp-tuned": "MLP (tuned)",
         "bicycle": "bicycle"}
"""the results labels of conftest.make_results as the tables name them"""
MARKER = re.compile(r"([ᵃᵇᶜᵈᵉᶠᵍʰⁱʲᵏˡᵐⁿᵒᵖʳˢᵗᵘᵛʷˣʸᶻ]+)$")
NUMBER = r"[+-]?\d+(?:\.\d+)?(?:e[+-]\d+)?"
NUMERIC_CELL = re.compile(rf"({NUMBER}|–)(?: ± ({NUMBER}))?(?: \[({NUMBER}|–), ({NUMBER}|–)\])?")


def report(directory, *extra) -> dict:
    """Run ``vertiadaptor report DIR --json``; its JSON line."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert cli.main(["report", str(directory), "--json", *extra]) == 0
    return json.loads(out.getvalue().strip().splitlines()[-1])


def md_tables(text: str) -> list[tuple[list[str], list[list[str]]]]:
    """(header, rows) of every Markdown table, in order (cells stripped of ** and \\| escapes)."""
    def cells(row):
        return [c.strip().replace("**", "").replace("\\|", "|") for c in re.split(r"(?<!\\)\|", row)[1:-1]]

    tables, lines = [], text.splitlines()
    for i, line in enumerate(lines):
        if line.startswith("|---"):
            body = []
            for row in lines[i + 1:]:
                if not row.startswith("|"):
                    break
                body.append(cells(row))
            tables.append((cells(lines[i - 1]), body))
    return tables


def unmarked(cell: str) -> str:
    """A first cell without its footnote marker."""
    return MARKER.sub("", cell)


def by_key(summary: dict, md: str) -> dict[str, dict[str, dict[str, str]]]:
    """table key -> {first cell without its marker: {header: cell}}."""
    tables = md_tables(md)
    assert len(tables) == len(summary["tables"])
    return {key: {unmarked(row[0]): dict(zip(header, row)) for row in rows}
            for key, (header, rows) in zip(summary["tables"], tables)}


def close(cell: str, value) -> None:
    """The cell shows ``value`` rounded to the digits it shows ('–' for None / NaN)."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        assert cell == "–", cell
        return
    mantissa, _, exponent = cell.partition("e")
    unit = 10.0 ** (int(exponent or 0) - len(mantissa.partition(".")[2]))
    assert abs(float(cell) - value) <= 0.5 * unit * (1 + 1e-9), (cell, value)


def close_mean_std(cell: str, summary: dict) -> None:
    mean, _, std = cell.partition(" ± ")
    close(mean, summary["mean"])
    if summary["n"] > 1:
        close(std, summary["std"])


def check_tables(t: dict, results: dict) -> None:
    """Every number of the results tables against the results file (``t`` as ``by_key`` gives it)."""
    label_of = {shown: label for label, shown in NAMES.items()}
    t = {key: {label_of.get(first, first): row for first, row in rows.items()} for key, rows in t.items()}
    levels = [lv for lv in LEVELS if lv in results["mse"]["va"]]
    labels = [lb for lb in results["mse"] if results["methods"][lb]["method"] != "va" or lb in ("va", "va-tuned", "va-fixed")]
    assert sorted(t["accuracy"]) == sorted(labels) and next(iter(t["accuracy"])) == "va"
    for label, row in t["accuracy"].items():
        for lv in levels:
            close_mean_std(row[f"MSE {lv}"], results["mse"][label][lv])
            close(row[f"unadapted {lv}"], results["mse_prior"][label][lv]["mean"])
        assert int(row["n"]) == results["mse"][label]["all"]["n"]
    assert set(t["paired"]) == set(results["paired_vs_va"])
    for label, row in t["paired"].items():
        for lv in levels:
            d = results["paired_vs_va"][label][lv]
            mean, lo, hi = re.fullmatch(r"(\S+) \[(\S+), (\S+)\]", row[lv]).groups()
            close(mean, d["mean"]), close(lo, d["ci95"][0]), close(hi, d["ci95"][1])
    for label, row in t["loss"].items():
        for lv in levels:
            close_mean_std(row[lv], results["loss"][label][lv])
    assert set(t["adaptation"]) == set(results["adapt_s"])
    for label, row in t["adaptation"].items():
        close_mean_std(row["adaptation wall s"], results["adapt_s"][label])
        close(row["steps kept"], results["adapt_steps"][label]["mean"])
        close(row["steps computed"], results["adapt_steps_run"][label]["mean"])
    for label, row in t["one_step"].items():  # the high level, as in the paper's Fig. 3
        want = results["mse_per_dof_one_step"][label]["high"]
        for dof, v in zip(DOFS, want):
            close(row[dof], v)
        close(row["mean"], float(np.mean(want)))
    steps = [s for s in (1, 8, 16, 32, 64) if s <= results["protocol"]["max_horizon"]]
    for label, row in t["error_vs_step"].items():
        curve = results["error_vs_step"][label]["high"]
        assert [h for h in row if h.startswith("position")] == [f"position {s} [m]" for s in steps]
        for s in steps:
            close(row[f"position {s} [m]"], curve["pos_err_m"]["mean"][s - 1])
            close(row[f"angle {s} [rad]"], curve["ang_err_rad"]["mean"][s - 1])
    assert set(t["ablation"]) == set(results["ablation"])
    for label, row in t["ablation"].items():
        for lv in levels:
            close_mean_std(row[lv], results["ablation"][label][lv])
    for label, row in t["examples_sweep"].items():
        for m, v in results["examples_sweep"][label]["all"].items():
            close(row[f"M = {m}" if int(m) else "whole episode"], v)
    for w in results["worlds"]:
        row = t["worlds"][w["name"]]
        assert (row["level"], row["kind"], int(row["queries"])) == (w["level"], w["kind"], w["queries"])
    for name, reason in results["skipped_worlds"].items():
        assert t["worlds"][name]["queries"] == "–"
    assert {lb: row["seeds"] for lb, row in t["seeds"].items()} == {lb: ", ".join(s)
                                                                     for lb, s in results["seeds"].items()}
    assert all(row["results label"] == lb for lb, row in t["seeds"].items())
    assert t["protocol"]["examples"]["value"] == str(results["protocol"]["examples"])
    assert t["protocol"]["version torch"]["value"] == results["versions"]["torch"]
    close(t["protocol"]["evaluate wall s"]["value"], results["wall_s"])
    ex = results["execution"]
    assert t["protocol"]["evaluate workers x torch threads"]["value"] == f"{ex['workers']} x {ex['torch_threads']}"
    assert t["protocol"]["runs evaluated / reused"]["value"] == f"{ex['runs_evaluated']} / {ex['runs_reused']}"


PROBE = {"schema": "vertiadaptor.embed.probe/1", "samples": {"train": 300, "unseen": 200},
         "probes": {"semantic_class": {"accuracy": 0.4053, "accuracy_seen_labels": 0.7424, "ceiling": 0.546,
                                       "majority_accuracy": 0.0, "balanced_accuracy": 0.5521, "train_accuracy": 0.987,
                                       "per_class": {"dirt": {"train": 80, "unseen": 68, "accuracy": 1.0},
                                                     "grass": {"train": 0, "unseen": 494, "accuracy": 0.0},
                                                     "clay": {"train": 322, "unseen": 0, "accuracy": None}}},
                    "semantic_hardness": {"skipped": "no deformable samples"},
                    "elevation_class": {"accuracy": 0.25, "accuracy_seen_labels": 0.4, "ceiling": 0.546,
                                        "majority_accuracy": 0.0, "balanced_accuracy": 0.3, "train_accuracy": 0.6}},
         "reconstruction": {"units": "normalised", "unseen": {
             "elevation": {"dirt": {"n": 68, "mse": 0.002245, "mse_rel": 0.1128}},
             "semantic": {"dirt": {"n": 68, "mse": 0.007551, "mse_rel": 0.8588}}}}}


def _trial(level, method, success, time_s, roll, pitch) -> dict:
    """A trial record as `vertiadaptor navigate` writes it (the keys its table reads)."""
    return {"level": level, "method": method, "success": success, "failure": None if success else "timeout",
            "time_s": time_s, "plan_ms": {"mean": 40.0, "steps": 100},
            "abs_roll_rad": {"mean": roll, "std": 0.01, "n": 100}, "abs_pitch_rad": {"mean": pitch, "std": 0.02, "n": 100}}


TRIALS = [_trial("low", "VA*", True, 30.0, 0.05, 0.1), _trial("low", "VA*", True, 34.0, 0.07, 0.1),
          _trial("low", "MAML*", False, 60.0, 0.09, 0.2), _trial("high", "VA*", True, 41.0, 0.2, 0.3)]


def write_png(path, size=(64, 48)) -> None:
    Image.new("RGB", size, (200, 100, 50)).save(path)


@pytest.fixture(scope="module")
def reported(tmp_path_factory, results_factory) -> tuple:
    """(directory, summary line, results) of one report on a hand-made results file with the embedding check, its
    figure and navigation results beside it."""
    directory = tmp_path_factory.mktemp("reported")
    results = results_factory()
    (directory / "results.json").write_text(json.dumps(results))
    (directory / "probe.json").write_text(json.dumps(PROBE))
    (directory / "navigation.json").write_text(json.dumps({**navigate_table.navigation_summary(TRIALS),
                                                           "trials": TRIALS}))
    (directory / "figures").mkdir()
    write_png(directory / "figures" / "paths-high-mixed-0002.png")
    write_png(directory / "embeddings.png")
    compare = []
    for label, compared in COMPARED.items():
        (directory / label).mkdir()
        (directory / label / "results.json").write_text(json.dumps(compared(results_factory)))
        compare.append(f"{label}={directory / label}")
    return directory, report(directory, "--compare", *compare), results


def _same_drive(make) -> dict:
    """A same-drive evaluation on predicted terrain, written before the per-DoF keys existed."""
    r = {k: v for k, v in make(2).items() if k not in ("mse_per_dof", "mse_per_dof_prior")}
    r["protocol"] |= {"protocol": "same-drive", "score_seconds": 42.2, "terrain_at": "predicted"}
    return r


def _target(make) -> dict:
    """Another robot's evaluation: other seeds' numbers, three times the per-DoF errors."""
    r = make(1)
    r["mse_per_dof"] = {lb: {lv: [3 * v for v in dofs] for lv, dofs in by_level.items()}
                        for lb, by_level in r["mse_per_dof"].items()}
    return r


COMPARED = {"target": _target, "same-drive": _same_drive}
"""the evaluations the module's report compares with its own (``--compare NAME=DIR``)"""


def test_every_table_number_equals_the_results_file(reported):
    directory, summary, results = reported
    t = by_key(summary, (directory / "report.md").read_text())
    assert list(t["accuracy"]) == ["VA", "VA (tuned)", "MLP (paper)", "MLP (tuned)", "bicycle"]
    check_tables(t, results)
    header, rows = md_tables((directory / "report.md").read_text())[summary["tables"].index("worlds")]
    assert rows[-1][0] == "medium-mixed-0001ᵃ" and notes_after((directory / "report.md").read_text(),
                                                                "Test worlds") == [
        "ᵃ Skipped: no episode with 281 usable transitions."]
    assert summary["figures"] == ["one_step", "error_vs_step", "trajectories", "examples_sweep", "embeddings",
                                  "navigation-paths-high-mixed-0002"]


def test_the_per_dof_table_shows_every_label_adapted_and_unadapted(reported):
    directory, summary, results = reported
    md = (directory / "report.md").read_text()
    header, rows = dict(zip(summary["tables"], md_tables(md)))["per_dof"]
    assert header == ["method", "x [m²]", "y [m²]", "z [m²]", "roll [rad²]", "pitch [rad²]", "yaw [rad²]",
                      "overall", "n"]
    assert [r[0] for r in rows] == ["VA", "VA, unadapted", "VA (tuned)", "VA (tuned), unadapted", "VA-nosem",
                                    "MLP (paper)", "MLP (paper), unadapted", "MLP (tuned)", "MLP (tuned), unadapted",
                                    "bicycle"]  # VA-nosem's prior equals it, the bicycle has none
    assert rows[0][1:] == ["0.0142", "0.0104", "0.00216", "0.0663", "0.0410", "0.0244", "0.0264", "4"]
    assert rows[1][1:] == ["0.0200", "0.0315", "0.00310", "0.0712", "0.0500", "0.0300", "0.0343", "4"]
    assert rows[5][1:8] == ["0.0166", "0.201", "0.00280", "0.0683", "0.0594", "0.0251", "0.0623"]
    label_of = {f"{shown}{suffix}": lb for lb, shown in NAMES.items() for suffix in ("", ", unadapted")}
    for row in rows:
        key = "mse_per_dof_prior" if row[0].endswith("unadapted") else "mse_per_dof"
        want = results[key][label_of[row[0]]]["all"]
        for cell, v in zip(row[1:7], want):
            close(cell, v)
        close(row[7], sum(want) / 6)
    assert "| VA | **0.0142** | **0.0104** | **0.00216** | 0.0663 |" in md  # lowest adapted per DoF in bold
    note = notes_after(md, "MSE per DoF of 8-step open-loop rollouts (all test worlds)")[0]
    for text in ("x, y, z in m², roll, pitch, yaw in rad²", "first 8 steps (0.8 s)", "Mean over 2 test worlds",
                 "Protocol: other-drive (adapted on the first 281 transitions of one drive, scored on the world's "
                 "other drives), terrain codes read at the logged poses."):
        assert text in note, text


def test_compared_evaluations_get_their_named_tables(reported, results_factory):
    directory, summary, _ = reported
    md = (directory / "report.md").read_text()
    assert summary["tables"][:6] == ["accuracy", "per_dof", "paired", "loss", "per_dof-target", "accuracy-target"]
    assert summary["tables"][6] == "accuracy-same-drive" and "per_dof-same-drive" not in summary["tables"]
    for key, title in (("per_dof-target", "target: MSE per DoF of 8-step open-loop rollouts (all test worlds)"),
                       ("accuracy-target", "target: Accuracy on unseen worlds: MSE of 8-step open-loop rollouts"),
                       ("accuracy-same-drive", "same-drive: Accuracy on unseen worlds: MSE of 8-step open-loop "
                                               "rollouts")):
        assert md.split("### ")[1:][summary["tables"].index(key)].startswith(f"{title}\n"), key
    target, same_drive = _target(results_factory), _same_drive(results_factory)
    t = by_key(summary, md)
    assert list(t["per_dof-target"]["VA"].values())[1:4] == ["0.0427", "0.0313", "0.00647"]
    for label, shown in NAMES.items():
        for cell, v in zip(list(t["per_dof-target"][shown].values())[1:7], target["mse_per_dof"][label]["all"]):
            close(cell, v)
        if label == "va-nosem":  # an ablation: in the per-DoF table, not the accuracy table
            assert shown not in t["accuracy-target"]
            continue
        for lv in ("low", "high", "all"):
            close_mean_std(t["accuracy-target"][shown][f"MSE {lv}"], target["mse"][label][lv])
            close_mean_std(t["accuracy-same-drive"][shown][f"MSE {lv}"], same_drive["mse"][label][lv])
    assert f"**same-drive**: From {directory / 'same-drive' / 'results.json'}: 2 unseen test worlds" in md
    assert ("Protocol: same-drive (each drive adapted on its first 281 transitions and scored from every pose of its "
            "next 42.2 s, or of what it has when it ended earlier), terrain codes read at the predicted poses.") in md


@pytest.mark.parametrize("spec", ["target={d}/nowhere", "2x={d}", "target", "a b={d}", "t={d} t={d}"])
def test_bad_compare_is_one_error_line(spec, results_dir, capsys):
    specs = spec.format(d=results_dir).split(" ") if spec != "a b={d}" else [spec.format(d=results_dir)]
    assert cli.main(["report", str(results_dir), "--compare", *specs]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: "), err
    if "nowhere" in spec:
        assert err == f"error: {results_dir / 'nowhere' / 'results.json'}: missing file\n"
    else:
        assert "--compare" in err, err
    assert not (results_dir / "report.html").exists()


def notes_after(md: str, title: str) -> list[str]:
    """The italic lines (note, then footnotes) between the table titled ``title`` and the next heading."""
    block = md.split(f"### {title}\n", 1)[1].split("\n#", 1)[0]
    return [line[1:-1] for line in block.splitlines() if line.startswith("*") and line.endswith("*")]


def test_methods_have_short_names_and_their_settings_in_footnotes(reported):
    directory, summary, results = reported
    md = (directory / "report.md").read_text()
    tables = dict(zip(summary["tables"], md_tables(md)))
    assert [row[0] for row in tables["accuracy"][1]] == ["VAᵃ", "VA (tuned)ᵇ", "MLP (paper)ᶜ", "MLP (tuned)ᵈ",
                                                         "bicycleᵉ"]
    assert tables["accuracy"][0][0] == "method" and "configuration" not in tables["accuracy"][0]
    notes = notes_after(md, "Accuracy on unseen worlds: MSE of 8-step open-loop rollouts")
    assert notes[1:] == [
        "ᵃ Coefficients from one regularised least-squares solve on the buffer (the paper's adaptation).",
        "ᵇ Tuned on the validation worlds: centre=prior, ridge=100 (seed 0); centre=zero, ridge=0.001 (seed 1).",
        "ᶜ The paper's adaptation settings (docs/evaluation.md).",
        "ᵈ Tuned on the validation worlds: solver=ridge, holdout=0.2 (seed 0).",
        "ᵉ Kinematic bicycle, no learning: speed and steering gains and a speed lag fitted on the buffer."]
    assert tables["tuning"][1] == [["VA (tuned)", "0", "centre=prior, ridge=100", "0.0188", "2"],
                                   ["VA (tuned)", "1", "centre=zero, ridge=0.001", "0.0171", "2"],
                                   ["MLP (tuned)ᵃ", "0", "solver=ridge", "0.0240", "2"]]
    assert notes_after(md, "Tuned settings, chosen on the validation worlds")[1:] == [
        "ᵃ Every candidate: holdout=0.2."]
    for key in ("paired", "loss", "adaptation", "one_step", "error_vs_step", "ablation", "examples_sweep"):
        assert {row[0] for row in tables[key][1]} <= set(NAMES.values()), key
    for header, rows in tables.values():
        for cell in (c for row in rows for c in row):
            assert not re.search(r"\w\(\w+=|[{}]", cell), cell  # no config reprs or dicts
    lowest, va, best = re.search(r"Lowest MSE over all test worlds: bicycle (\S+); VA (\S+); best baseline "
                                 r"MLP \(paper\) (\S+)\.", md).groups()
    mse_all = {lb: v["all"]["mean"] for lb, v in results["mse"].items()}
    assert min(mse_all, key=mse_all.get) == "bicycle" and mse_all["mlp"] < mse_all["mlp-tuned"]
    close(lowest, mse_all["bicycle"]), close(va, mse_all["va"]), close(best, mse_all["mlp"])


def sig_digits(number: str) -> int:
    return len(number.lstrip("+-").replace(".", "").lstrip("0")) or 1


def test_every_column_has_one_number_format(reported):
    """Each column's numbers are all integers, all fixed-point with 3 significant digits on each cell's largest
    number (its spread and interval at the same decimals), or all scientific with 3 significant digits."""
    directory, summary, _ = reported
    checked = 0
    for key, (header, rows) in zip(summary["tables"], md_tables((directory / "report.md").read_text())):
        for i, name in enumerate(header):
            cells = [m for m in (NUMERIC_CELL.fullmatch(row[i]) for row in rows) if m and m[1] != "–"]
            numbers = [n for m in cells for n in m.groups() if n not in (None, "–")]
            if not numbers or all(re.fullmatch(r"[+-]?\d+", n) for n in numbers):
                continue
            scientific = [bool(re.fullmatch(r"[+-]?\d\.\d\de[+-]\d\d", n)) for n in numbers]
            assert all(scientific) or not any(scientific), (key, name, numbers)
            for m in cells:
                shown = [n for n in m.groups() if n not in (None, "–")]
                if all(scientific):
                    continue
                assert len({len(n.partition(".")[2]) for n in shown}) == 1, (key, name, shown)
                largest = max(shown, key=lambda n: abs(float(n)))
                whole = "." not in largest and abs(float(largest)) >= 100  # 3 or more digits, no decimals
                assert sig_digits(largest) == 3 or largest == "0" or whole, (key, name, shown)
                checked += 1
    assert checked > 100


def test_the_embedding_check_and_navigation_are_tabled(reported):
    directory, summary, _ = reported
    t = by_key(summary, (directory / "report.md").read_text())
    sem, p = t["probe"]["semantic code -> class under the vehicle"], PROBE["probes"]["semantic_class"]
    for header, key in (("accuracy", "accuracy"), ("ceiling", "ceiling"), ("majority", "majority_accuracy"),
                        ("balanced", "balanced_accuracy"), ("accuracy, classes seen in training",
                                                            "accuracy_seen_labels")):
        close(sem[header], p[key])
    assert t["probe"]["semantic code -> hardness (mud, sand, snow)"]["accuracy"] == "–"
    md = (directory / "report.md").read_text()
    assert notes_after(md, "Embedding quality: linear probes on unseen worlds")[1:] == [
        "ᵃ Skipped: no deformable samples."]
    assert t["probe_per_class"]["clay"]["accuracy"] == "–" and t["probe_per_class"]["dirt"]["unseen samples"] == "68"
    close(t["reconstruction"]["dirt"]["semantic MSE / var"], 0.8588)
    close(t["reconstruction"]["dirt"]["elevation MSE"], 0.002245)
    assert (directory / "figures" / "embeddings.png").read_bytes() == (directory / "embeddings.png").read_bytes()
    header, rows = md_tables((directory / "report.md").read_text())[summary["tables"].index("navigation")]
    assert header == ["level", "metric", "VA*", "MAML*"]
    low = {r[1]: dict(zip(header[2:], r[2:])) for r in rows[:rows.index(next(r for r in rows if r[0] == "high"))]}
    assert low["success [95 % CI, %]"] == {"VA*": "2/2 [34, 100]", "MAML*": "0/1 [0.0, 79.3]"}
    close_mean_std(low["time [s]"]["VA*"], {"mean": 32.0, "std": float(np.std([30, 34], ddof=1)), "n": 2})
    close_mean_std(low["roll [°]"]["VA*"], {"mean": math.degrees(0.06), "std": math.degrees(0.01 * math.sqrt(2)),
                                           "n": 2})
    close_mean_std(low["roll, every step [°]"]["VA*"], {"mean": math.degrees(0.06),
                                                       "std": math.degrees(math.sqrt(0.01 ** 2 + 0.01 ** 2)), "n": 200})
    close(low["planning [ms/step]"]["VA*"], 40.0)
    assert low["failures"] == {"VA*": "none", "MAML*": "timeout 1"}


class Page(html.parser.HTMLParser):
    """Every tag with its attributes; the cell texts of every table by data-key."""

    def __init__(self):
        super().__init__()
        self.tags, self.tables, self._table, self._row, self._cell = [], {}, None, None, None

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))
        if tag == "table":
            self._table = self.tables.setdefault(dict(attrs)["data-key"], [])
        elif tag == "tr":
            self._row = []
        elif tag in ("td", "th"):
            self._cell = ""

    def handle_endtag(self, tag):
        if tag in ("td", "th"):
            self._row.append(self._cell.strip())
            self._cell = None
        elif tag == "tr":
            self._table.append(self._row)

    def handle_data(self, data):
        if self._cell is not None:
            self._cell += data


def test_the_html_is_self_contained_and_shows_the_markdown_tables_and_figures(reported):
    directory, summary, _ = reported
    page = Page()
    page.feed((directory / "report.html").read_text())
    for tag, attrs in page.tags:
        for name in ("src", "href", "srcset", "data", "poster", "action"):
            assert name not in attrs or attrs[name].startswith("data:"), (tag, attrs)
        assert tag not in ("link", "script", "iframe", "object", "embed", "base"), tag
    assert list(page.tables) == summary["tables"] and {"per_dof", "per_dof-target"} <= set(page.tables)
    assert "<caption>target: MSE per DoF of 8-step open-loop rollouts (all test worlds)</caption>" in (
        directory / "report.html").read_text()
    for (header, rows), cells in zip(md_tables((directory / "report.md").read_text()), page.tables.values()):
        assert cells == [header, *rows]
    images = [a for tag, a in page.tags if tag == "img"]
    assert len(images) == len(summary["figures"])
    for key, img in zip(summary["figures"], images):
        png = base64.b64decode(img["src"].removeprefix("data:image/png;base64,"))
        assert png == (directory / "figures" / f"{key}.png").read_bytes()
        assert Image.open(io.BytesIO(png)).size[0] > (300 if key in ("one_step", "error_vs_step", "trajectories",
                                                                     "examples_sweep") else 0)


def test_results_without_the_optional_sections_still_give_a_report(results_dir, results):
    for key in ("trajectories", "examples_sweep", "tuning", "paired_vs_va", "loss", "wall_s", "ablation",
                "error_vs_step", "mse_per_dof_one_step", "adapt_s", "mse_per_dof", "mse_per_dof_prior"):
        results.pop(key)
    (results_dir / "results.json").write_text(json.dumps(results))
    (results_dir / "navigation.json").write_text(json.dumps({"trials": "none yet"}))
    summary = report(results_dir, "--out", str(results_dir / "elsewhere"))
    assert summary["tables"] == ["accuracy", "protocol", "worlds", "seeds"] and summary["figures"] == []
    md = (results_dir / "elsewhere" / "report.md").read_text()
    assert "no `trajectories` section" in md and "## Adaptation buffer size" not in md and "## Ablation" not in md
    assert "navigation.json holds no per-level table" in md and "No embedding quality check" in md


@pytest.mark.parametrize("case", ["missing", "not json", "schema", "no mse", "mse of lists", "probe missing",
                                  "figure not a png"])
def test_bad_input_is_one_error_line_naming_the_file(case, results_dir, results, capsys):
    path = results_dir / "results.json"
    extra = []
    if case == "missing":
        path.unlink()
    elif case == "not json":
        path.write_text("{not json")
    elif case == "schema":
        path.write_text(json.dumps({**results, "schema": "vertiadaptor.results/0"}))
    elif case == "no mse":
        path.write_text(json.dumps({k: v for k, v in results.items() if k != "mse"}))
    elif case == "mse of lists":
        path.write_text(json.dumps({**results, "mse": {"va": [1, 2]}}))
    elif case == "probe missing":
        path, extra = results_dir / "nope.json", ["--probe", str(results_dir / "nope.json")]
    else:
        path = results_dir / "embeddings.png"
        path.write_text("a text file")
    assert cli.main(["report", str(results_dir), *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {path}: ") and err.count("\n") == 1, err
    assert not (results_dir / "report.html").exists()


def test_the_prior_table_marks_the_holm_survivors_and_counts_the_intervals(results):
    """Adapted minus prior per model from results.json, '*' where Holm's correction keeps the difference, the
    family's size in the note; a file without the table gives none."""
    from vertiadaptor.evaluate.statistics import holm
    from vertiadaptor.report.tables import prior_table

    levels = [lv for lv in LEVELS if lv in results["mse"]["va"]]
    results["paired_vs_prior"] = {
        "va": {lv: {"mean": -0.004, "ci95": [-0.006, -0.002], "n": 6, "p": 0.001} for lv in levels},
        "mlp": {lv: {"mean": 0.001, "ci95": [-0.002, 0.004], "n": 6, "p": 0.4} for lv in levels}}
    results["intervals"] = {"paired_vs_prior": holm(d for by in results["paired_vs_prior"].values()
                                                    for d in by.values())}
    t = prior_table(results)
    rows = {row[0]: row for row in t.rows}
    assert t.key == "adapted_vs_prior" and set(rows) == {NAMES["va"], NAMES["mlp"]}
    assert all(cell.endswith("*") for cell in rows[NAMES["va"]][1:-1])
    assert not any(cell.endswith("*") for cell in rows[NAMES["mlp"]][1:-1])
    n = 2 * len(levels)
    assert f"The table holds {n} intervals; * marks the {len(levels)} whose difference survives Holm" in t.note
    del results["paired_vs_prior"]
    assert prior_table(results) is None


def test_the_history_table_shows_each_hist_label_against_its_vel_counterpart(results):
    from vertiadaptor.evaluate.statistics import holm
    from vertiadaptor.report.tables import history_table

    assert history_table(results) is None  # no -hist label: no table
    levels = [lv for lv in LEVELS if lv in results["mse"]["va"]]
    results["paired_vs_vel"] = {"va-hist": {lv: {"mean": -0.003, "ci95": [-0.005, -0.001], "n": 6, "p": 0.002}
                                            for lv in levels}}
    results["intervals"] = {"paired_vs_vel": holm(d for by in results["paired_vs_vel"].values() for d in by.values())}
    t = history_table(results)
    assert t.key == "paired_history" and len(t.rows) == 1 and t.rows[0][1].startswith("-0.0030")
    assert f"The table holds {len(levels)} interval" in t.note and "-hist minus -vel" in t.title


def test_the_paired_table_names_the_va_each_method_is_paired_against(results):
    from vertiadaptor.report.labels import name
    from vertiadaptor.report.tables import paired_table

    labels = list(results["paired_vs_va"])
    results["paired_vs_va_anchor"] = {lb: "va" for lb in labels}
    results["paired_vs_va_anchor"][labels[0]] = "va-hist"
    note = paired_table(results).note
    rest = ", ".join(name(results, lb) for lb in labels[1:])
    assert f"{name(results, labels[0])} against {name(results, 'va-hist')}; {rest} against VA." in note, note


def test_the_summary_says_whether_the_lead_is_clear_and_which_models_beat_their_prior(results_dir, results):
    results["worlds"] = results["worlds"][:1]
    lowest = min(results["mse"], key=lambda lb: results["mse"][lb]["all"]["mean"])
    assert lowest != "va"
    results["paired_vs_va"][lowest]["all"] = {"mean": -0.004, "ci95": [-0.006, -0.002], "n": 3, "holm": False}
    results["paired_vs_prior"] = {"va": {"all": {"mean": 0.003, "ci95": [-0.001, 0.007], "n": 3}},
                                  "maml-tuned": {"all": {"mean": -0.002, "ci95": [-0.003, -0.001], "n": 3}}}
    (results_dir / "results.json").write_text(json.dumps(results))
    report(results_dir)
    summary = (results_dir / "report.md").read_text().split("## Summary", 1)[1].split("##", 1)[0]
    assert "1 unseen test world (" in summary and "test worlds (" not in summary
    assert "Against VA it is -0.00400 [-0.00600, -0.00200] (paired 95% interval over worlds): clear of zero, not after " \
           "Holm's correction." in summary
    assert "Adaptation beat its own prior (interval below zero) for MAML (tuned); the adapted model was worse than " \
           "its prior on average for VA." in summary


def test_the_tuning_table_shows_the_chosen_rls_forgetting():
    """Under streaming the tuned VA's forgetting factor is chosen on validation too: the table says which."""
    from vertiadaptor.report.tables import tuning_table

    entry = {"overrides": {"rule": "fixed"}, "table": [{"overrides": {"rule": "fixed"}, "mse": 0.02},
                                                       {"overrides": {"rule": "cv"}, "mse": 0.03}],
             "stream_forgetting": {"choice": 0.95, "table": []}}
    got = tuning_table({"tuning": {"va-hist-tuned": {"0": entry}}, "methods": {}})
    assert got is not None
    assert [row[2] for row in got.rows] == ["rule=fixed, rls forgetting=0.95"]
