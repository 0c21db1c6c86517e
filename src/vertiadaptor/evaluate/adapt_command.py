"""``vertiadaptor adapt``: a trained run of any method adapted on a window of a dataset episode (a single-command
group), written as an ADAPTED folder (``models.api``: ``adapted.safetensors`` + ``adapted.json``); in the paper's
adaptation settings, an earlier evaluation's tuned ones (``--tuned-from``, read as ``evaluate --tuned-from`` reads
them) or with VA's ridge set (``--ridge``)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated

import tyro

from .. import validate
from ..commandline import Command, OutputOptions
from ..errors import ConfigError
from ..files import check_output_path
from ..models import api
from ..models.adaptation.settings import VAAdaptation
from .inputs import earlier_adaptation, tuned_settings
from .labels import label_of, seed_of
from .tuning import tuned_adaptation


@dataclasses.dataclass(kw_only=True)
class AdaptCommand(OutputOptions):
    """Adapt a run on a window of one episode of a dataset store (cut as evaluation cuts its buffer, with the
    store's cached codes under the run's embedding key) and write OUT/adapted.safetensors + adapted.json."""

    run: Path
    """run directory of `vertiadaptor train` (any method), or pretrained: the prior shipped with the package"""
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
    tuned_from: Path | None = None
    """results.json of an earlier evaluation: adapt in the settings it chose for this run's label and seed (its
    LABEL-tuned entry) instead of the run's own"""
    ridge: Annotated[float | None, tyro.conf.arg(help_behavior_hint="(default: the run's)")] = None
    """VA's least-squares ridge lambda of the adaptation, its adaptation.ridge (after --tuned-from's settings)"""
    device: str = "cpu"
    """cpu, cuda, cuda:N or auto"""

    def __post_init__(self):
        validate.number(self.start_s, "--start-s", at_least=0)
        validate.number(self.seconds, "--seconds", above=0)
        if self.ridge is not None:
            validate.number(self.ridge, "--ridge", at_least=0)


def adaptation_overrides(cmd: AdaptCommand, run: api.Run) -> dict:
    """The adaptation settings ``--tuned-from`` (checked against the run's config, naming the file and the field)
    and ``--ridge`` (VA's ``adaptation.ridge``) set, by their field names (empty: the run's own)."""
    overrides = {} if cmd.tuned_from is None else earlier_adaptation(
        tuned_settings(cmd.tuned_from), f"{label_of(run)}-tuned", seed_of(run), cmd.tuned_from, run.model.config)[0]
    if cmd.ridge is not None:
        if not isinstance(run.model.config.adaptation, VAAdaptation):
            raise ConfigError(f"--ridge sets VA's least-squares ridge; a {run.method} run has none")
        overrides["ridge"] = cmd.ridge
    return overrides


def run_adapt(cmd: AdaptCommand) -> dict:
    check_output_path(cmd.out)
    run = api.load(cmd.run, cmd.device)
    overrides = adaptation_overrides(cmd, run)
    if overrides:
        run.model = run.model.with_adaptation(tuned_adaptation(run.model.config, overrides))
    _, record = api.adapt_episode(run, cmd.data, cmd.episode, cmd.start_s, cmd.seconds, cmd.out)
    return {"out": str(cmd.out), "method": record["method"], "episode": record["episode"],
            **record["window"], "adaptation": record["adaptation"], "adapt_steps": record["adapt_steps"],
            "adapt_wall_s": round(record["adapt_wall_s"], 4)}


COMMANDS = {"adapt": Command(AdaptCommand, run_adapt, "adapt a trained run on a window of a dataset episode")}
