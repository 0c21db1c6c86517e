"""CLI: ``vertiadaptor evaluate`` (accuracy of a trained run on held-out worlds)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..cli import Command, OutputOptions
from .accuracy import evaluate_run


@dataclass
class EvaluateCommand(OutputOptions):
    """Adapt on examples and roll out queries on a split's worlds, per elevation level;
    reports adapted and unadapted-prior errors."""

    run: Path
    """run directory of `vertiadaptor train`"""
    data: Path
    """dataset store"""
    split: str = "test"
    embeddings: str = "auto"
    """embedding cache key, auto or none (must match what the run was trained with)"""
    batches: int = 20
    seed: int = 1234


def run_evaluate(cmd: EvaluateCommand) -> dict:
    return evaluate_run(cmd.run, cmd.data, cmd.split, cmd.embeddings, cmd.batches, cmd.seed)


COMMANDS = {"evaluate": Command(EvaluateCommand, run_evaluate, "accuracy of a trained run on held-out worlds")}
