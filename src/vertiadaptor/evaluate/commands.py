"""CLI: ``vertiadaptor evaluate`` (accuracy of a trained run on held-out worlds)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated

import tyro

from ..cli import Command, OutputOptions
from .accuracy import EvaluateConfig, evaluate_run


@dataclasses.dataclass(kw_only=True)
class EvaluateCommand(OutputOptions):
    """Adapt on examples and roll out queries on a split's worlds, per elevation level;
    reports adapted and unadapted-prior errors."""

    run: Path
    """run directory of `vertiadaptor train`"""
    data: Path
    """dataset store"""
    evaluate: Annotated[EvaluateConfig, tyro.conf.arg(name="")] = dataclasses.field(default_factory=EvaluateConfig)


def run_evaluate(cmd: EvaluateCommand) -> dict:
    return evaluate_run(cmd.run, cmd.data, cmd.evaluate)


COMMANDS = {"evaluate": Command(EvaluateCommand, run_evaluate, "accuracy of a trained run on held-out worlds")}
