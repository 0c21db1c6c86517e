"""The paper's baselines under the shared interface (docs/design.md section 6, paper section IV-C).

Every baseline is one network ``[24, h, h, h, h, 6]`` (ReLU; the architecture
of one VA basis, a ``StackedMLP`` with ``num = 1``) with the same input as VA,
``[s (6), e_elev (8), e_sem (8), steer, speed]``, and the same
:class:`~.conditioning.Conditioning` (embedding compressors trained with the
network, normaliser; network outputs and losses are in units of the target
scale sigma, so losses compare with VA's). Configs: ``baseline_config.py``.

* ``mlp``: the network maps ``s(0) = [0, 0, 0, roll_t, pitch_t, 0]`` and the
  held inputs to the body-frame delta / sigma directly (no ODE).
* ``node``: the network is ds/dt (in sigma/dt), integrated by the same
  hand-written RK4 as VA over dt (= VA with k = 1 and alpha = 1).
* ``maml``: the ``mlp`` network meta-trained with first-order MAML
  (``maml.py``).

``adapt`` fine-tunes (``fine_tuning.py``; the hold-out check in
``holdout.py``, the MLP's closed-form last layer in ``last_layer.py``).
Training uses VA's multi-step rollout loss (``losses.py``: S rollouts of
T_pred steps, sigma-weighted pose error) on all N windows of each world for
``mlp`` / ``node`` (:class:`RolloutObjective`; nothing is adapted during
their training), and on the N_q query windows after inner adaptation on the
N_ex example windows for ``maml``.
"""

from __future__ import annotations

import copy
import dataclasses
import math

import torch
from torch import nn
from torch.func import functional_call

from ...dataset.contract import TrajectoryBatch, Transitions
from ...errors import DegenerateDataError, InputError
from ..adaptation.fine_tuning import FitResult, adapted_parameters, fine_tune
from ..adaptation.settings import FineTuneAdaptation
from ..basis import StackedMLP
from ..conditioning import STATE_DIM, Conditioning, ReadsConditioning, history_source, motion_source
from ..losses import Objective, rollout_loss
from ..normalization import NormalizerStats
from ..predictor import DeltaPredictor, PerProblem, adapting_view
from ..rk4 import rk4_increment
from .config import BaselineConfig, MLPConfig, NODEConfig


