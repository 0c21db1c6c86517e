"""``vertiadaptor adapt``: a trained run of any method adapted on a window of a dataset episode (a single-command
group), written as an ADAPTED folder (``api.py``: ``adapted.safetensors`` + ``adapted.json``)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from .. import validate
from ..commandline import Command, OutputOptions
from ..files import check_output_path
from . import api


@dataclasses.dataclass(kw_only=True)
class AdaptCommand(OutputOptions):
    """Adapt a run on a window of one episode of a dataset store (cut as evaluation cuts its buffer, with the
    store's cached codes under the run's embedding key) and write OUT/adapted.safetensors + adapted.json."""

    run: Path
    """run directory of `vertiadaptor train` (any method)"""
    data: Path
    """dataset store holding the episode (e.g. from `vertiadaptor dataset import-rosbag`)"""
    episode: str
    """episode id (`vertiadaptor dataset info` lists them)"""
    out: Path
    """the ADAPTED folder to write"""
    start_s: float = 0.0
    """start of the window in the episode, s (steps of 0.1 s)"""
    seconds: float = 28.1
    """length of the window, s (the paper's 28.1 s buffer = 281 transitions)"""
    device: str = "cpu"
    """cpu, cuda, cuda:N or auto"""

    def __post_init__(self):
        validate.number(self.start_s, "--start-s", at_least=0)
        validate.number(self.seconds, "--seconds", above=0)


def run_adapt(cmd: AdaptCommand) -> dict:
    check_output_path(cmd.out)
    run = api.load(cmd.run, cmd.device)
    _, record = api.adapt_episode(run, cmd.data, cmd.episode, cmd.start_s, cmd.seconds, cmd.out)
    return {"out": str(cmd.out), "method": record["method"], "episode": record["episode"],
            **record["window"], "adapt_steps": record["adapt_steps"], "adapt_wall_s": round(record["adapt_wall_s"], 4)}


COMMANDS = {"adapt": Command(AdaptCommand, run_adapt, "adapt a trained run on a window of a dataset episode")}
