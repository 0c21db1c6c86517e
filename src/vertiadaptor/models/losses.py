"""The multi-step rollout loss every method trains on (paper Algorithm 1, docs/design.md section 6).

From a window of consecutive samples, S rollout windows of T_pred steps start
at random offsets; a model rolls out autoregressively from the first pose,
composing its body-frame deltas into world poses, and the loss is the squared
world-pose error in units of the target scale sigma, summed over steps and
dimensions, averaged over windows.
"""

from __future__ import annotations

import abc
from typing import Callable

import torch
from torch import nn

from ..dataset.contract import TrajectoryBatch, TrajectorySampler
from ..frames import compose_body_delta, wrap_angle
from .config import TrainConfig

DeltaFn = Callable[..., torch.Tensor]
"""(pose (..., 6), control (..., 2), embedding (..., E)[, previous pose (..., 6)]) -> body-frame delta (..., 6)"""


def pose_error(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """World-pose error ``(..., 6)`` with the roll, pitch and yaw differences wrapped to (-pi, pi]."""
    d = pred - target
    return torch.cat([d[..., :3], wrap_angle(d[..., 3:])], dim=-1)


def query_windows(batch: TrajectoryBatch, horizon: int, rollouts: int, generator: torch.Generator | None):
    """Rollout windows from ``batch`` ``(F, Nq, ...)``: start offsets uniform in [0, L - T] (or 0 if
    ``generator`` is None). Returns poses ``(F, Nq*S, T+1, 6)``, controls ``(F, Nq*S, T, 2)``,
    embeddings ``(F, Nq*S, T, E)``."""
    F, Nq, L = batch.control.shape[:3]
    if generator is None:
        off = torch.zeros(F, Nq, rollouts, dtype=torch.long)
    else:
        off = torch.randint(0, L - horizon + 1, (F, Nq, rollouts), generator=generator)
    off = off.to(batch.pose.device)
    ar = torch.arange(horizon + 1, device=off.device)

    def take(x: torch.Tensor, n: int) -> torch.Tensor:
        idx = (off[..., None] + ar[:n])[..., None].expand(F, Nq, rollouts, n, x.shape[-1])
        src = x[:, :, None].expand(F, Nq, rollouts, *x.shape[2:])
        return torch.gather(src, 3, idx).reshape(F, Nq * rollouts, n, x.shape[-1])

    return take(batch.pose, horizon + 1), take(batch.control, horizon), take(batch.embedding, horizon)


def motion_query_windows(batch: TrajectoryBatch, horizon: int, rollouts: int, generator: torch.Generator | None):
    """:func:`query_windows` of a batch with ``previous_pose`` (the same offsets from the same generator
    draws), plus the pose one step before each window, ``(F, Nq*S, 6)``: the previous-pose window is
    prepended to the batch and the windows taken one step longer."""
    if batch.previous_pose is None:
        raise ValueError("motion windows need a batch with previous_pose (TrajectoryBatch.with_previous_pose)")
    pad = lambda x: torch.cat([torch.zeros_like(x[:, :, :1]), x], dim=2)  # noqa: E731
    longer = TrajectoryBatch(torch.cat([batch.previous_pose[:, :, None], batch.pose], dim=2), pad(batch.control),
                             pad(batch.embedding))
    poses, controls, embeddings = query_windows(longer, horizon + 1, rollouts, generator)
    return poses[..., 1:, :], controls[..., 1:, :], embeddings[..., 1:, :], poses[..., 0, :]


def rollout_errors(delta: DeltaFn, poses: torch.Tensor, controls: torch.Tensor,
                   embeddings: torch.Tensor, previous: torch.Tensor | None = None) -> torch.Tensor:
    """Autoregressive rollout of ``delta`` from ``poses[..., 0, :]``; poses ``(..., T+1, 6)``, controls
    ``(..., T, 2)``, embeddings ``(..., T, E)``. Returns the world-pose errors ``(..., T, 6)``.

    With ``previous`` ``(..., 6)`` (the pose before ``poses[..., 0, :]``), ``delta`` is velocity-aware and
    called as ``delta(x, u, e, previous_pose)``; each predicted step's start pose is the next one's previous
    pose, so the predicted motion is fed back."""
    x = poses[..., 0, :]
    errs = []
    for t in range(controls.shape[-2]):
        u, e = controls[..., t, :], embeddings[..., t, :]
        step = delta(x, u, e) if previous is None else delta(x, u, e, previous)
        previous, x = (None if previous is None else x), compose_body_delta(x, step)
        errs.append(pose_error(x, poses[..., t + 1, :]))
    return torch.stack(errs, -2)


def weighted_loss(errors: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """Sum over steps and dims of (error / sigma)^2, mean over everything else; errors ``(..., T, 6)``."""
    return ((errors / scale) ** 2).sum(dim=(-1, -2)).mean()


def rollout_loss(delta: DeltaFn, scale: torch.Tensor, batch: TrajectoryBatch, horizon: int, rollouts: int,
                 generator: torch.Generator | None, motion: bool = False) -> torch.Tensor:
    """The weighted loss of S = ``rollouts`` rollouts of T = ``horizon`` steps on every window of ``batch``
    (``motion``: a velocity-aware ``delta`` on :func:`motion_query_windows`)."""
    windows = motion_query_windows(batch.with_previous_pose(), horizon, rollouts, generator) if motion \
        else query_windows(batch, horizon, rollouts, generator)
    return weighted_loss(rollout_errors(delta, *windows), scale)


class Objective(abc.ABC):
    """What a method minimises in the one training loop (``training.train``).

    The loop calls ``loss(batch, generator)`` on every micro-batch (and
    ``backward`` on the result), logs ``scalars()`` after every step and
    calls ``refresh(train_sampler)`` before every validation; the generator is
    the loop's only source of randomness. Losses are measured in units of
    ``scale``.
    """

    def __init__(self, model: nn.Module, cfg: TrainConfig):
        self.model, self.cfg = model, cfg

    @property
    def scale(self) -> torch.Tensor:
        """Per-DoF unit of the rollout loss ``(6,)``: sigma, or ones for ``loss_weighting='unweighted'``."""
        sigma = self.model.delta_scale
        return sigma if self.cfg.loss_weighting == "sigma" else torch.ones_like(sigma)

    def scalars(self) -> dict[str, float]:
        """Diagnostics of the last ``loss`` call, logged by the loop as ``train/<name>``."""
        return {}

    @abc.abstractmethod
    def loss(self, batch: TrajectoryBatch, generator: torch.Generator) -> torch.Tensor:
        """Scalar loss of a batch ``(F, N, ...)``, differentiable in the model's parameters."""

    def refresh(self, train: TrajectorySampler) -> None:
        """Bring what the model derives from the training data up to date (called before every
        validation, so also at the end of training); deterministic, independent of the loop's RNG."""
