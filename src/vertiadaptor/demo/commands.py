"""CLI: ``vertiadaptor demo --preset tiny|demo|study|paper``: every stage end to end at one scale, resumable
stage by stage (presets.py: the scales, stages.py: what each stage runs, pipeline.py: how they run)."""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path
from typing import Annotated, Literal

import tyro

from ..commandline import Command, OutputOptions
from ..errors import ConfigError, InputError
from ..worlds.verti_bench import PACKAGED
from .pipeline import run_stages
from .presets import PRESETS
from .stages import PresetStages

PresetName = Literal["tiny", "demo", "study", "paper", "transfer", "navigation"]


@dataclasses.dataclass
class DemoCommand(OutputOptions):
    """Every stage (worlds, collect, embed, train every method, evaluate, navigate, report) at one scale,
    resumable stage by stage."""

    preset: PresetName = "demo"
    """tiny (CI), demo (`make demo`), study (the README's result), paper (Table I, for a GPU), transfer (trained on
    a robot family, tested on unseen worlds and on a robot no model was trained on), navigation (the navigation
    benchmark on unseen Verti-Bench worlds, trained on the robot family, driven by the nominal and the target
    robot)"""
    out: Annotated[Path | None, tyro.conf.arg(help_behavior_hint="(default: out/PRESET)")] = None
    """output folder"""
    verti_bench: Annotated[Path | None, tyro.conf.arg(
        help_behavior_hint="(default: the copy packaged with the project, which holds every preset's)")] = None
    """Verti-Bench folder (Worlds/, Configs/Final/) the preset's imported test worlds come from"""
    workers: int = 2
    """collection worker processes"""
    train_workers: int = 2
    """runs (and SWAEs) trained at once, each in its own process with one torch thread"""

    def __post_init__(self):
        if self.workers < 1 or self.train_workers < 1:
            raise ConfigError(f"--workers and --train-workers must be >= 1 (got {self.workers}, {self.train_workers})")


def preset_stages(cmd: DemoCommand) -> PresetStages:
    """The stages of the command's preset in its output folder."""
    if cmd.verti_bench is not None and not cmd.verti_bench.is_dir():
        raise InputError("not a folder (--verti-bench)", cmd.verti_bench)
    return PresetStages(PRESETS[cmd.preset], cmd.out or Path("out") / cmd.preset, cmd.verti_bench or PACKAGED,
                        cmd.workers, cmd.train_workers)


def run_demo(cmd: DemoCommand) -> dict:
    stages = preset_stages(cmd)
    started = time.monotonic()

    def progress(text: str) -> None:
        print(f"== {time.monotonic() - started:7.1f} s  {text}", file=sys.stderr, flush=True)

    done = run_stages(stages.stages(), stages.out / "stages", cmd.train_workers, progress)
    progress(f"report: {stages.report_html}")
    return {"out": str(stages.out), "report": str(stages.report_html),
            "results": str(stages.evaluation / "results.json"),
            "stage_wall_s": {name: r["wall_s"] for name, r in done.items()},
            "stage_cpu_s": {name: r.get("cpu_s") for name, r in done.items()}}


COMMANDS = {"demo": Command(DemoCommand, run_demo, "every stage end to end at one scale, resumable stage by stage")}
