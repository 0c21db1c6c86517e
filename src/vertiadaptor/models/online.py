"""Continual adaptation in a control loop: periodic re-adaptation from a sliding window (paper: VA-dagger).

Works for any method of the shared interface (``predictor.Adaptable``).
"""

from __future__ import annotations

import collections

import torch

from ..dataset.contract import Transitions
from .predictor import Adaptable, Predictor


class OnlineAdapter:
    """Re-adapt any method periodically from the most recent samples (VA-dagger for a VA).

    ``observe`` one transition at a time (10 Hz); every ``period`` observations
    alpha is recomputed from the last ``window`` samples (defaults: 50 and 50,
    i.e. the last 5 s every 5 s). Before the first adaptation -- which happens
    as soon as ``min_samples`` are buffered -- ``predictor`` is ``model.prior()``.
    A transition with NaN/Inf is dropped (counted in ``skipped``) rather than
    raising inside a control loop; ``adapt`` itself raises on such data.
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

    def observe(self, pose: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor,
                next_pose: torch.Tensor) -> bool:
        """Add one transition ((6,), (2,), (128,), (6,)); returns True if alpha was recomputed."""
        sample = tuple(torch.as_tensor(t, dtype=torch.float32).reshape(-1) for t in
                       (pose, control, embedding, next_pose))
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
