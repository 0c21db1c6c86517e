"""Multi-step prediction accuracy of a trained run on a dataset split, per level.

For each level present in the split: adapt on example windows of a world,
roll out the query windows, and report the errors of the adapted model beside
those of its unadapted prior (``*_prior``) and the adaptation cost
(``adapt_s``, ``adapt_steps``), as ``models.evaluate`` computes them for any
registered method through the shared predictor interface. The windows are
those the run was trained on (``RolloutProtocol.of_training``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from ..dataset.sampler import DatasetSampler
from ..dataset.store import DatasetStore
from ..errors import ConfigError, InputError
from ..models import RolloutProtocol, evaluate, load_run


@dataclasses.dataclass
class EvaluateConfig:
    """Which worlds and how many batches."""

    split: str = "test"
    """dataset split whose worlds are evaluated"""
    embeddings: str = "auto"
    """embedding cache key, auto or none (must match what the run was trained with)"""
    batches: int = 20
    """batches of windows averaged per level"""
    seed: int = 1234
    """seed of the window draws"""

    def __post_init__(self) -> None:
        if self.batches < 1:
            raise ConfigError(f"batches must be >= 1, got {self.batches}")


def evaluate_run(run: str | Path, data: str | Path, cfg: EvaluateConfig | None = None) -> dict:
    """Per-level and overall accuracy of the model in ``run`` on the ``cfg.split`` worlds of ``data``."""
    cfg = cfg or EvaluateConfig()
    trained = load_run(run)
    if trained.training is None:
        raise InputError("model.json has no training settings (not written by `vertiadaptor train`)", run)
    protocol = RolloutProtocol.of_training(trained.training, cfg.batches, cfg.seed)
    store = DatasetStore(data)
    key = store.resolve_embedding_key(cfg.embeddings)
    sampler = DatasetSampler(store, cfg.split, key, min_length=protocol.trajectory_length)
    if not sampler.num_worlds:
        raise InputError(f"split {cfg.split!r} has no worlds with episodes of >= {protocol.trajectory_length} "
                         "transitions", store.path)
    levels: dict[str, list[str]] = {}
    for k in sampler.world_keys:
        levels.setdefault(store.world_meta(k)["level"], []).append(k)
    result = {"run": str(run), "method": trained.method, "data": str(data), "split": cfg.split, "embeddings": key,
              "batches": cfg.batches, "horizon": protocol.horizon, "worlds": sampler.num_worlds,
              "all": evaluate(trained.model, sampler, protocol)}
    for level, keys in sorted(levels.items()):
        result[level] = {"worlds": len(keys), **evaluate(trained.model, sampler.subset(keys), protocol)}
    return result
