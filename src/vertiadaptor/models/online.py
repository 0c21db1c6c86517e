"""Continual adaptation in a control loop: periodic re-adaptation from a sliding window (paper: VA-dagger).

Works for any method of the shared interface (``predictor.Adaptable``).
"""

from __future__ import annotations

import collections

import torch

from ..dataset.contract import Transitions
from .predictor import Adaptable, Predictor


class PreviousPoses:
    """The pose before each observed transition, for velocity-aware methods in a control loop: the pose of
    the previous observation when that one led here (its next pose is this pose, to 1e-5), else this pose
    (the vehicle taken to be at rest)."""

    def __init__(self) -> None:
        self.last: tuple[torch.Tensor, torch.Tensor] | None = None

    def __call__(self, pose: torch.Tensor, next_pose: torch.Tensor) -> torch.Tensor:
        """pose, next_pose ``(..., 6)`` of this observation -> previous pose ``(..., 6)``."""
        previous = pose
        if self.last is not None and self.last[1].shape == pose.shape:
            led_here = torch.isclose(self.last[1], pose, rtol=0, atol=1e-5).all(-1, keepdim=True)
            previous = torch.where(led_here, self.last[0], pose)
        self.last = (pose, next_pose)
        return previous


class OnlineAdapter:
    """Re-adapt any method periodically from the most recent samples (VA-dagger for a VA).

    ``observe`` one transition at a time (10 Hz); every ``period`` observations
    alpha is recomputed from the last ``window`` samples (defaults: 50 and 50,
    i.e. the last 5 s every 5 s). Before the first adaptation -- which happens
    as soon as ``min_samples`` are buffered -- ``predictor`` is ``model.prior()``.
    A transition with NaN/Inf is dropped (counted in ``skipped``) rather than
    raising inside a control loop; ``adapt`` itself raises on such data. Each
    sample keeps the pose before it (:class:`PreviousPoses`, or ``previous_pose``
    when given), which velocity-aware methods read.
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
        self._previous = PreviousPoses()

    def observe(self, pose: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor,
                next_pose: torch.Tensor, previous_pose: torch.Tensor | None = None) -> bool:
        """Add one transition ((6,), (2,), (128,), (6,); optional previous pose (6,)); returns True if alpha
        was recomputed."""
        sample = tuple(torch.as_tensor(t, dtype=torch.float32).reshape(-1) for t in
                       (pose, control, embedding, next_pose))
        before = self._previous(sample[0], sample[3]) if previous_pose is None else \
            torch.as_tensor(previous_pose, dtype=torch.float32).reshape(-1)
        sample = (*sample, before)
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
