"""Continual adaptation in a control loop: periodic re-adaptation from a sliding window (paper: VA-dagger).

Works for any method of the shared interface (``predictor.Adaptable``).
"""

from __future__ import annotations

import collections

import torch

from ...dataset.contract import COMMAND_HISTORY, Transitions
from ..predictor import Adaptable, Predictor


class ObservedHistory:
    """The pose and the ``COMMAND_HISTORY`` commands before each observed transition, for methods with history
    inputs in a control loop: while each observation leads on from the previous one (its pose is the previous
    next pose, to 1e-5, and the commands kept are finite), the previous observation's pose and the commands
    observed before this one, oldest first; else this pose and zeros (a drive taken to start here at rest)."""

    def __init__(self) -> None:
        self.last: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None
        """the last observation's pose, next pose and the commands before the next one"""

    def __call__(self, pose: torch.Tensor, control: torch.Tensor,
                 next_pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """pose ``(..., 6)``, control ``(..., 2)``, next_pose ``(..., 6)`` of this observation -> previous pose
        ``(..., 6)`` and previous commands ``(..., COMMAND_HISTORY, 2)``."""
        previous, commands = pose, pose.new_zeros(*pose.shape[:-1], COMMAND_HISTORY, 2)
        if self.last is not None and self.last[1].shape == pose.shape:
            led_here = torch.isclose(self.last[1], pose, rtol=0, atol=1e-5).all(-1, keepdim=True)
            previous = torch.where(led_here, self.last[0], pose)
            kept = led_here & torch.isfinite(self.last[2]).flatten(-2).all(-1, keepdim=True)
            commands = torch.where(kept[..., None], self.last[2], commands)
        self.last = (pose, next_pose, torch.cat([commands[..., 1:, :], control[..., None, :].to(commands)], dim=-2))
        return previous, commands


class OnlineAdapter:
    """Re-adapt any method periodically from the most recent samples (VA-dagger for a VA).

    ``observe`` one transition at a time (10 Hz); every ``period`` observations
    alpha is recomputed from the last ``window`` samples (defaults: 50 and 50,
    i.e. the last 5 s every 5 s). Before the first adaptation -- which happens
    as soon as ``min_samples`` are buffered -- ``predictor`` is ``model.prior()``.
    A transition with NaN/Inf is dropped (counted in ``skipped``) rather than
    raising inside a control loop; ``adapt`` itself raises on such data. Each
    sample keeps the pose and the commands before it (:class:`ObservedHistory`,
    or ``previous_pose`` / ``previous_controls`` when given), which methods with
    history inputs read.
    """

    def __init__(self, model: Adaptable, window: int = 50, period: int = 50, min_samples: int = 10):
        if window < 1 or period < 1 or not 1 <= min_samples <= window:
            raise ValueError(f"need window >= 1, period >= 1, 1 <= min_samples <= window; got "
                             f"{window}, {period}, {min_samples}")
        self.model, self.window, self.period, self.min_samples = model, window, period, min_samples
        self.buffer: collections.deque = collections.deque(maxlen=window)
        self.predictor: Predictor = model.prior()
        self.adaptations = 0
        self.skipped = 0
        self._since = 0
        self._history = ObservedHistory()

    def observe(self, pose: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor,
                next_pose: torch.Tensor, previous_pose: torch.Tensor | None = None,
                previous_controls: torch.Tensor | None = None) -> bool:
        """Add one transition ((6,), (2,), (128,), (6,); optional previous pose (6,) and previous commands
        (C, 2), oldest first); returns True if alpha was recomputed."""
        sample = tuple(torch.as_tensor(t, dtype=torch.float32).reshape(-1) for t in
                       (pose, control, embedding, next_pose))
        before, commands = self._history(sample[0], sample[1], sample[3])
        if previous_pose is not None:
            before = torch.as_tensor(previous_pose, dtype=torch.float32).reshape(-1)
        if previous_controls is not None:
            commands = torch.as_tensor(previous_controls, dtype=torch.float32).reshape(-1, 2)
        sample = (*sample, before, commands)
        if not all(bool(torch.isfinite(t).all()) for t in sample):
            self.skipped += 1
            return False
        self.buffer.append(sample)
        self._since += 1
        due = self._since >= self.period if self.adaptations else len(self.buffer) >= self.min_samples
        if due:
            self.readapt()
        return due

    def examples(self) -> Transitions:
        cols = list(zip(*self.buffer))
        return Transitions(*(torch.stack(c) for c in cols))

    def readapt(self) -> Predictor:
        self.predictor = self.model.adapt(self.examples())
        self.adaptations += 1
        self._since = 0
        return self.predictor
