"""``vertiadaptor train``: the models stage's CLI (a single-command group).
``METHODS`` maps --method to a trainer."""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path
from typing import Callable, Literal

from ..cli import Command, OutputOptions
from ..errors import InputError
from .data import SamplerSplits, open_sampler
from .training import preset, train


@dataclasses.dataclass(kw_only=True)
class TrainCommand(OutputOptions):
    """Train a model on a dataset (or the synthetic family) and write the run directory."""

    out: Path
    """run directory (model.safetensors/json, trainer state, tensorboard/, metrics.jsonl, result.json)"""
    method: str = "va"
    """va | mlp | maml | node (the baselines of models/baselines.py)"""
    data: str = "synthetic"
    """dataset path, or 'synthetic' / 'synthetic:TRAIN,VAL' for the synthetic family"""
    embeddings: str = "auto"
    """embedding cache of the dataset: a key from `embed encode`, auto (the only one) or none (zeros)"""
    preset: Literal["tiny", "demo", "paper"] = "demo"
    steps: int | None = None
    """override the preset's optimizer steps"""
    k: int | None = None
    """override the number of basis functions (hidden width follows floor(64 sqrt k)); for a baseline:
    the width of one VA basis at this k"""
    grad_accum: int | None = None
    use_elevation: bool = True
    use_semantic: bool = True
    adapt_steps: int | None = None
    """baselines: override the preset's adaptation step budget (paper: mlp 40000, maml 20000, node 500)"""
    device: str = "auto"
    seed: int = 0
    resume: bool = False
    """continue the run in --out from its last checkpoint"""
    progress: bool = True


def _va(cmd: TrainCommand, data: SamplerSplits) -> dict:
    cfg = preset(cmd.preset)
    if cmd.steps is not None:
        cfg.steps = cmd.steps
    if cmd.k is not None:
        cfg.model = dataclasses.replace(cfg.model, k=cmd.k, hidden=None)
    if cmd.grad_accum is not None:
        cfg.grad_accum = cmd.grad_accum
    cfg.model = dataclasses.replace(cfg.model, use_elevation=cmd.use_elevation, use_semantic=cmd.use_semantic,
                                    seed=cmd.seed)
    cfg.seed, cfg.device = cmd.seed, cmd.device
    result = train(cfg, data, cmd.out, resume=cmd.resume, progress=cmd.progress)
    result["data"] = {"arg": cmd.data, **data.description}
    result["preset"] = cmd.preset
    return result


def _baseline(method: str, cmd: TrainCommand, data: SamplerSplits) -> dict:
    from .baselines import baseline_preset, train_baseline

    if cmd.resume:
        raise InputError(f"--resume is not supported for method {method!r}")
    cfg = baseline_preset(cmd.preset, method)
    if cmd.steps is not None:
        cfg.steps = cmd.steps
    if cmd.k is not None:
        cfg.model = dataclasses.replace(cfg.model, hidden=int(math.floor(64 * math.sqrt(cmd.k))))
    if cmd.grad_accum is not None:
        cfg.grad_accum = cmd.grad_accum
    if cmd.adapt_steps is not None:
        cfg.model = dataclasses.replace(cfg.model, adapt_steps=cmd.adapt_steps)
    cfg.model = dataclasses.replace(cfg.model, use_elevation=cmd.use_elevation, use_semantic=cmd.use_semantic,
                                    seed=cmd.seed)
    cfg.seed, cfg.device = cmd.seed, cmd.device
    result = train_baseline(cfg, data, cmd.out, progress=cmd.progress)
    result["data"] = {"arg": cmd.data, **data.description}
    result["preset"] = cmd.preset
    return result


METHODS: dict[str, Callable[[TrainCommand, SamplerSplits], dict]] = {
    "va": _va, **{m: functools.partial(_baseline, m) for m in ("mlp", "maml", "node")}}


def run_train(cmd: TrainCommand) -> dict:
    if cmd.method not in METHODS:
        raise InputError(f"unknown method {cmd.method!r} (known: {', '.join(METHODS)})")
    return METHODS[cmd.method](cmd, open_sampler(cmd.data, seed=cmd.seed, embeddings=cmd.embeddings))


COMMANDS = {"train": Command(TrainCommand, run_train, "train a kinodynamic model (va, mlp, maml, node) on a dataset")}
