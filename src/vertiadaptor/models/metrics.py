"""Accuracy of one predictor on query windows, in SI units: the metrics of ``vertiadaptor evaluate``
(docs/evaluation.md) and of training-time validation alike.

Query windows: pose ``(..., H+1, 6)``, control ``(..., H, 2)``, embedding
``(..., H, E)``, optional previous_pose ``(..., 6)`` and previous_controls
``(..., C, 2)`` (the commands before each window) and ``transitions()``
(``evaluate.protocol.QueryWindows`` ``(Q, ...)``, or a ``TrajectoryBatch``
``(F, N, ...)`` against a predictor of F problems). Means run over every
leading dim:

* ``mse``: over query windows, over the first T_pred steps of the
  open-loop rollout and over the six pose DoFs of the squared world-pose
  error ``[x, y, z (m), roll, pitch, yaw (rad)]`` (angle errors wrapped):
  the paper's Table II quantity (units mixed, m^2 and rad^2, as there);
* ``mse_dof``: the same per DoF ``[x, y, z, roll, pitch, yaw]`` (their mean
  is ``mse``; the paper's physical table);
* ``loss``: the training loss of the same rollouts (sigma-weighted, summed
  over steps and DoFs, averaged over windows);
* ``one_step_rmse``: per DoF, the RMS error of one-step predictions from
  every logged pose of the query windows (Fig. 3 left);
* ``pos_err_m`` / ``ang_err_rad`` per step 1..H: mean over windows of the
  position error norm and of the norm of the (roll, pitch, yaw) error
  (Fig. 3 middle and right).

``terrain`` (optional, poses ``(B, 6)`` -> codes ``(B, E)``): the rollouts read
the codes at the *predicted* pose of every step (:func:`lookup_rollout`, as a
planner does) instead of the logged codes along the true path; the one-step
RMSE starts from logged poses, so it reads the logged codes either way.
"""

from __future__ import annotations

from typing import Callable

import torch

from ..dataset.contract import commands_before
from .losses import pose_error, weighted_loss
from .predictor import Predictor


Terrain = Callable[[torch.Tensor], torch.Tensor]
"""poses ``(B, 6)`` -> terrain codes ``(B, E)``"""


def lookup_rollout(predictor: Predictor, x0: torch.Tensor, controls: torch.Tensor, terrain: Terrain,
                   previous_pose: torch.Tensor | None = None,
                   previous_controls: torch.Tensor | None = None) -> torch.Tensor:
    """World poses ``(B, H+1, 6)`` (float32) of ``predict`` from ``x0`` ``(B, 6)`` under ``controls`` ``(B, H, 2)``,
    the codes of each step looked up at its start pose (``terrain``, one batched call a step); ``previous_pose``
    ``(B, 6)``: the pose one step before ``x0`` (None: at rest); ``previous_controls`` ``(B, C, 2)``: the commands
    before ``x0``, followed by the rollout's own (``contract.commands_before``), as in ``predictor.rollout``."""
    commands = None if previous_controls is None else \
        commands_before(previous_controls, controls, previous_controls.shape[-2])
    poses, before = [x0], previous_pose
    for t in range(controls.shape[-2]):
        codes = terrain(poses[-1]).to(x0.device)
        poses.append(predictor.predict(poses[-1], controls[..., t, :], codes, before,
                                       None if commands is None else commands[..., t, :, :]).float())
        before = poses[-2]
    return torch.stack(poses, -2)


@torch.no_grad()
def accuracy(predictor: Predictor, queries, horizon: int, delta_scale: torch.Tensor,
             terrain: Terrain | None = None) -> dict:
    """The metrics of the module docstring for ``predictor`` on ``queries`` (``terrain``: codes looked up at the
    predicted poses, queries ``(Q, ...)``); lists are JSON-ready."""
    if terrain is None:
        traj = predictor.rollout(queries.pose[..., 0, :], queries.control, queries.embedding,
                                 previous_pose=queries.previous_pose,
                                 previous_controls=queries.previous_controls)  # (..., H+1, 6)
    else:
        traj = lookup_rollout(predictor, queries.pose[:, 0], queries.control, terrain, queries.previous_pose,
                              queries.previous_controls)
    err = pose_error(traj[..., 1:, :], queries.pose[..., 1:, :])  # (..., H, 6)
    steps = queries.transitions()
    one = pose_error(predictor.predict(steps.pose, steps.control, steps.embedding,
                                       previous_pose=steps.previous_pose, previous_controls=steps.previous_controls),
                    steps.next_pose)
    H = err.shape[-2]
    return {
        "mse": float(err[..., :horizon, :].pow(2).mean()),
        "mse_dof": err[..., :horizon, :].pow(2).reshape(-1, 6).mean(0).tolist(),
        "loss": float(weighted_loss(err[..., :horizon, :], delta_scale.to(err.dtype))),
        "one_step_rmse": one.reshape(-1, 6).pow(2).mean(0).sqrt().tolist(),
        "pos_err_m": err[..., :3].norm(dim=-1).reshape(-1, H).mean(0).tolist(),
        "ang_err_rad": err[..., 3:].norm(dim=-1).reshape(-1, H).mean(0).tolist(),
    }
