"""The data contract between datasets and models (DESIGN.md sections 2, 5, 6).

A *sampler* draws windows of consecutive 10 Hz samples from several worlds:

    TrajectorySampler.sample(num_worlds, num_trajectories, length, generator)
        -> TrajectoryBatch(pose (F, N, L+1, 6), control (F, N, L, 2),
                           embedding (F, N, L, 128))

with F = num_worlds *distinct* worlds, N = num_trajectories windows from each
world and L = length transitions per window. ``pose[f, n, t]`` is the world pose
``[x, y, z, roll, pitch, yaw]`` (ZYX, yaw wrapped to (-pi, pi]) at step t;
``control[f, n, t] = [steer, speed]`` is applied from t to t+1;
``embedding[f, n, t]`` is the terrain code at pose t (64 elevation floats, then
64 semantic floats), held over the step. Windows of one world must come from
the same physical conditions (that is what adaptation assumes); windows may
come from different episodes of that world. All tensors float32 on the CPU;
the trainer moves them to its device. The ``generator`` is the only source of
randomness, so a sampler must be deterministic given its state.

``open_sampler`` maps a ``--data`` argument to train/validation samplers with
disjoint world sets; the dataset stage fills in its non-synthetic branch.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol, runtime_checkable

import torch

from ..errors import InputError
from .least_squares import check_finite

EMBED_DIM = 64
"""Raw embedding floats per modality (SWAE latent size)."""
RAW_EMBED_DIM = 2 * EMBED_DIM
"""Raw embedding floats per sample: elevation (first 64) then semantic (last 64)."""


@dataclasses.dataclass
class TrajectoryBatch:
    """Windows of F worlds x N trajectories x L steps (see the module docstring)."""

    pose: torch.Tensor  # (F, N, L+1, 6)
    control: torch.Tensor  # (F, N, L, 2)
    embedding: torch.Tensor  # (F, N, L, 128)
    world_ids: torch.Tensor | None = None  # (F,) optional, for logging

    def __post_init__(self) -> None:
        F, N, L1, six = self.pose.shape
        if six != 6 or self.control.shape != (F, N, L1 - 1, 2) or \
                self.embedding.shape[:3] != (F, N, L1 - 1) or self.embedding.dim() != 4:
            raise ValueError(
                f"TrajectoryBatch shapes pose {tuple(self.pose.shape)}, control {tuple(self.control.shape)}, "
                f"embedding {tuple(self.embedding.shape)} do not match (F,N,L+1,6), (F,N,L,2), (F,N,L,E)")

    @property
    def length(self) -> int:
        return self.control.shape[2]

    def to(self, device: torch.device | str) -> "TrajectoryBatch":
        return TrajectoryBatch(self.pose.to(device), self.control.to(device), self.embedding.to(device),
                               None if self.world_ids is None else self.world_ids.to(device))

    def select(self, trajectories: slice) -> "TrajectoryBatch":
        return TrajectoryBatch(self.pose[:, trajectories], self.control[:, trajectories],
                               self.embedding[:, trajectories], self.world_ids)

    def transitions(self) -> "Transitions":
        """All one-step transitions, per world: fields shaped ``(F, N*L, ·)``."""
        F, N, L = self.control.shape[:3]
        return Transitions(
            pose=self.pose[:, :, :-1].reshape(F, N * L, 6),
            control=self.control.reshape(F, N * L, 2),
            embedding=self.embedding.reshape(F, N * L, -1),
            next_pose=self.pose[:, :, 1:].reshape(F, N * L, 6),
        )


@dataclasses.dataclass
class Transitions:
    """One-step samples ``(x_t, u_t, e_t, x_{t+1})`` for adaptation.

    pose, next_pose ``(..., M, 6)`` world poses; control ``(..., M, 2)``;
    embedding ``(..., M, 128)``. Leading dims ``...`` are independent problems
    (e.g. worlds): each gets its own coefficients.
    """

    pose: torch.Tensor
    control: torch.Tensor
    embedding: torch.Tensor
    next_pose: torch.Tensor

    def __post_init__(self) -> None:
        lead = self.pose.shape[:-1]
        if (self.pose.shape[-1] != 6 or self.next_pose.shape != self.pose.shape
                or self.control.shape != (*lead, 2) or self.embedding.shape[:-1] != lead):
            raise ValueError(
                f"Transitions shapes pose {tuple(self.pose.shape)}, control {tuple(self.control.shape)}, "
                f"embedding {tuple(self.embedding.shape)}, next_pose {tuple(self.next_pose.shape)} do not "
                "match (..., M, 6), (..., M, 2), (..., M, E), (..., M, 6)")

    def __len__(self) -> int:
        return self.pose.shape[-2]

    def check_finite(self) -> None:
        """Raise ``NonFiniteDataError`` (a ``ValueError``) naming the first non-finite field."""
        for name in ("pose", "control", "embedding", "next_pose"):
            check_finite(f"adaptation examples: {name}", getattr(self, name))

    def to(self, device: torch.device | str) -> "Transitions":
        return Transitions(*(getattr(self, f).to(device) for f in ("pose", "control", "embedding", "next_pose")))

    def slice(self, s: slice) -> "Transitions":
        return Transitions(self.pose[..., s, :], self.control[..., s, :], self.embedding[..., s, :],
                           self.next_pose[..., s, :])

    def last(self, n: int) -> "Transitions":
        return self.slice(slice(max(len(self) - n, 0), None))


@runtime_checkable
class TrajectorySampler(Protocol):
    """Anything that draws :class:`TrajectoryBatch` windows (module docstring)."""

    @property
    def num_worlds(self) -> int:
        """Distinct worlds this sampler draws from (>= the num_worlds asked per batch)."""
        ...

    def sample(self, num_worlds: int, num_trajectories: int, length: int,
               generator: torch.Generator) -> TrajectoryBatch:
        ...


@dataclasses.dataclass
class SamplerSplits:
    """Disjoint world splits of one data source."""

    train: TrajectorySampler
    validation: TrajectorySampler
    description: dict = dataclasses.field(default_factory=dict)


def open_sampler(data: str, seed: int = 0, embeddings: str = "auto") -> SamplerSplits:
    """Map a ``--data`` argument to train/validation samplers.

    ``"synthetic"`` (optionally ``"synthetic:TRAIN,VAL"`` world counts) gives
    the synthetic family of ``synthetic.py``. Otherwise ``data`` is a dataset
    store: samplers over its 'train' and 'val' world splits, with terrain codes
    from the embedding cache ``embeddings`` ("auto": the store's only cache;
    "none": zeros, for models trained without terrain input).
    """
    if data == "synthetic" or data.startswith("synthetic:"):
        from .synthetic import SyntheticFamily

        n_train, n_val = 64, 16
        if ":" in data:
            try:
                n_train, n_val = (int(v) for v in data.split(":", 1)[1].split(","))
            except ValueError as e:
                raise InputError(f"expected synthetic:TRAIN,VAL world counts, got {data!r}") from e
        family = SyntheticFamily(seed=seed)
        train, val = family.splits(n_train, n_val)
        return SamplerSplits(train, val, {"source": "synthetic", "seed": seed, "train_worlds": n_train,
                                          "validation_worlds": n_val})
    from ..dataset.sampler import DatasetSampler
    from ..dataset.store import DatasetStore

    store = DatasetStore(data)
    key = resolve_embedding_key(store, embeddings)
    if not store.splits()["val"]:
        raise InputError("dataset has no validation worlds; run `vertiadaptor dataset split` first", data)
    train, val = DatasetSampler(store, "train", key), DatasetSampler(store, "val", key)
    return SamplerSplits(train, val, {"source": "dataset", "path": str(data), "embeddings": key,
                                      "train_worlds": train.num_worlds, "validation_worlds": val.num_worlds})


def resolve_embedding_key(store, embeddings: str) -> str | None:
    """The embedding cache to read: a key, "auto" (the only cache) or "none" (zeros)."""
    if embeddings == "none":
        return None
    keys = store.embedding_keys()
    if embeddings == "auto":
        if len(keys) == 1:
            return keys[0]
        raise InputError(
            "no embedding cache; run `vertiadaptor embed encode` (or pass --embeddings none)" if not keys else
            f"several embedding caches ({', '.join(keys)}); choose one with --embeddings", store.path)
    if embeddings not in keys:
        raise InputError(f"no embedding cache {embeddings!r}; have {', '.join(keys) or 'none'}", store.path)
    return embeddings
