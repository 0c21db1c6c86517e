"""CLI: ``vertiadaptor report DIR`` (results.json -> report.md and a self-contained report.html)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated

import tyro

from ..commandline import Command, OutputOptions, name_equals
from .build import write_report


@dataclasses.dataclass(kw_only=True)
class ReportCommand(OutputOptions):
    """Turn DIR/results.json (vertiadaptor evaluate) into DIR/report.md and a self-contained DIR/report.html
    with figures; adds DIR/navigation.json and DIR/probe.json when present and the evaluations of --compare
    (docs/report.md)."""

    directory: tyro.conf.Positional[Path]
    """directory holding results.json"""
    out: Annotated[Path | None, tyro.conf.arg(help_behavior_hint="(default: DIR)")] = None
    """directory for report.md, report.html and figures/"""
    navigation: Annotated[Path | None, tyro.conf.arg(
        help_behavior_hint="(default: DIR/navigation.json when present)")] = None
    """navigation results"""
    probe: Annotated[Path | None, tyro.conf.arg(help_behavior_hint="(default: DIR/probe.json when present)")] = None
    """embedding quality check, the JSON of `vertiadaptor embed probe --out`"""
    embed_figure: Annotated[Path | None, tyro.conf.arg(
        help_behavior_hint="(default: DIR/embeddings.png when present)")] = None
    """PNG of `vertiadaptor embed show --out` to include"""
    compare: Annotated[dict[str, Path], name_equals(Path)] = dataclasses.field(default_factory=dict)
    """NAME=DIR ...: further evaluations (DIR/results.json) whose per-DoF and per-level MSE tables the report
    shows, their titles starting with NAME"""


def run_report(cmd: ReportCommand) -> dict:
    return write_report(cmd.directory, cmd.out, cmd.navigation, cmd.probe, cmd.embed_figure, cmd.compare)


COMMANDS = {"report": Command(ReportCommand, run_report, "results.json -> report.md and a self-contained report.html")}
