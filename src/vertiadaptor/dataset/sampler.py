"""Training samples from a dataset store: the ``TrajectorySampler`` of the models
(``contract.py``), and ``open_sampler``, which maps a ``--data`` argument to samplers.

Episodes are read once into memory (poses and controls are small), trimmed at
the first non-finite pose, and grouped by world. ``sample`` draws F distinct
worlds and N windows of L transitions from each (windows may come from
different episodes of a world). Embeddings come from a cache written by the
embed stage (``embeddings/<key>``), or are zeros with ``embeddings=None``
(for models without terrain input).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..errors import InputError
from ..frames import world_to_body_delta
from .contract import RAW_EMBED_DIM, SamplerSplits, TrajectoryBatch
from .store import DatasetStore
from .synthetic import SyntheticFamily


@dataclass
class EpisodeArrays:
    pose: np.ndarray  # (T+1, 6) float64
    control: np.ndarray  # (T, 2) float32
    embedding: np.ndarray  # (T+1, E) float32


def _trim_finite(pose: np.ndarray) -> int:
    """Number of leading poses that are finite."""
    bad = ~np.isfinite(pose).all(-1)
    return int(np.argmax(bad)) if bad.any() else len(pose)


def load_world_episodes(store: DatasetStore, worlds: list[str], embeddings: str | None,
                        min_transitions: int = 1) -> dict[str, list[EpisodeArrays]]:
    """World hash -> its episodes with at least ``min_transitions`` finite transitions."""
    wanted = set(worlds)
    out: dict[str, list[EpisodeArrays]] = {w: [] for w in worlds}
    for eid, attrs in store.episode_attrs().items():
        if attrs["world"] not in wanted:
            continue
        ep = store.episode(eid)
        n = _trim_finite(ep.pose)
        if n - 1 < min_transitions:
            continue
        emb = (store.read_embeddings(embeddings, eid)[:n] if embeddings
               else np.zeros((n, RAW_EMBED_DIM), np.float32))
        out[attrs["world"]].append(EpisodeArrays(ep.pose[:n], ep.control[: n - 1], emb))
    return {w: eps for w, eps in out.items() if eps}


class DatasetSampler:
    """Windows of consecutive transitions from the worlds of one split."""

    def __init__(self, store: DatasetStore, split: str = "train", embeddings: str | None = None,
                 min_length: int = 1):
        splits = store.splits()
        if split not in splits:
            raise InputError(f"unknown split {split!r}; have {sorted(splits)}", store.path)
        self.split = split
        self.episodes = load_world_episodes(store, splits[split], embeddings, min_length)
        self.world_keys = sorted(self.episodes)

    @property
    def num_worlds(self) -> int:
        return len(self.world_keys)

    def subset(self, worlds: list[str]) -> "DatasetSampler":
        """A sampler over some of this sampler's worlds (episodes shared, not reloaded)."""
        sub = object.__new__(DatasetSampler)
        sub.split, sub.episodes = self.split, {k: self.episodes[k] for k in worlds}
        sub.world_keys = sorted(sub.episodes)
        return sub

    def sample(self, num_worlds: int, num_trajectories: int, length: int,
               generator: torch.Generator) -> TrajectoryBatch:
        """TrajectoryBatch of pose (F, N, L+1, 6), control (F, N, L, 2), embedding (F, N, L, E)."""
        eligible = [k for k in self.world_keys if any(len(e.control) >= length for e in self.episodes[k])]
        if len(eligible) < num_worlds:
            raise InputError(f"split {self.split!r} has {len(eligible)} worlds with episodes of >= {length} "
                             f"transitions; {num_worlds} requested")
        order = torch.randperm(len(eligible), generator=generator)[:num_worlds].tolist()
        poses, controls, embs = [], [], []
        for w in order:
            eps = [e for e in self.episodes[eligible[w]] if len(e.control) >= length]
            weights = torch.tensor([len(e.control) - length + 1 for e in eps], dtype=torch.float64)
            picks = torch.multinomial(weights, num_trajectories, replacement=True, generator=generator)
            for p in picks.tolist():
                e = eps[p]
                t0 = int(torch.randint(0, len(e.control) - length + 1, (1,), generator=generator))
                poses.append(e.pose[t0:t0 + length + 1])
                controls.append(e.control[t0:t0 + length])
                embs.append(e.embedding[t0:t0 + length])
        F, N, L = num_worlds, num_trajectories, length
        return TrajectoryBatch(
            pose=torch.from_numpy(np.stack(poses).astype(np.float32)).view(F, N, L + 1, 6),
            control=torch.from_numpy(np.stack(controls).astype(np.float32)).view(F, N, L, 2),
            embedding=torch.from_numpy(np.stack(embs).astype(np.float32)).view(F, N, L, -1),
            world_ids=torch.tensor(order))

    def transitions(self, world: str) -> dict[str, np.ndarray]:
        """All one-step samples of a world in the gravity-aligned body frame:
        ``state`` (M, 6) = [0, 0, 0, roll, pitch, 0], ``control`` (M, 2),
        ``embedding`` (M, E), ``target`` (M, 6) body-frame delta."""
        eps = self.episodes[world]
        pose = np.concatenate([e.pose[:-1] for e in eps])
        nxt = np.concatenate([e.pose[1:] for e in eps])
        state = np.zeros_like(pose)
        state[:, 3:5] = pose[:, 3:5]
        return {"state": state, "control": np.concatenate([e.control for e in eps]),
                "embedding": np.concatenate([e.embedding[:-1] for e in eps]),
                "target": world_to_body_delta(pose, nxt)}


def open_sampler(data: str, seed: int = 0, embeddings: str = "auto") -> SamplerSplits:
    """Map a ``--data`` argument to train/validation samplers with disjoint world sets.

    ``"synthetic"`` (optionally ``"synthetic:TRAIN,VAL"`` world counts) gives
    the synthetic family of ``synthetic.py``. Otherwise ``data`` is a dataset
    store: samplers over its 'train' and 'val' world splits, with terrain codes
    from the embedding cache ``embeddings`` (``DatasetStore.resolve_embedding_key``).
    """
    if data == "synthetic" or data.startswith("synthetic:"):
        n_train, n_val = 64, 16
        if ":" in data:
            try:
                n_train, n_val = (int(v) for v in data.split(":", 1)[1].split(","))
            except ValueError as e:
                raise InputError(f"expected synthetic:TRAIN,VAL world counts, got {data!r}") from e
        train, val = SyntheticFamily(seed=seed).splits(n_train, n_val)
        return SamplerSplits(train, val, {"source": "synthetic", "seed": seed, "train_worlds": n_train,
                                          "validation_worlds": n_val})
    store = DatasetStore(data)
    key = store.resolve_embedding_key(embeddings)
    if not store.splits()["val"]:
        raise InputError("dataset has no validation worlds; run `vertiadaptor dataset split` first", data)
    train, val = DatasetSampler(store, "train", key), DatasetSampler(store, "val", key)
    return SamplerSplits(train, val, {"source": "dataset", "path": str(data), "embeddings": key,
                                      "train_worlds": train.num_worlds, "validation_worlds": val.num_worlds})
