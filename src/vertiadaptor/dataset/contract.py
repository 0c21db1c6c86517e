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
come from different episodes of that world, and the N windows of one world are
pairwise disjoint in time: no transition (step t -> t+1 of an episode) is in
two of them, so the first N_ex windows (examples) and the others (queries)
never share a step (two windows may meet at one pose). All tensors float32 on the CPU;
the trainer moves them to its device. The ``generator`` is the only source of
randomness, so a sampler must be deterministic given its state.

Implementations: ``sampler.DatasetSampler`` (a dataset store) and
``synthetic.SyntheticSampler`` (a synthetic family); ``sampler.open_sampler``
maps a ``--data`` argument to either.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol, runtime_checkable

import torch

from ..errors import InputError

EMBED_DIM = 64
"""Raw embedding floats per modality (SWAE latent size)."""
RAW_EMBED_DIM = 2 * EMBED_DIM
"""Raw embedding floats per sample: elevation (first 64) then semantic (last 64)."""


class NonFiniteDataError(InputError, ValueError):
    """Adaptation or training data (or a model's outputs on it) contain NaN or Inf."""


def check_finite(name: str, x: torch.Tensor) -> None:
    """Raise :class:`NonFiniteDataError` naming ``name`` if ``x`` has NaN/Inf."""
    bad = ~torch.isfinite(x)
    if bool(bad.any()):
        raise NonFiniteDataError(
            f"{name} contains {int(bad.sum())} non-finite value(s) (NaN/Inf) out of {x.numel()}; "
            "drop those samples before adapting")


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
    """Anything that draws :class:`TrajectoryBatch` windows (module docstring).

    Guarantees of ``sample(F, N, L, generator)``: F distinct worlds; N windows
    of L consecutive transitions each, pairwise disjoint in time within a world
    (no shared transition; a sampler that cannot find N disjoint windows in
    enough worlds raises ``InputError`` naming its split and the worlds);
    deterministic given the generator's state, which is the only randomness.
    """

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
