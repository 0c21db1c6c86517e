"""The interface every method (VA and the baselines) offers the planner and the evaluation.

    model.adapt(examples: Transitions) -> Predictor     examples (M, ·), or (P, M, ·) for P problems
    model.prior() -> Predictor                          the model before any adaptation data
    model.delta_scale                                   target scale sigma (6,) the losses are measured in
    model.motion_input, model.command_history           what it reads before the step (as do its predictors):
                                                        its ``ConditioningConfig``'s (the bicycle: the pose only)
    predictor.predict(state (B, 6), control (B, 2), embedding (B, 128)) -> next world pose (B, 6)
    predictor.rollout(x0 (B, 6), controls (B, T, 2), embeddings (B, T, 128)) -> world poses (B, T+1, 6)
    predictor.adapt_steps                               gradient steps adaptation took (0: closed form)
    predictor.adapted_state() -> dict[str, Tensor]      what adaptation produced (VA: alpha; a baseline: its
                                                        adapted parameters), for a safetensors file
    model.load_adapted_state(state) -> Predictor        the adapted predictor back from that state

``predict`` and ``rollout`` also take an optional ``previous_pose`` ``(B, 6)``:
the world pose one step before ``state`` / ``x0``. Pose-only methods ignore
it; velocity-aware ones (``motion_input = True``: ``va-vel``, ``node-vel``)
read the previous step's motion from it (None: at rest), and in a rollout feed
each predicted step's motion into the next step, so the rollout stays open
loop from the start state. They take an optional ``previous_controls``
``(B, C, 2)`` too: the commands applied before ``state`` / ``x0``, oldest
first. Methods with a command history of n (``-hist``) read the last n (and
need them); in a rollout the commands before step j are the given ones
followed by the rollout's own first j controls (``contract.commands_before``).

Examples with a leading problem dim P (e.g. F worlds) give one predictor for
all P problems, applied to states ``(P, B, 6)``. A method that predicts
body-frame deltas subclasses :class:`DeltaPredictor` and implements
``predict_delta`` only; composition with the current pose
(``frames.compose_body_delta``) and the autoregressive rollout are shared. A
method that can only adapt to one problem at a time wraps its per-problem
predictors in :class:`PerProblem`.
"""

from __future__ import annotations

import abc
import copy
import dataclasses
from typing import Protocol, Sequence, TypeVar, runtime_checkable

import torch

from ..dataset.contract import Transitions, commands_before
from ..errors import ConfigError
from ..frames import compose_body_delta


@runtime_checkable
class Predictor(Protocol):
    adapt_steps: int
    motion_input: bool
    """reads the previous pose (the previous step's motion)"""
    command_history: int
    """reads the last n commands before the step"""

    def predict(self, state: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor,
                previous_pose: torch.Tensor | None = None,
                previous_controls: torch.Tensor | None = None) -> torch.Tensor:
        """Next world pose ``(B, 6)`` from world pose, control and terrain embedding."""
        ...

    def rollout(self, x0: torch.Tensor, controls: torch.Tensor, embeddings: torch.Tensor,
                previous_pose: torch.Tensor | None = None,
                previous_controls: torch.Tensor | None = None) -> torch.Tensor:
        """World poses ``(B, T+1, 6)`` (``[:, 0] == x0``) under the given controls and embeddings."""
        ...


@runtime_checkable
class Adaptable(Protocol):
    delta_scale: torch.Tensor
    motion_input: bool
    """reads the previous pose, as its predictors do"""
    command_history: int
    """reads the last n commands before the step, as its predictors do"""

    def adapt(self, examples: Transitions) -> Predictor:
        ...

    def prior(self) -> Predictor:
        ...


def _check_rollout_shapes(x0: torch.Tensor, controls: torch.Tensor, embeddings: torch.Tensor) -> None:
    if x0.shape[-1] != 6 or controls.shape[:-2] != x0.shape[:-1] or controls.shape[-1] != 2 \
            or embeddings.shape[:-1] != controls.shape[:-1]:
        raise ValueError(f"rollout expects x0 (B, 6), controls (B, T, 2), embeddings (B, T, E); got "
                         f"{tuple(x0.shape)}, {tuple(controls.shape)}, {tuple(embeddings.shape)}")


