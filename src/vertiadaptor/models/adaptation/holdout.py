"""The hold-out check of fine-tuning: the last part of a buffer, never trained on, scores the weights.

With ``adaptation.holdout > 0`` (``baseline_config.py``) adaptation trains on the
first part of the buffer and measures :func:`holdout_loss` on the rest
(rollouts from every held-out step, sigma-weighted as in training), so that
it can stop and keep the best weights seen, the unadapted model included; the
evaluation reports the same check for every adapted baseline.
"""

from __future__ import annotations

import torch
from torch import nn

from ...dataset.contract import Transitions
from ...errors import DegenerateDataError
from ..losses import rollout_errors, weighted_loss


def split_holdout(examples: Transitions, fraction: float) -> tuple[Transitions, Transitions | None]:
    """(training part, held-out part = the last ``round(fraction * M)`` transitions, at least one); no holdout
    (None) for ``fraction = 0``."""
    if fraction <= 0:
        return examples, None
    m = len(examples)
    n_held = max(1, round(fraction * m))
    if m - n_held < 1:
        raise DegenerateDataError(f"adaptation.holdout {fraction} leaves no training example in a buffer of "
                                  f"{m} transitions: give a longer buffer or a smaller adaptation.holdout")
    return examples.slice(slice(0, m - n_held)), examples.slice(slice(m - n_held, None))


def holdout_windows(held: Transitions, horizon: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rollout windows of ``held`` ``(n, ·)``: one from every step whose next ``T`` transitions are contiguous
    (``next_pose[t] == pose[t + 1]``), ``T = horizon``, or shorter where no window of that length exists.
    Returns poses ``(W, T+1, 6)``, controls ``(W, T, 2)``, embeddings ``(W, T, E)``."""
    idx = contiguous_window_index(held, horizon)
    poses = torch.cat([held.pose[idx], held.next_pose[idx[:, -1:]]], dim=1)
    return poses, held.control[idx], held.embedding[idx]


def contiguous_window_index(held: Transitions, horizon: int) -> torch.Tensor:
    """The transitions ``(W, T)`` of the windows of ``held`` ``(n, ·)``: one from every step whose next ``T``
    transitions are contiguous, ``T = horizon`` or shorter where no window of that length exists."""
    n = len(held)
    joined = torch.isclose(held.next_pose[:-1], held.pose[1:], rtol=1e-6, atol=1e-6).all(-1)
    run = torch.cat([joined.new_zeros(1, dtype=torch.long), (~joined).long().cumsum(0)])  # segment id per step
    for T in range(min(horizon, n), 0, -1):
        starts = torch.nonzero(run[:n - T + 1] == run[T - 1:]).flatten()
        if len(starts):
            break
    return starts[:, None] + torch.arange(T, device=starts.device)


@torch.no_grad()
def holdout_loss(model: nn.Module, held: Transitions, horizon: int) -> float:
    """Sigma-weighted rollout loss (``losses.weighted_loss``: sum over steps and DoFs, mean over windows) of
    ``model`` (a baseline: ``motion_delta``, ``delta_scale``, ``motion_input``) on the :func:`holdout_windows` of
    ``held`` (velocity-aware: from the pose before each window; with a command history: from the commands
    before it)."""
    first = contiguous_window_index(held, horizon)[:, 0]
    previous = held.previous_pose[first] if model.motion_input else None
    commands = held.previous_controls[first] if model.command_history and held.previous_controls is not None \
        else None
    return float(weighted_loss(rollout_errors(model.motion_delta, *holdout_windows(held, horizon), previous,
                                              commands), model.delta_scale))
