"""Rollout-consistent adaptation: Levenberg-Marquardt steps on the buffer's multi-step pose loss.

VA's closed form (``least_squares.py``) fits one-step body-frame increments in
units of sigma, while the evaluation scores the open-loop rollout's world-pose
MSE (m^2 and rad^2, angles wrapped, mean over windows, steps and the six DoFs).
From the least-squares coefficients, :func:`gauss_newton_alpha` minimises that
very loss on the buffer's own rollout windows (non-overlapping, ``horizon``
steps, each from a logged pose):

    L(alpha) = mean_{w, t, d} r_{w,t,d}(alpha)^2,   r = pose_error(x_hat_{w,t}(alpha), x_{w,t})

The rollout is x_{t+1} = compose(x_t, D_t alpha) with D_t ``(6, k)`` the
bases' increments in pose units at the rollout's own state. The Jacobian
dx_t/dalpha ``(6, k)`` follows the composition exactly,

    J_{t+1} = dcompose/dx J_t + dcompose/ddelta D_t,

with D_t held at its value along the rollout (the bases' dependence on the
predicted roll, pitch and motion is kept in the loss, left out of the
Jacobian: it would cost k network JVPs a step). Each iteration is one rollout
(which gives the loss, the residuals, D_t and J at once) and one k x k solve
in float64: delta = -(J^T J + mu mean(diag) I)^-1 J^T r. Every rollout starts
at the windows' logged poses, so its first step's increments do not depend on
alpha: they are computed once for all iterations (1 / T of each rollout's
work; :func:`first_increments`). A step that does not
lower L is refused and mu grows tenfold; an accepted one divides mu by three.
The result is never worse on the buffer than the start.
"""

from __future__ import annotations

import dataclasses

import torch

from ...dataset.contract import Transitions, commands_before
from ...errors import DegenerateDataError
from ...frames import compose_body_delta
from ..losses import pose_error
from .holdout import contiguous_window_index

INITIAL_DAMPING = 1e-3
"""mu of the first step, relative to the mean diagonal of J^T J"""


@dataclasses.dataclass(frozen=True)
class RolloutWindows:
    """Non-overlapping windows of a buffer: pose ``(W, T+1, 6)``, control ``(W, T, 2)``, embedding
    ``(W, T, E)``, previous pose ``(W, 6)`` (the logged pose before each window) or None, previous commands
    ``(W, C, 2)`` (the logged commands before each window) or None."""

    pose: torch.Tensor
    control: torch.Tensor
    embedding: torch.Tensor
    previous_pose: torch.Tensor | None
    previous_controls: torch.Tensor | None = None

    @classmethod
    def of(cls, buffer: Transitions, horizon: int, history: bool) -> "RolloutWindows":
        """The windows of ``buffer`` ``(M, ·)``: from every ``T``-th step whose next ``T = horizon`` transitions
        are contiguous (shorter where no window of that length exists); ``history``: with the buffer's previous
        pose and commands before each window (those it has)."""
        idx = contiguous_window_index(buffer, horizon)
        idx = idx[::idx.shape[1]]
        pose = torch.cat([buffer.pose[idx], buffer.next_pose[idx[:, -1:]]], dim=1)
        first = lambda t: t[idx[:, 0]] if history and t is not None else None  # noqa: E731
        return cls(pose, buffer.control[idx], buffer.embedding[idx], first(buffer.previous_pose),
                   first(buffer.previous_controls))


@dataclasses.dataclass(frozen=True)
class Linearisation:
    """One rollout with alpha ``(k,)``: the loss (scalar), residuals ``(W*T*6,)`` and their Jacobian
    ``(W*T*6, k)``, float64."""

    loss: float
    residual: torch.Tensor
    jacobian: torch.Tensor


def first_increments(increments, windows: RolloutWindows) -> torch.Tensor:
    """The bases' increments at the windows' logged first poses ``(W, k, 6)`` (the first step of every rollout,
    the same for every alpha: :func:`linearise` takes them instead of computing them again)."""
    commands = None if windows.previous_controls is None else \
        commands_before(windows.previous_controls, windows.control, windows.previous_controls.shape[-2])[:, 0]
    history = {} if commands is None else {"previous_controls": commands}
    return increments(windows.pose[:, 0], windows.control[:, 0], windows.embedding[:, 0], windows.previous_pose,
                      **history)