class Baseline(ReadsConditioning, nn.Module):
    """One network + the shared conditioning; ``adapt(examples) -> AdaptedBaseline`` (or ``PerProblem``).

    ``forward`` is :meth:`normalized_delta`, so ``torch.func.functional_call``
    evaluates the model at other weights (MAML's fast weights).
    """

    def __init__(self, config: BaselineConfig | None = None, stats: NormalizerStats | None = None):
        super().__init__()
        self.config = config = config or MLPConfig()
        self.net = StackedMLP(1, config.layer_sizes)
        self.conditioning = config.conditioning(stats)
        expected = self.expected_num_parameters(config)
        if self.num_parameters() != expected:
            raise AssertionError(f"{config.method} has {self.num_parameters()} parameters, expected {expected}")

    def _inputs(self, pose: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor,
                previous_pose: torch.Tensor | None, previous_controls: torch.Tensor | None):
        """``Conditioning.inputs`` with the history this baseline reads (``ValueError`` naming it if missing)."""
        name = self.config.method
        return self.conditioning.inputs(pose, control, embedding, motion_source(self.motion_input, previous_pose, name),
                                        history_source(self.command_history, previous_controls, name))

    @property
    def delta_scale(self) -> torch.Tensor:
        """Target scale sigma ``(6,)``."""
        return self.conditioning.delta_scale

    @staticmethod
    def expected_num_parameters(config: BaselineConfig) -> int:
        s = config.layer_sizes
        return sum(i * o + o for i, o in zip(s[:-1], s[1:])) + Conditioning.expected_num_parameters(
            config.embed_hidden, config.use_elevation, config.use_semantic)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def last_layer(self) -> tuple[nn.Parameter, nn.Parameter]:
        return self.net.weights[-1], self.net.biases[-1]

    # ----------------------------------------------------------------- forward
    def features(self, pose: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor,
                 previous_pose: torch.Tensor | None = None,
                 previous_controls: torch.Tensor | None = None) -> torch.Tensor:
        """mlp / maml: activations ``(B, h)`` entering the last layer (poses flattened to B; velocity-aware:
        and previous poses ``(..., 6)``; with a command history: and previous commands ``(..., C, 2)``)."""
        _, held, s0 = self._inputs(pose, control, embedding, previous_pose, previous_controls)
        x = torch.cat([s0, held], dim=-1)
        for w, b in zip(self.net.weights[:-1], self.net.biases[:-1]):
            x = torch.relu(torch.matmul(x, w[0]) + b[0])
        return x

    def normalized_delta(self, pose: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor,
                         previous_pose: torch.Tensor | None = None,
                         previous_controls: torch.Tensor | None = None) -> torch.Tensor:
        """Body-frame delta / sigma ``(..., 6)``: poses ``(..., 6)``, controls ``(..., 2)``, embeddings ``(..., 128)``
        (velocity-aware: and previous poses ``(..., 6)``; with a command history: and previous commands
        ``(..., C, 2)``)."""
        lead, held, s0 = self._inputs(pose, control, embedding, previous_pose, previous_controls)
        if isinstance(self.config, NODEConfig):
            pre = self.net.first_layer_partial(held, STATE_DIM)  # (1, B, h): held inputs, once per step
            rate_scale = self.delta_scale / self.config.dt_s
            out = rk4_increment(lambda s: self.net(s, first_pre=pre) * rate_scale, s0[None],
                                self.config.dt_s)[0] / self.delta_scale
        else:
            out = self.net(torch.cat([s0, held], dim=-1))[0]
        return out.reshape(*lead, STATE_DIM)

    forward = normalized_delta

    def predict_delta(self, pose: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor,
                      params: dict[str, torch.Tensor] | None = None,
                      previous_pose: torch.Tensor | None = None,
                      previous_controls: torch.Tensor | None = None) -> torch.Tensor:
        """Body-frame delta ``(..., 6)``, at the model's weights or at ``params`` (name -> tensor)."""
        args = (pose, control, embedding, previous_pose, previous_controls)
        out = self(*args) if params is None else functional_call(self, params, args)
        return out * self.delta_scale

    def motion_delta(self, pose: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor,
                     previous_pose: torch.Tensor | None = None,
                     previous_controls: torch.Tensor | None = None) -> torch.Tensor:
        """:meth:`predict_delta` at the model's weights in the ``losses.DeltaFn`` form (the history by keyword)."""
        return self.predict_delta(pose, control, embedding, previous_pose=previous_pose,
                                  previous_controls=previous_controls)

    def example_loss(self, examples: Transitions, params: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """One-step loss: mean over samples, sum over outputs, of (pred/sigma - y/sigma)^2."""
        args = (examples.pose, examples.control, examples.embedding, examples.previous_pose,
                examples.previous_controls)
        pred = self(*args) if params is None else functional_call(self, params, args)
        return (pred - self.conditioning.normalized_targets(examples.pose, examples.next_pose)).pow(2).sum(-1).mean()

    # ----------------------------------------------------------------- adaptation
    def with_adaptation(self, adaptation: FineTuneAdaptation) -> "Baseline":
        """This model (weights shared, not copied) adapting per ``adaptation`` instead of its config's (of the
        same type: an ``MLPAdaptation`` for the MLP)."""
        return adapting_view(self, dataclasses.replace(self.config, adaptation=adaptation))

    def adapt(self, examples: Transitions, max_steps: int | None = None) -> "AdaptedBaseline | PerProblem":
        """Fine-tune on ``examples`` per the method and config (``fine_tuning.py``); returns a new predictor
        (the model is unchanged).

        Examples ``(M, ·)`` give an :class:`AdaptedBaseline`; ``(P, M, ·)`` fine-tune P copies, one per
        problem, as a ``PerProblem``. ``max_steps`` overrides the config's budget. An empty buffer raises
        ``DegenerateDataError``.
        """
        if examples.pose.dim() == 3:
            return PerProblem([self.adapt(examples.problem(i), max_steps) for i in range(examples.pose.shape[0])])
        if examples.pose.dim() != 2:
            raise ValueError(f"examples must be (M, ·) or (P, M, ·), got pose {tuple(examples.pose.shape)}")
        if len(examples) < 1:
            raise DegenerateDataError("adaptation needs at least one example transition: give a longer buffer")
        examples.check_finite()
        fast, result = fine_tune(self, examples, self.config.adaptation.steps if max_steps is None else max_steps)
        return AdaptedBaseline(fast, result)

    def prior(self) -> "AdaptedBaseline":
        """The trained (meta-)model without adaptation."""
        return AdaptedBaseline(self, FitResult(0, 0, math.nan, math.nan))

    def load_adapted_state(self, state: dict[str, torch.Tensor]) -> "AdaptedBaseline":
        """The :class:`AdaptedBaseline` of :meth:`AdaptedBaseline.adapted_state`: a copy of this model with
        ``state``'s parameters (``fine_tuning.adapted_parameters``; ``adapt_steps`` 0, the steps are not
        stored); InputError for other names or shapes, or non-finite values."""
        fast = copy.deepcopy(self).eval()
        params = adapted_parameters(fast)
        want = {n: tuple(p.shape) for n, p in params.items()}
        got = {n: tuple(t.shape) for n, t in state.items()}
        if got != want or not all(bool(torch.isfinite(t).all()) for t in state.values()):
            raise InputError(f"a {self.config.method} adapts {len(want)} finite tensors "
                             f"({', '.join(f'{n} {s}' for n, s in want.items())}), got "
                             f"{', '.join(f'{n} {s}' for n, s in got.items()) or 'nothing'}")
        with torch.no_grad():
            for p in fast.parameters():
                p.requires_grad_(False)
            for n, p in params.items():
                p.copy_(state[n])
        return AdaptedBaseline(fast, FitResult(0, 0, math.nan, math.nan))


class AdaptedBaseline(DeltaPredictor):
    """A fine-tuned (or the unadapted) baseline network: ``predict`` / ``rollout`` of the shared interface.

    ``adapt_steps``: gradient steps behind the returned weights (0: the unadapted model won on the held-out
    part, or a closed form); ``steps_run``: gradient steps computed (the cost); ``loss_first`` / ``loss_last``:
    adaptation loss at the first step and mean over the last early-stop window; ``holdout_steps`` /
    ``holdout_losses``: the held-out checks (step 0: the unadapted model); ``fit``: all of it (:class:`FitResult`).
    """

    def __init__(self, model: Baseline, fit: FitResult):
        self.model, self.fit = model, fit
        self.motion_input, self.command_history = model.motion_input, model.command_history
        self.adapt_steps, self.steps_run = fit.steps, fit.steps_run
        self.loss_first, self.loss_last = fit.loss_first, fit.loss_last
        self.holdout_steps, self.holdout_losses = fit.holdout_steps, fit.holdout_losses

    def adapted_state(self) -> dict[str, torch.Tensor]:
        """The adapted parameters (``fine_tuning.adapted_parameters``), name -> tensor (``Baseline.load_adapted_state``
        reads them back)."""
        return {n: p.detach().clone() for n, p in adapted_parameters(self.model).items()}

    def predict_delta(self, state: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor,
                      previous_pose: torch.Tensor | None = None,
                      previous_controls: torch.Tensor | None = None) -> torch.Tensor:
        dev = self.model.delta_scale.device
        previous, commands = (None if h is None else h.to(dev) for h in (previous_pose, previous_controls))
        return self.model.predict_delta(state.to(dev), control.to(dev), embedding.to(dev),
                                        previous_pose=previous, previous_controls=commands).to(state.dtype)


class RolloutObjective(Objective):
    """mlp / node: the rollout loss on all N windows of every world (nothing is adapted in training)."""

    def loss(self, batch: TrajectoryBatch, generator: torch.Generator) -> torch.Tensor:
        cfg = self.model.config
        return rollout_loss(self.model.motion_delta, self.scale, batch, self.cfg.horizon,
                            self.cfg.rollouts_per_query, generator,
                            cfg.command_history if cfg.reads_history else None)
