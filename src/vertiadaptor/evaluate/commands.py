"""CLI: ``vertiadaptor evaluate`` (trained runs on unseen worlds -> ``results.json``)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated

import tyro

from ..cli import Command, OutputOptions
from ..files import write_json
from .results import EvaluateConfig, evaluate_runs


@dataclasses.dataclass(kw_only=True)
class EvaluateCommand(OutputOptions):
    """Adapt every run (and the calibrated kinematic bicycle) on each unseen world's buffer, roll out the
    queries of its other episodes, and write DIR/results.json (protocol in docs/evaluation.md)."""

    runs: list[Path]
    """run directories of `vertiadaptor train` (runs of one method and flags with different seeds are seeds)"""
    data: Path
    """dataset store"""
    out: Path
    """directory for results.json"""
    evaluate: Annotated[EvaluateConfig, tyro.conf.arg(name="")] = dataclasses.field(default_factory=EvaluateConfig)


def run_evaluate(cmd: EvaluateCommand) -> dict:
    results = evaluate_runs(cmd.runs, cmd.data, cmd.evaluate)
    write_json(cmd.out / "results.json", results)
    mse = {label: {lv: round(v["mean"], 6) for lv, v in levels.items()} for label, levels in results["mse"].items()}
    return {"results": str(cmd.out / "results.json"), "worlds": len(results["worlds"]),
            "skipped_worlds": len(results["skipped_worlds"]), "mse": mse,
            "adapt_s": {label: round(v["mean"], 4) for label, v in results["adapt_s"].items()}}


COMMANDS = {"evaluate": Command(EvaluateCommand, run_evaluate, "trained runs on unseen worlds: results.json")}
