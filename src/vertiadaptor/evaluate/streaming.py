"""Streaming evaluation: predict-then-update along one drive whose surface may change.

At every step t of a contiguous drive (10 Hz) each adaptation mode rolls its
*current* predictor out ``horizon`` steps from the logged pose ``x_t`` (and the
pose before it) under the logged controls and terrain codes, scores the
squared 6-DoF pose error against ``x_{t+1..t+H}`` (the paper's MSE over the
window), and only then observes transition t:

* ``once`` (VA*): adapted on the first ``buffer`` transitions, then fixed;
* ``dagger`` (VA-dagger, :class:`~vertiadaptor.models.OnlineAdapter`): the last
  ``window`` transitions every ``period``;
* ``rls`` (VA-double-dagger, :class:`~vertiadaptor.models.RLSAdapter`): from
  VA* on the first ``buffer`` transitions, updated every transition.

Scoring starts after the buffer, so every mode has seen the same data when its
first window is scored.
"""

from __future__ import annotations

import torch

from ..dataset.contract import Transitions
from ..errors import DegenerateDataError
from ..models import VA, OnlineAdapter, RLSAdapter, RLSConfig
from ..models.losses import pose_error

STREAM_MODES = ("once", "dagger", "rls")


@torch.no_grad()
def stream_errors(model: VA, drive: Transitions, buffer: int, horizon: int = 8, rls: RLSConfig | None = None,
                  window: int = 50, period: int = 50) -> dict[str, torch.Tensor]:
    """Per mode (:data:`STREAM_MODES`), the rollout MSE ``(M - buffer - horizon + 1,)`` at steps
    ``t = buffer .. M - horizon`` of a contiguous ``drive`` ``(M, ·)`` with previous poses.

    A drive too short for the buffer, or a buffer whose least squares is degenerate (too few or constant
    transitions for the model's ridge), raises ``DegenerateDataError``."""
    M = len(drive)
    if drive.previous_pose is None:
        raise ValueError("streaming needs a drive with previous poses (Transitions.previous_pose)")
    if not 1 <= buffer <= M - horizon:
        raise DegenerateDataError(f"a drive of {M} transitions has no room for a buffer of {buffer} and {horizon}-step "
                                  "rollouts after it: give a longer drive, or a buffer of 1 .. M - horizon")
    start = drive.slice(slice(0, buffer))
    once = model.adapt(start)
    dagger = OnlineAdapter(model, window=window, period=period, min_samples=min(10, window))
    recursive = RLSAdapter(model, rls, examples=start)
    for t in range(buffer):
        dagger.observe(drive.pose[t], drive.control[t], drive.embedding[t], drive.next_pose[t],
                       drive.previous_pose[t])
    truth = torch.cat([drive.pose, drive.next_pose[-1:]])  # poses 0 .. M
    errors: dict[str, list[float]] = {mode: [] for mode in STREAM_MODES}
    for t in range(buffer, M - horizon + 1):
        steps = slice(t, t + horizon)
        for mode, predictor in (("once", once), ("dagger", dagger.predictor), ("rls", recursive.predictor)):
            traj = predictor.rollout(drive.pose[t], drive.control[steps], drive.embedding[steps],
                                     previous_pose=drive.previous_pose[t])
            errors[mode].append(float(pose_error(traj[1:], truth[t + 1:t + horizon + 1]).pow(2).mean()))
        for adapter in (dagger, recursive):
            adapter.observe(drive.pose[t], drive.control[t], drive.embedding[t], drive.next_pose[t],
                            drive.previous_pose[t])
    return {mode: torch.tensor(e) for mode, e in errors.items()}
