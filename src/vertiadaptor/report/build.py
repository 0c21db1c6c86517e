"""Assemble the report from its inputs and write DIR/report.md, DIR/report.html and DIR/figures/*.png."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Mapping

from ..errors import InputError
from ..files import atomic_write, write_text
from . import ceiling_tables, embedding_tables, figures, navigation_tables, tables
from .document import Figure, Paragraph, Section, Table
from .labels import name
from .numbers import format_value
from .inputs import Compared, ReportInputs, load_inputs
from .render import to_html, to_markdown

TITLE = "VertiAdaptor: evaluation report"
MALFORMED = (KeyError, TypeError, ValueError, IndexError, AttributeError)
"""what building a table from a results file of the wrong shape raises"""


def _blocks(*items) -> list:
    """The items that exist (tables and figures a results file cannot give are None)."""
    return [b for b in items if b is not None]


def _figure(key: str, caption: str, png: bytes | None) -> Figure | None:
    return None if png is None else Figure(key, caption, png)


def _plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


def _summary(results: dict, path: Path) -> Paragraph:
    per_level = {}
    for w in results["worlds"]:
        per_level[w.get("level", "?")] = per_level.get(w.get("level", "?"), 0) + 1
    worlds = ", ".join(f"{n} {lv}" for lv, n in per_level.items())
    text = (f"From {path}: {_plural(len(results['worlds']), 'unseen test world')} ({worlds}), "
            f"{_plural(len(results['methods']), 'method')}, split {results.get('split', '?')!r}.")
    mse_all = {lb: v["all"]["mean"] for lb, v in results["mse"].items() if "all" in v}
    if mse_all:
        lowest = min(mse_all, key=mse_all.get)
        text += f" Lowest MSE over all test worlds: {name(results, lowest)} {format_value(mse_all[lowest])}"
        best = tables.best_baseline(results)
        if "va" in mse_all and best in mse_all:
            text += (f"; VA {format_value(mse_all['va'])}; best baseline {name(results, best)} "
                     f"{format_value(mse_all[best])}")
        text += "." + _lead(results, lowest) + _against_priors(results)
    return Paragraph(f"{text} Protocol: {tables.protocol_text(results)}.{_tuning_source(results)}")


def _interval(d: dict) -> str:
    return f"{format_value(d['mean'])} [{format_value(d['ci95'][0])}, {format_value(d['ci95'][1])}]"


def _lead(results: dict, lowest: str) -> str:
    """Whether the lowest MSE is ahead of its VA (the one with the same input, ``paired_vs_va_anchor``) by more
    than its paired interval (the package's, over worlds)."""
    d = (results.get("paired_vs_va") or {}).get(lowest, {}).get("all")
    if lowest == "va" or d is None or d.get("ci95", [None])[0] is None:
        return ""
    clear = d["ci95"][1] < 0
    anchor = (results.get("paired_vs_va_anchor") or {}).get(lowest, "va")
    return (f" Against {name(results, anchor)} it is {_interval(d)} (paired 95% interval over worlds): "
            + ("clear of zero" + (", and it survives Holm's correction." if d.get("holm") else
                                  ", not after Holm's correction.") if clear else "not clear of zero."))


def _against_priors(results: dict) -> str:
    """Which adapted models beat their own prior (adapted minus prior, upper bound below zero) and which were
    worse than it (mean above zero)."""
    paired = results.get("paired_vs_prior") or {}
    whole = {lb: by_level["all"] for lb, by_level in paired.items() if "all" in by_level}
    if not whole:
        return ""
    helped = [name(results, lb) for lb, d in whole.items() if d.get("ci95", [None, None])[1] is not None
              and d["ci95"][1] < 0]
    worse = [name(results, lb) for lb, d in whole.items() if d["mean"] > 0]
    text = f" Adaptation beat its own prior (interval below zero) for {', '.join(helped) if helped else 'no model'}"
    text += f"; the adapted model was worse than its prior on average for {', '.join(worse)}." if worse else "."
    return text


def _tuning_source(results: dict) -> str:
    """Where the tuned settings came from (``tuning_source``), as a sentence; empty when the file does not say."""
    source = results.get("tuning_source") or {}
    if source.get("from") == "results":
        return f" Tuned settings: those chosen by the evaluation of {source.get('path')}."
    if source.get("from") == "validation":
        return f" Tuned settings: chosen on the {source.get('split')!r} worlds of {source.get('data')}."
    return ""


def _renamed(block: Table | None, compared: Compared) -> Table | None:
    """A table of a compared evaluation: its key and title name the comparison."""
    if block is None:
        return None
    return dataclasses.replace(block, key=f"{block.key}-{compared.name}", title=f"{compared.name}: {block.title}")


def _compared_section(inputs: ReportInputs) -> Section | None:
    """Per compared evaluation (``--compare``), its summary, its MSE per DoF and its MSE per level."""
    blocks: list = []
    for c in inputs.compared:
        try:
            blocks += [Paragraph(f"**{c.name}**: {_summary(c.results, c.results_path).text}"),
                       *_blocks(_renamed(tables.per_dof_table(c.results), c),
                                _renamed(tables.accuracy_table(c.results), c))]
        except MALFORMED as e:
            raise InputError(f"malformed results: {type(e).__name__}: {e}", c.results_path) from e
        if c.ceiling is not None:
            blocks += _ceiling(c.ceiling, c.ceiling_path, f"-{c.name}", f"{c.name}: ")
    return Section("Compared evaluations", blocks) if blocks else None


def _ceiling(ceiling: dict, path: Path, suffix: str = "", title_prefix: str = "") -> list[Table]:
    """The ceiling tables of ``path`` (keys ``ceiling``, ``ceiling_dof`` and ``coefficient_spread``, then
    ``suffix``); a file of the wrong shape is one error naming it."""
    try:
        return _blocks(ceiling_tables.ceiling_table(ceiling, f"ceiling{suffix}", title_prefix),
                       ceiling_tables.ceiling_dof_table(ceiling, f"ceiling_dof{suffix}", title_prefix),
                       ceiling_tables.coefficient_spread_table(ceiling, f"coefficient_spread{suffix}", title_prefix))
    except MALFORMED as e:
        raise InputError(f"malformed ceiling: {type(e).__name__}: {e}", path) from e


def _trajectory_section(results: dict) -> Section:
    png = figures.trajectories(results)
    if png is None:
        return Section("Predicted trajectories", [Paragraph("This results file has no `trajectories` section "
                                                            "(written by `vertiadaptor evaluate` since it was added).")])
    traj = results["trajectories"]
    shown = [name(results, lb) for lb in ("va", tables.best_baseline(results))
             if lb in traj.get("predicted", {})]
    caption = (f"Open-loop predictions of {' and '.join(shown) or 'no method'} against the ground truth from one "
               f"query of {traj.get('world', '?')} (the longest-driving query of the highest level), drawn on its "
               "height map (hillshade) at the prediction horizons shown.")
    return Section("Predicted trajectories", [Figure("trajectories", caption, png)])


def _embedding_section(inputs: ReportInputs) -> Section:
    blocks: list = []
    if inputs.probe is not None:
        blocks += [Paragraph(f"From {inputs.probe_path}."), embedding_tables.probe_table(inputs.probe),
                   *_blocks(embedding_tables.probe_class_table(inputs.probe),
                            embedding_tables.reconstruction_table(inputs.probe))]
    if inputs.embed_figure is not None:
        blocks.append(Figure("embeddings", f"Patches and their SWAE reconstructions ({inputs.embed_figure.name}, "
                                           "vertiadaptor embed show).", inputs.embed_figure.read_bytes()))
    return Section("Embedding quality", blocks or [Paragraph(
        "No embedding quality check given (probe.json from `vertiadaptor embed probe --out`, or --probe).")])


def _navigation_section(inputs: ReportInputs) -> Section:
    if inputs.navigation is None:
        return Section("Navigation", [Paragraph("No navigation.json given (`vertiadaptor navigate`).")])
    shown = navigation_tables.navigation_tables(inputs.navigation) or [
        Paragraph("navigation.json holds no per-level table or trials the report can read.")]
    drawn = [Figure(f"navigation-{png.stem}", f"{png.name} (vertiadaptor navigate).", png.read_bytes())
                for png in inputs.navigation_figures]
    return Section("Navigation", [Paragraph(f"From {inputs.navigation_path}."), *shown, *drawn])


def build_sections(inputs: ReportInputs) -> list[Section]:
    """Every section of the report (module docstrings of tables.py and figures.py say what each shows)."""
    r = inputs.results
    level = tables.figure_level(r)
    return [
        Section("Summary", [_summary(r, inputs.results_path)]),
        Section("Accuracy", _blocks(tables.accuracy_table(r), tables.per_dof_table(r), tables.paired_table(r),
                                    tables.rls_table(r), tables.history_table(r), tables.prior_table(r), tables.loss_table(r))),
        *_blocks(_compared_section(inputs)),
        Section("Adaptation time and steps", _blocks(tables.adaptation_table(r), tables.tuning_table(r))),
        *([Section("Adaptation ceiling", [Paragraph(f"From {inputs.ceiling_path}."),
                                          *_ceiling(inputs.ceiling, inputs.ceiling_path)])]
          if inputs.ceiling is not None else []),
        Section("One-step error and error growth", _blocks(
            tables.one_step_table(r),
            _figure("one_step", f"One-step RMSE per DoF, {level} level (the paper's Fig. 3 left).",
                    figures.one_step_bars(r)),
            tables.error_vs_step_table(r),
            _figure("error_vs_step", f"Position and angle error vs prediction step, {level} level: mean over "
                                     "seeds × worlds, bands ± one std (Fig. 3 middle and right).",
                    figures.error_vs_step(r)))),
        _trajectory_section(r),
        *[Section(title, blocks) for title, blocks in (
            ("Ablation", _blocks(tables.ablation_table(r))),
            ("Adaptation buffer size", _blocks(tables.sweep_table(r), _figure(
                "examples_sweep", "MSE over all test worlds vs the adaptation buffer size.",
                figures.examples_sweep(r))))) if blocks],
        _embedding_section(inputs),
        _navigation_section(inputs),
        Section("Protocol and provenance", [tables.protocol_table(r), tables.worlds_table(r), tables.seeds_table(r)]),
    ]


def write_report(directory: Path, out: Path | None = None, navigation: Path | None = None,
                 probe: Path | None = None, embed_figure: Path | None = None,
                 compare: Mapping[str, Path] | None = None) -> dict:
    """Write ``report.md``, ``report.html`` and ``figures/*.png`` into ``out`` (default ``directory``), with the
    evaluations of ``compare`` (name -> DIR) beside the main one; returns the paths, the tables and figures
    written and the wall time."""
    started = time.perf_counter()
    inputs = load_inputs(Path(directory), navigation, probe, embed_figure, compare)
    try:
        sections = build_sections(inputs)
    except MALFORMED as e:
        raise InputError(f"malformed results: {type(e).__name__}: {e}", inputs.results_path) from e
    out = Path(out or directory)
    blocks = [b for s in sections for b in s.blocks]
    for fig in (b for b in blocks if isinstance(b, Figure)):
        atomic_write(out / "figures" / f"{fig.key}.png", lambda tmp, png=fig.png: Path(tmp).write_bytes(png))
    wall_s = time.perf_counter() - started
    sections[-1].blocks.append(Paragraph(f"Report written in {wall_s:.1f} s."))
    write_text(out / "report.md", to_markdown(TITLE, sections))
    write_text(out / "report.html", to_html(TITLE, sections))
    return {"report_md": str(out / "report.md"), "report_html": str(out / "report.html"),
            "tables": [b.key for b in blocks if isinstance(b, Table)],
            "figures": [b.key for b in blocks if isinstance(b, Figure)], "wall_s": round(wall_s, 3)}