def linearise(increments, alpha: torch.Tensor, windows: RolloutWindows, first: torch.Tensor | None = None
              ) -> Linearisation:
    """Roll ``windows`` out with alpha ``(k,)``; ``increments(pose, control, embedding[, previous pose][,
    previous_controls=commands])`` gives the bases' body-frame increments in pose units ``(W, k, 6)``
    (``VA.pose_increments``); the commands before step t are the windows' previous ones, then their controls.
    ``first``: :func:`first_increments` (None: computed here)."""
    a = alpha.to(torch.float64)
    x = windows.pose[:, 0].to(torch.float64)
    previous = None if windows.previous_pose is None else windows.previous_pose.to(x)
    commands = None if windows.previous_controls is None else \
        commands_before(windows.previous_controls, windows.control, windows.previous_controls.shape[-2])
    W, T = windows.control.shape[:2]
    J = x.new_zeros(W, 6, a.shape[0])
    residuals, jacobians = [], []
    for t in range(T):
        history = {} if commands is None else {"previous_controls": commands[:, t]}
        if t == 0:
            D = first_increments(increments, windows) if first is None else first
        else:
            D = increments(x.to(windows.pose.dtype), windows.control[:, t], windows.embedding[:, t],
                           None if previous is None else previous.to(windows.pose.dtype), **history)
        D = D.to(x).transpose(1, 2)
        delta = D @ a  # (W, 6)
        c, s = torch.cos(x[:, 5]), torch.sin(x[:, 5])
        turn = torch.stack([-s * delta[:, 0] - c * delta[:, 1], c * delta[:, 0] - s * delta[:, 1]], 1)  # d(x,y)/dyaw
        J = J + D + torch.cat([turn[:, :, None] * J[:, 5:6] + _rotate(c, s, D[:, :2]) - D[:, :2],
                               J.new_zeros(W, 4, J.shape[2])], 1)
        previous = None if previous is None else x
        x = compose_body_delta(x, delta)
        residuals.append(pose_error(x, windows.pose[:, t + 1].to(x)))
        jacobians.append(J)
    r = torch.stack(residuals, 1).reshape(-1)
    return Linearisation(float(r.detach().square().mean()), r, torch.stack(jacobians, 1).reshape(-1, a.shape[0]))


def damped_step(current: Linearisation, mu: float) -> torch.Tensor:
    """The Levenberg-Marquardt step ``(k,)`` from ``current``: -(J^T J + mu mean(diag) I)^-1 J^T r (float64)."""
    JtJ = current.jacobian.T @ current.jacobian
    g = current.jacobian.T @ current.residual
    scale = float(torch.diagonal(JtJ).mean().clamp_min(torch.finfo(torch.float64).tiny))
    return torch.linalg.solve(JtJ + mu * scale * torch.eye(JtJ.shape[0], dtype=JtJ.dtype), -g)


def _rotate(c: torch.Tensor, s: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """R(yaw) applied to the rows of ``xy`` ``(W, 2, k)``, c and s ``(W,)``."""
    return torch.stack([c[:, None] * xy[:, 0] - s[:, None] * xy[:, 1],
                        s[:, None] * xy[:, 0] + c[:, None] * xy[:, 1]], 1)


@torch.no_grad()
def gauss_newton_alpha(increments, alpha: torch.Tensor, windows: RolloutWindows, steps: int
                       ) -> tuple[torch.Tensor, dict]:
    """Up to ``steps`` Levenberg-Marquardt iterations (module docstring) from alpha ``(k,)``: the coefficients
    of the lowest buffer rollout MSE seen (in alpha's dtype) and ``info`` (``start_mse``, ``mse``,
    ``accepted`` steps, ``rollouts`` run)."""
    if windows.control.shape[0] < 1:
        raise DegenerateDataError("rollout-consistent adaptation needs at least one window in the buffer")
    first = first_increments(increments, windows)
    current = linearise(increments, alpha, windows, first)
    best = alpha.to(torch.float64)
    start_mse, accepted, rollouts = current.loss, 0, 1
    mu = INITIAL_DAMPING
    for _ in range(steps):
        step = damped_step(current, mu)
        trial = linearise(increments, best + step, windows, first)
        rollouts += 1
        if trial.loss < current.loss:
            best, current, mu, accepted = best + step, trial, mu / 3, accepted + 1
        else:
            mu *= 10
    return best.to(alpha.dtype), {"start_mse": start_mse, "mse": current.loss, "accepted": accepted,
                                  "rollouts": rollouts}
