"""The kinodynamic trainer: every method of the registry as a task of the one loop (``vertiadaptor.trainer``).

Per micro-batch (``grad_accum`` an optimizer step): sample F worlds x N
windows of L transitions from the training sampler and take the method's
objective (``losses.Objective``: Algorithm 1 for VA, the rollout loss for
NODE / MLP, inner adaptation then the query loss for MAML). Before every
validation the objective refreshes what the model derives from the training
data (VA: its prior coefficients); validation adapts the model on the
validation worlds and rolls it out (``evaluation.evaluate``: the metrics of
``vertiadaptor evaluate``). The loop itself (schedule, precision, checkpoints,
resume, TensorBoard in ``out/tensorboard``, ``out/metrics.jsonl``,
``out/result.json``, progress) is the shared trainer's.

The model's initial weights, the normaliser statistics (training worlds
only), the batches and the rollout offsets all derive from ``cfg.seed``; the
sampler's RNG is part of every checkpoint, so a run killed and resumed ends
bit-identical to an uninterrupted one. A run folder is resumed when its
method, model config, loop settings and data equal the ones given
(``vertiadaptor.resume``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch

from .. import trainer
from ..checkpoints import Checkpoint
from ..dataset.contract import SamplerSplits
from ..errors import InputError
from ..files import recorded_path
from .checkpoint import FORMAT, model_files, nested_adaptation, run_from
from .config import TrainConfig
from .rollout_protocol import RolloutProtocol, protocol_metrics
from .normalization import estimate_stats
from .registry import get_method, method_of


def _validation_protocol(cfg: TrainConfig) -> RolloutProtocol:
    return RolloutProtocol.of_training(cfg, cfg.validation_batches, cfg.seed + 12345)


class ModelTask(trainer.Task):
    """One method's objective on F worlds x N windows a micro-batch, validated on held-out worlds; its model.json
    records the data with a store's path relative to ``run_dir``."""

    weights_format = FORMAT

    def __init__(self, model: torch.nn.Module, cfg: TrainConfig, data: SamplerSplits, device: torch.device,
                 run_dir: Path):
        self.model, self.cfg, self.data, self.device = model.to(device), cfg, data, device
        self.recorded_data = {**data.description, **({"path": recorded_path(data.description["path"], run_dir)}
                                                     if "path" in data.description else {})}
        self.objective = get_method(method_of(model.config)).objective(self.model, cfg)
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self.micro_batches, self.grad_clip = cfg.grad_accum, cfg.grad_clip
        self.num_worlds = min(cfg.num_worlds, data.train.num_worlds)

    def loss(self, step: int) -> tuple[torch.Tensor, dict[str, float]]:
        batch = self.data.train.sample(self.num_worlds, self.cfg.num_trajectories, self.cfg.trajectory_length,
                                       self.generator, self.cfg.num_examples, self.cfg.example_source).to(self.device)
        loss = self.objective.loss(batch, self.generator)
        return loss, self.objective.scalars()

    def validate(self) -> dict:
        self.objective.refresh(self.data.train)
        return protocol_metrics(self.model, self.data.validation, _validation_protocol(self.cfg), self.device)

    def model_files(self) -> tuple[dict[str, torch.Tensor], dict]:
        return model_files(self.model, self.cfg, {"data": self.recorded_data})

    def state(self) -> tuple[dict[str, torch.Tensor], dict]:
        return {"rng.sampler": self.generator.get_state()}, {}

    def load_state(self, tensors: dict[str, torch.Tensor], state: dict) -> None:
        self.generator.set_state(tensors["rng.sampler"])

    def summary(self) -> dict:
        return {"method": method_of(self.model.config), "num_parameters": self.model.num_parameters(),
                "model": dataclasses.asdict(self.model.config)}


def run_record(model_config: Any, cfg: TrainConfig, data: SamplerSplits) -> dict:
    """What a run folder must have been made with to be resumed: the method, its model config, the loop
    settings and the data (flat, as the flags are)."""
    return {"method": method_of(model_config), **dataclasses.asdict(model_config), **dataclasses.asdict(cfg),
            "data": data.description}


def train(model_config: Any, cfg: TrainConfig, data: SamplerSplits, out: str | Path, resume: bool = True,
          progress: bool = True, stop_after: int | None = None) -> dict:
    """Train the method of ``model_config`` (a registered config) per ``cfg`` on ``data.train``,
    validating on ``data.validation``; write the run to ``out`` (``trainer.fit``: resumes a run of the same
    configuration there unless ``resume=False``; ``stop_after`` ends early as if interrupted). Returns a
    JSON-able summary (also ``out/result.json``)."""
    out = Path(out)
    name = method_of(model_config)

    def build(ckpt: Checkpoint | None, device: torch.device) -> ModelTask:
        if ckpt is not None:
            run = run_from(ckpt.model_meta, ckpt.model_tensors, out)
            if run.training is None:
                raise InputError("the model was saved without its training settings; it cannot be resumed", out)
            return ModelTask(run.model, cfg, data, device, out)
        stats = estimate_stats(data.train, torch.Generator().manual_seed(cfg.seed + 777), cfg.stats_batches,
                               num_worlds=max(cfg.num_worlds, 8), num_trajectories=cfg.num_trajectories,
                               length=cfg.trajectory_length)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            model = get_method(name).build(model_config, stats)
        return ModelTask(model, cfg, data, device, out)

    return trainer.fit(out, cfg, run_record(model_config, cfg, data), build, resume=resume, progress=progress,
                       desc=f"train {name}", stop_after=stop_after, upgrade_record=nested_adaptation)
