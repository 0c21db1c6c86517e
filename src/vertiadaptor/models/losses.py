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

from ..dataset.contract import TrajectoryBatch, TrajectorySampler, commands_before
from ..frames import compose_body_delta, wrap_angle
from .config import TrainConfig

DeltaFn = Callable[..., torch.Tensor]
"""(pose (..., 6), control (..., 2), embedding (..., E)[, previous_pose=(..., 6)][, previous_controls=(..., C, 2)])
-> body-frame delta (..., 6)"""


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
    take = lambda x, n: _take(x, off, n)  # noqa: E731
    return take(batch.pose, horizon + 1), take(batch.control, horizon), take(batch.embedding, horizon)


def _take(x: torch.Tensor, off: torch.Tensor, n: int) -> torch.Tensor:
    """``n`` consecutive entries of ``x`` ``(F, N, L', ·)`` from each offset of ``off`` ``(F, N, S)``:
    ``(F, N*S, n, ·)``."""
    F, N, S = off.shape
    idx = (off[..., None] + torch.arange(n, device=off.device))[..., None].expand(F, N, S, n, x.shape[-1])
    src = x[:, :, None].expand(F, N, S, *x.shape[2:])
    return torch.gather(src, 3, idx).reshape(F, N * S, n, x.shape[-1])


def history_query_windows(batch: TrajectoryBatch, horizon: int, rollouts: int, generator: torch.Generator | None):
    """:func:`query_windows` of a batch with ``previous_pose`` (the same offsets from the same generator
    draws), plus the pose one step before each window, ``(F, Nq*S, 6)``, and, when the batch has
    ``previous_controls`` ``(F, Nq, C, 2)``, the C commands before each window, ``(F, Nq*S, C, 2)`` (else None):
    the previous pose and commands are prepended to the batch's poses and controls and the windows taken
    longer."""
    if batch.previous_pose is None:
        raise ValueError("history windows need a batch with previous_pose (TrajectoryBatch.with_history)")
    pad = lambda x: torch.cat([torch.zeros_like(x[:, :, :1]), x], dim=2)  # noqa: E731
    longer = TrajectoryBatch(torch.cat([batch.previous_pose[:, :, None], batch.pose], dim=2), pad(batch.control),
                             pad(batch.embedding))
    F, Nq, L = batch.control.shape[:3]
    off = torch.zeros(F, Nq, rollouts, dtype=torch.long) if generator is None else \
        torch.randint(0, L - horizon + 1, (F, Nq, rollouts), generator=generator)
    off = off.to(batch.pose.device)
    poses, controls, embeddings = (_take(x, off, n) for x, n in ((longer.pose, horizon + 2),
                                                                  (longer.control, horizon + 1),
                                                                  (longer.embedding, horizon + 1)))
    commands = None
    if batch.previous_controls is not None:
        C = batch.previous_controls.shape[2]
        commands = _take(torch.cat([batch.previous_controls, batch.control], dim=2), off, C)
    return poses[..., 1:, :], controls[..., 1:, :], embeddings[..., 1:, :], poses[..., 0, :], commands


def rollout_errors(delta: DeltaFn, poses: torch.Tensor, controls: torch.Tensor, embeddings: torch.Tensor,
                   previous: torch.Tensor | None = None,
                   previous_controls: torch.Tensor | None = None) -> torch.Tensor:
    """Autoregressive rollout of ``delta`` from ``poses[..., 0, :]``; poses ``(..., T+1, 6)``, controls
    ``(..., T, 2)``, embeddings ``(..., T, E)``. Returns the world-pose errors ``(..., T, 6)``.

    With ``previous`` ``(..., 6)`` (the pose before ``poses[..., 0, :]``), ``delta`` is called with
    ``previous_pose=``; each predicted step's start pose is the next one's previous pose, so the predicted
    motion is fed back. With ``previous_controls`` ``(..., C, 2)`` (the commands before the first step) it is
    called with ``previous_controls=``, the C commands before each step (``contract.commands_before``: the
    given ones, then the rollout's own)."""
    commands = None if previous_controls is None else \
        commands_before(previous_controls, controls, previous_controls.shape[-2])
    x = poses[..., 0, :]
    errs = []
    for t in range(controls.shape[-2]):
        u, e = controls[..., t, :], embeddings[..., t, :]
        history = {} if previous is None else {"previous_pose": previous}
        if commands is not None:
            history["previous_controls"] = commands[..., t, :, :]
        step = delta(x, u, e, **history)
        previous, x = (None if previous is None else x), compose_body_delta(x, step)
        errs.append(pose_error(x, poses[..., t + 1, :]))
    return torch.stack(errs, -2)


def weighted_loss(errors: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """Sum over steps and dims of (error / sigma)^2, mean over everything else; errors ``(..., T, 6)``."""
    return ((errors / scale) ** 2).sum(dim=(-1, -2)).mean()


def rollout_loss(delta: DeltaFn, scale: torch.Tensor, batch: TrajectoryBatch, horizon: int, rollouts: int,
                 generator: torch.Generator | None, history: int | None = None) -> torch.Tensor:
    """The weighted loss of S = ``rollouts`` rollouts of T = ``horizon`` steps on every window of ``batch``
    (``history``: None for a ``delta`` without history inputs; else the commands before a step it reads, 0 for
    the motion only: :func:`history_query_windows` of ``batch.with_history(history)``)."""
    windows = query_windows(batch, horizon, rollouts, generator) if history is None else \
        history_query_windows(batch.with_history(history), horizon, rollouts, generator)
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
