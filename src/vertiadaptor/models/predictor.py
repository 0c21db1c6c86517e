"""The interface every method (VA and the baselines) offers the planner and the evaluation.

    model.adapt(examples: Transitions) -> Predictor
    predictor.predict(state (B, 6), control (B, 2), embedding (B, 128)) -> next world pose (B, 6)
    predictor.rollout(x0 (B, 6), controls (B, T, 2), embeddings (B, T, 128)) -> world poses (B, T+1, 6)

A method that predicts body-frame deltas subclasses :class:`DeltaPredictor`
and implements ``predict_delta`` only; composition with the current pose
(``frames.compose_body_delta``) and the autoregressive rollout are shared.
"""

from __future__ import annotations

import abc
from typing import Protocol, runtime_checkable

import torch

from ..frames import compose_body_delta
from .data import Transitions


@runtime_checkable
class Predictor(Protocol):
    def predict(self, state: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor) -> torch.Tensor:
        """Next world pose ``(B, 6)`` from world pose, control and terrain embedding."""
        ...

    def rollout(self, x0: torch.Tensor, controls: torch.Tensor, embeddings: torch.Tensor) -> torch.Tensor:
        """World poses ``(B, T+1, 6)`` (``[:, 0] == x0``) under the given controls and embeddings."""
        ...


@runtime_checkable
class Adaptable(Protocol):
    def adapt(self, examples: Transitions) -> Predictor:
        ...


class DeltaPredictor(abc.ABC):
    """Predictor from a body-frame delta model (DESIGN.md section 2)."""

    @abc.abstractmethod
    def predict_delta(self, state: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor) -> torch.Tensor:
        """Body-frame delta ``(..., 6)`` for world poses ``(..., 6)``, controls ``(..., 2)``, embeddings ``(..., E)``."""

    def predict(self, state: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor) -> torch.Tensor:
        return compose_body_delta(state, self.predict_delta(state, control, embedding))

    def rollout(self, x0: torch.Tensor, controls: torch.Tensor, embeddings: torch.Tensor) -> torch.Tensor:
        if x0.shape[-1] != 6 or controls.shape[:-2] != x0.shape[:-1] or controls.shape[-1] != 2 \
                or embeddings.shape[:-1] != controls.shape[:-1]:
            raise ValueError(f"rollout expects x0 (B, 6), controls (B, T, 2), embeddings (B, T, E); got "
                             f"{tuple(x0.shape)}, {tuple(controls.shape)}, {tuple(embeddings.shape)}")
        poses = [x0]
        for t in range(controls.shape[-2]):
            poses.append(self.predict(poses[-1], controls[..., t, :], embeddings[..., t, :]))
        return torch.stack(poses, dim=-2)
