"""Shared fixtures: a tiny collected dataset and two tiny trained SWAEs (S = 32), built once."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from vertiadaptor.collect.collector import CollectConfig, collect
from vertiadaptor.dataset.patches import PatchConfig
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.embed.swae import SWAEConfig
from vertiadaptor.embed.training import SWAETrainConfig, train_swae
from vertiadaptor.parallel import LocalExecutor
from vertiadaptor.worlds import generate_world

PATCH = PatchConfig(size=32)


def tiny_train_config(modality: str, **kw) -> SWAETrainConfig:
    base = dict(swae=SWAEConfig(modality, PATCH, channels=(8, 16, 32)), steps=12, batch_size=16, validate_every=6,
                val_samples=32, checkpoint_every=6, scale_samples=64, num_projections=32, tensorboard=False)
    return SWAETrainConfig(**{**base, **kw})


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One intra-op thread: the networks are tiny, and with 2 threads on a busy 2-core machine
    every parallel region waits for a descheduled thread (steps measured 30x slower)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def tiny_config():
    """The factory ``tiny_train_config(modality, **overrides)``."""
    return tiny_train_config


@pytest.fixture(scope="session")
def dataset(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("embed-data")
    worlds = []
    for level, seed in (("low", 1), ("high", 2)):
        w = generate_world(level, "mixed", seed, size_m=20.0)
        worlds.append((w.save(d / level), w))
    path = d / "tiny.zarr"
    list(collect(DatasetStore(path, create=True), worlds,
                 CollectConfig(episodes_per_world=2, seconds=3.0, seed=3, start_margin_m=4.0), LocalExecutor(1)))
    return path


@pytest.fixture(scope="session")
def checkpoints(dataset, tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("embed-ckpt")
    out = {}
    for m in ("elevation", "semantic"):
        train_swae(DatasetStore(dataset), tiny_train_config(m), d / m)
        out[m] = d / m
    return out
