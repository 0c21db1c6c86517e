"""Multi-step prediction accuracy of a trained run on a dataset split, per level.

For each level present in the split: adapt on example windows of a world,
roll out the query windows ``horizon`` steps, and report the errors of the
adapted model beside those of its unadapted prior (``*_prior``), and the
adaptation cost (``adapt_s``, ``adapt_steps``), as ``models.training.evaluate``
computes them for any method (VA or a baseline: ``load_model`` reads the method
recorded in the run's model.json).
"""

from __future__ import annotations

from pathlib import Path

from ..dataset.sampler import DatasetSampler
from ..dataset.store import DatasetStore
from ..errors import InputError
from ..files import read_json
from ..models.data import resolve_embedding_key
from ..models.training import evaluate, train_config_from_json
from ..models import load_model


def evaluate_run(run: str | Path, data: str | Path, split: str = "test", embeddings: str = "auto",
                 batches: int = 20, seed: int = 1234) -> dict:
    """Per-level and overall accuracy of the model in ``run`` on ``split`` worlds of ``data``."""
    run = Path(run)
    cfg = train_config_from_json(read_json(run / "trainer.json")["config"])
    cfg.validation_batches = batches
    model = load_model(run)
    store = DatasetStore(data)
    key = resolve_embedding_key(store, embeddings)
    sampler = DatasetSampler(store, split, key, min_length=cfg.trajectory_length)
    if not sampler.num_worlds:
        raise InputError(f"split {split!r} has no worlds with episodes of >= {cfg.trajectory_length} "
                         "transitions", store.path)
    levels: dict[str, list[str]] = {}
    for k in sampler.world_keys:
        levels.setdefault(store.world_meta(k)["level"], []).append(k)
    result = {"run": str(run), "method": getattr(model, "method", "va"), "data": str(data), "split": split, "embeddings": key, "batches": batches,
              "horizon": cfg.horizon, "worlds": sampler.num_worlds, "all": evaluate(model, sampler, cfg, seed)}
    for level, keys in sorted(levels.items()):
        result[level] = {"worlds": len(keys), **evaluate(model, sampler.subset(keys), cfg, seed)}
    return result