class DeltaPredictor(abc.ABC):
    """Predictor from a body-frame delta model (docs/design.md section 2).

    With ``motion_input = True``, ``predict_delta`` takes a fourth argument,
    the previous world pose ``(..., 6)`` (``state`` itself when none is given:
    at rest); with ``command_history = n > 0`` the keyword
    ``previous_controls``, the commands before the step ``(..., C, 2)`` (the
    model reads the last n and raises without them). ``rollout`` passes each
    step's start pose as the next step's previous pose and the given commands
    followed by its own earlier controls as the next step's previous commands.
    """

    adapt_steps: int = 0
    motion_input: bool = False
    command_history: int = 0

    @abc.abstractmethod
    def predict_delta(self, state: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor) -> torch.Tensor:
        """Body-frame delta ``(..., 6)`` for world poses ``(..., 6)``, controls ``(..., 2)``, embeddings ``(..., E)``."""

    def predict(self, state: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor,
                previous_pose: torch.Tensor | None = None,
                previous_controls: torch.Tensor | None = None) -> torch.Tensor:
        motion = (state if previous_pose is None else previous_pose,) if self.motion_input else ()
        commands = {"previous_controls": previous_controls} if self.command_history else {}
        return compose_body_delta(state, self.predict_delta(state, control, embedding, *motion, **commands))

    def rollout(self, x0: torch.Tensor, controls: torch.Tensor, embeddings: torch.Tensor,
                previous_pose: torch.Tensor | None = None,
                previous_controls: torch.Tensor | None = None) -> torch.Tensor:
        _check_rollout_shapes(x0, controls, embeddings)
        commands = None if not self.command_history or previous_controls is None else \
            commands_before(previous_controls, controls, min(previous_controls.shape[-2], self.command_history))
        poses, previous = [x0], previous_pose
        for t in range(controls.shape[-2]):
            poses.append(self.predict(poses[-1], controls[..., t, :], embeddings[..., t, :], previous,
                                      None if commands is None else commands[..., t, :, :]))
            previous = poses[-2]
        return torch.stack(poses, dim=-2)


class PerProblem:
    """P predictors of one model, one per leading problem index: states ``(P, B..., 6)``; ``adapt_steps`` is their
    sum, what they read before the step (``motion_input``, ``command_history``) the first one's."""

    def __init__(self, predictors: Sequence[Predictor]):
        self.predictors = list(predictors)
        self.adapt_steps = sum(p.adapt_steps for p in self.predictors)
        self.motion_input, self.command_history = self.predictors[0].motion_input, self.predictors[0].command_history

    def _check(self, x: torch.Tensor) -> None:
        if x.shape[0] != len(self.predictors):
            raise ValueError(f"states lead with {x.shape[0]} problems, predictor has {len(self.predictors)}")

    def predict(self, state: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor,
                previous_pose: torch.Tensor | None = None,
                previous_controls: torch.Tensor | None = None) -> torch.Tensor:
        self._check(state)
        history = (previous_pose, previous_controls)
        return torch.stack([p.predict(state[i], control[i], embedding[i], *_problem(i, *history))
                            for i, p in enumerate(self.predictors)])

    def rollout(self, x0: torch.Tensor, controls: torch.Tensor, embeddings: torch.Tensor,
                previous_pose: torch.Tensor | None = None,
                previous_controls: torch.Tensor | None = None) -> torch.Tensor:
        self._check(x0)
        history = (previous_pose, previous_controls)
        return torch.stack([p.rollout(x0[i], controls[i], embeddings[i], *_problem(i, *history))
                            for i, p in enumerate(self.predictors)])


def _problem(index: int, *history: torch.Tensor | None) -> list[torch.Tensor | None]:
    """Problem ``index`` of each optional history tensor (previous poses, previous commands)."""
    return [None if h is None else h[index] for h in history]


ModelT = TypeVar("ModelT", bound=torch.nn.Module)


def adapting_view(model: ModelT, config) -> ModelT:
    """``model`` (weights shared, not copied) with ``config``, which may differ from ``model.config`` in its
    ``adaptation`` field only, of the same type: what a model's ``with_adaptation`` returns."""
    if type(config) is not type(model.config) or type(config.adaptation) is not type(model.config.adaptation):
        raise ConfigError(f"{type(model).__name__} of {type(model.config).__name__} adapts with a "
                          f"{type(model.config.adaptation).__name__}, not a {type(config).__name__} with a "
                          f"{type(config.adaptation).__name__}")
    differ = [f.name for f in dataclasses.fields(config) if f.name != "adaptation"
              and getattr(config, f.name) != getattr(model.config, f.name)]
    if differ:
        raise ConfigError(f"with_adaptation changes the adaptation settings only, not {', '.join(differ)}")
    view = copy.copy(model)  # a new module object over the same parameter and buffer dicts
    view.config = config
    return view
