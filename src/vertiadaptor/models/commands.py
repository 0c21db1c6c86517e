"""``vertiadaptor train``: the models stage's CLI (a single-command group).

``--method`` and ``--preset`` are parsed first (``TrainChoice``): they pick
the model config of the method (its fields are the model flags) and the
preset values that every other flag then overrides.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated, Generic, Literal, TypeVar

import tyro

from ..commandline import Command, LongOptions
from ..dataset.sampler import open_sampler
from ..dataset.synthetic import SyntheticWorlds
from .config import PRESETS, TrainConfig
from .registry import METHODS, get_method
from .training import train

ModelConfig = TypeVar("ModelConfig")


@dataclasses.dataclass(kw_only=True)
class TrainCommand(LongOptions, Generic[ModelConfig]):
    """Train a model on a dataset (or the synthetic family) and write the run directory.
    The model options below are those of --method (see `vertiadaptor train --method node --help`)."""

    out: Path
    """run directory (model.safetensors/json, trainer state, tensorboard/, metrics.jsonl, result.json)"""
    method: Literal[tuple(METHODS)] = "va"  # type: ignore[valid-type]
    """the method (models/registry.py): va, or the baselines mlp, node, maml; -vel: with the previous step's
    motion as an input (the same as --motion-input); -hist: and the 2 commands before the step (with
    --command-history 2)"""
    preset: Literal[PRESETS] = "demo"  # type: ignore[valid-type]
    """tiny (CI), demo (~15 min on 2 CPU cores) or paper (Table I); flags override it"""
    data: SyntheticWorlds | Path = SyntheticWorlds()
    """dataset path, or synthetic / synthetic:TRAIN,VAL (world counts) for the synthetic family"""
    embeddings: str = "auto"
    """embedding cache of the dataset: a key from `embed encode`, auto (the only one) or none (zeros)"""
    train: Annotated[TrainConfig, tyro.conf.arg(name="")] = dataclasses.field(default_factory=TrainConfig)
    model: Annotated[ModelConfig, tyro.conf.arg(name="")]


@dataclasses.dataclass
class TrainChoice:
    """The flags that pick ``train``'s model options and defaults, parsed before the others."""

    method: Literal[tuple(METHODS)] = "va"  # type: ignore[valid-type]
    """the method, whose model config gives the model flags"""
    preset: Literal[PRESETS] = "demo"  # type: ignore[valid-type]
    """the preset every other flag overrides"""


def train_defaults(choice: TrainChoice) -> tuple[type, TrainCommand]:
    """The command type of the chosen method and its defaults under the chosen preset (``Command.defaults``)."""
    method = get_method(choice.method)
    return TrainCommand[method.config], TrainCommand[method.config](
        out=tyro.MISSING, method=choice.method, preset=choice.preset, train=TrainConfig.preset(choice.preset),
        model=method.preset(choice.preset))


def run_train(cmd: TrainCommand) -> dict:
    data = open_sampler(cmd.data, seed=cmd.train.seed, embeddings=cmd.embeddings)
    result = train(cmd.model, cmd.train, data, cmd.out, resume=cmd.resume, progress=cmd.progress)
    return {**result, "data": {"arg": str(cmd.data), **data.description}, "preset": cmd.preset}


COMMANDS = {"train": Command(TrainCommand, run_train, f"train a kinodynamic model ({', '.join(METHODS)}) on a dataset",
                             TrainChoice, train_defaults)}
