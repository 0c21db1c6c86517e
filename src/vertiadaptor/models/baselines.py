"""The paper's baselines under the shared interface (DESIGN.md section 6, paper section IV-C).

Every baseline is one network ``[24, h, h, h, h, 6]`` (ReLU; the architecture
of one VA basis, a ``StackedMLP`` with ``num = 1``) with the same input as VA,
``[s (6), e_elev (8), e_sem (8), steer, speed]``, and the same
:class:`~.conditioning.Conditioning` (embedding compressors trained with the
network, normaliser; network outputs and losses are in units of the target
scale sigma, so losses compare with VA's):

* ``mlp`` (:class:`MLPConfig`): the network maps ``s(0) = [0, 0, 0, roll_t,
  pitch_t, 0]`` and the held inputs to the body-frame delta / sigma directly
  (no ODE). ``adapt`` fine-tunes the last layer only (Adam, lr 5e-3, up to
  40,000 steps).
* ``node`` (:class:`NODEConfig`): the network is ds/dt (in sigma/dt),
  integrated by the same hand-written RK4 as VA over dt (= VA with k = 1 and
  alpha = 1). ``adapt`` fine-tunes all weights (Adam, lr 5e-3, up to 500 steps).
* ``maml`` (:class:`MAMLConfig`): the ``mlp`` network meta-trained with
  first-order MAML (:class:`MAMLObjective`). ``adapt`` runs the same inner SGD
  (lr 5e-3) on all weights, up to 20,000 steps.

Adaptation minimises the one-step loss on the examples: mean over samples,
sum over the six outputs, of ``(pred/sigma - y/sigma)^2`` (the residual that
VA's least squares minimises). It stops early when the mean loss over a
window of ``adapt_window`` steps improves on the previous window's by less
than ``adapt_tol`` (relative); the adapted predictor reports the steps taken.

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
from typing import Callable, ClassVar

import torch
from torch import nn
from torch.func import functional_call

from ..dataset.contract import TrajectoryBatch, Transitions
from ..errors import ConfigError, DivergedError
from .basis import StackedMLP
from .conditioning import INPUT_DIM, STATE_DIM, Conditioning
from .config import TrainConfig
from .losses import Objective, rollout_loss
from .normalization import NormalizerStats
from .predictor import DeltaPredictor, PerProblem
from .rk4 import rk4_increment
from .va import VAConfig


@dataclasses.dataclass
class BaselineConfig:
    """Architecture and adaptation settings shared by the baselines (defaults: the paper's)."""

    method: ClassVar[str]
    adapt_optimizer: ClassVar[type[torch.optim.Optimizer]] = torch.optim.Adam

    hidden: int = 313
    """hidden width; 313 = floor(64 sqrt 24), the width of one VA basis at k = 24"""
    hidden_layers: int = 4
    """hidden layers of the network"""
    embed_hidden: int = 64
    """hidden width of the 64 -> 8 embedding compressors"""
    use_elevation: bool = True
    """condition on the elevation code (off: zeros, the ablation)"""
    use_semantic: bool = True
    """condition on the semantic code (off: zeros, the ablation)"""
    dt_s: float = 0.1
    """model step, s"""
    adapt_lr: float = 5e-3
    """adaptation learning rate"""
    adapt_steps: int = 40_000
    """adaptation step budget (the paper's: mlp 40,000, node 500, maml 20,000)"""
    adapt_window: int = 50
    """early stop: compare the mean example loss of consecutive windows of this many steps"""
    adapt_tol: float = 1e-3
    """early stop when a window's mean loss improves on the previous one's by less than this fraction"""

    def __post_init__(self) -> None:
        if self.hidden < 1 or self.hidden_layers < 1 or self.embed_hidden < 1 or self.dt_s <= 0 \
                or self.adapt_lr <= 0 or self.adapt_window < 1 or self.adapt_tol < 0 or self.adapt_steps < 0:
            raise ConfigError(f"invalid {type(self).__name__}: need hidden, hidden_layers, embed_hidden, "
                              f"adapt_window >= 1, dt_s, adapt_lr > 0, adapt_tol, adapt_steps >= 0; got {self}")

    @property
    def layer_sizes(self) -> list[int]:
        return [INPUT_DIM] + [self.hidden] * self.hidden_layers + [STATE_DIM]

    @classmethod
    def preset(cls, name: str) -> "BaselineConfig":
        """The width of one VA basis of the same preset; adaptation budgets: the paper's for ``paper``,
        /10 (at least 500) for ``demo``, /100 (at least 50) for ``tiny``."""
        va = VAConfig.preset(name)
        paper = cls().adapt_steps
        budget = {"paper": paper, "demo": max(paper // 10, 500), "tiny": max(paper // 100, 50)}[name]
        return cls(hidden=va.hidden_dim, hidden_layers=va.hidden_layers, embed_hidden=va.embed_hidden,
                   dt_s=va.dt_s, adapt_steps=budget, adapt_window=50 if name == "paper" else 20,
                   **cls._preset_extra(name))

    @classmethod
    def _preset_extra(cls, name: str) -> dict:
        return {}


@dataclasses.dataclass
class MLPConfig(BaselineConfig):
    """MLP: one step maps to the delta; adaptation fine-tunes the last layer."""

    method: ClassVar[str] = "mlp"


@dataclasses.dataclass
class NODEConfig(BaselineConfig):
    """Neural ODE: one network integrated by RK4; adaptation fine-tunes all weights."""

    method: ClassVar[str] = "node"

    adapt_steps: int = 500
    """adaptation step budget (the paper's: 500)"""


@dataclasses.dataclass
class MAMLConfig(BaselineConfig):
    """First-order MAML over the MLP network; adaptation runs the inner SGD on all weights."""

    method: ClassVar[str] = "maml"
    adapt_optimizer: ClassVar[type[torch.optim.Optimizer]] = torch.optim.SGD

    adapt_steps: int = 20_000
    """adaptation step budget (the paper's: 20,000)"""
    inner_steps: int = 5
    """inner SGD steps per world during meta-training"""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.inner_steps < 1:
            raise ConfigError(f"inner_steps must be >= 1, got {self.inner_steps}")

    @classmethod
    def _preset_extra(cls, name: str) -> dict:
        return {"inner_steps": 2 if name == "tiny" else 5}


class Baseline(nn.Module):
    """One network + the shared conditioning; ``adapt(examples) -> AdaptedBaseline`` (or ``PerProblem``).

    ``forward`` is :meth:`normalized_delta`, so ``torch.func.functional_call``
    evaluates the model at other weights (MAML's fast weights).
    """

    def __init__(self, config: BaselineConfig | None = None, stats: NormalizerStats | None = None):
        super().__init__()
        self.config = config = config or MLPConfig()
        self.net = StackedMLP(1, config.layer_sizes)
        self.conditioning = Conditioning(config.embed_hidden, config.use_elevation, config.use_semantic, stats)
        expected = self.expected_num_parameters(config)
        if self.num_parameters() != expected:
            raise AssertionError(f"{config.method} has {self.num_parameters()} parameters, expected {expected}")

    @property
    def method(self) -> str:
        return self.config.method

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
    def features(self, pose: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor) -> torch.Tensor:
        """mlp / maml: activations ``(B, h)`` entering the last layer (poses flattened to B)."""
        _, held, s0 = self.conditioning.inputs(pose, control, embedding)
        x = torch.cat([s0, held], dim=-1)
        for w, b in zip(self.net.weights[:-1], self.net.biases[:-1]):
            x = torch.relu(torch.matmul(x, w[0]) + b[0])
        return x

    def normalized_delta(self, pose: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor) -> torch.Tensor:
        """Body-frame delta / sigma ``(..., 6)``: poses ``(..., 6)``, controls ``(..., 2)``, embeddings ``(..., 128)``."""
        lead, held, s0 = self.conditioning.inputs(pose, control, embedding)
        if self.config.method == "node":
            pre = self.net.first_layer_partial(held, STATE_DIM)  # (1, B, h): held inputs, once per step
            rate_scale = self.delta_scale / self.config.dt_s
            out = rk4_increment(lambda s: self.net(s, first_pre=pre) * rate_scale, s0[None],
                                self.config.dt_s)[0] / self.delta_scale
        else:
            out = self.net(torch.cat([s0, held], dim=-1))[0]
        return out.reshape(*lead, STATE_DIM)

    forward = normalized_delta

    def predict_delta(self, pose: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor,
                      params: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """Body-frame delta ``(..., 6)``, at the model's weights or at ``params`` (name -> tensor)."""
        out = self(pose, control, embedding) if params is None else \
            functional_call(self, params, (pose, control, embedding))
        return out * self.delta_scale

    def example_loss(self, examples: Transitions, params: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """One-step loss: mean over samples, sum over outputs, of (pred/sigma - y/sigma)^2."""
        args = (examples.pose, examples.control, examples.embedding)
        pred = self(*args) if params is None else functional_call(self, params, args)
        return (pred - self.conditioning.normalized_targets(examples.pose, examples.next_pose)).pow(2).sum(-1).mean()

    # ----------------------------------------------------------------- adaptation
    def adapt(self, examples: Transitions, max_steps: int | None = None) -> "AdaptedBaseline | PerProblem":
        """Fine-tune on ``examples`` per the method; returns a new predictor (the model is unchanged).

        Examples ``(M, ·)`` give an :class:`AdaptedBaseline`; ``(P, M, ·)`` fine-tune P copies, one per
        problem, as a ``PerProblem``. ``max_steps`` overrides the config's budget.
        """
        if examples.pose.dim() == 3:
            return PerProblem([self.adapt(Transitions(examples.pose[i], examples.control[i], examples.embedding[i],
                                                      examples.next_pose[i]), max_steps)
                               for i in range(examples.pose.shape[0])])
        if examples.pose.dim() != 2:
            raise ValueError(f"examples must be (M, ·) or (P, M, ·), got pose {tuple(examples.pose.shape)}")
        if len(examples) < 1:
            raise ValueError("adaptation needs at least one example transition")
        examples.check_finite()
        ex = examples.to(self.delta_scale.device)
        budget = self.config.adapt_steps if max_steps is None else max_steps
        fast = copy.deepcopy(self).eval()
        for p in fast.parameters():
            p.requires_grad_(False)
        with torch.enable_grad():
            if self.config.method == "mlp":  # last layer only: features are fixed, computed once
                with torch.no_grad():
                    feats = fast.features(ex.pose, ex.control, ex.embedding)
                    y = fast.conditioning.normalized_targets(ex.pose, ex.next_pose)
                w, b = fast.last_layer()
                params = [w, b]
                loss_fn = lambda: (torch.matmul(feats, w[0]) + b[0] - y).pow(2).sum(-1).mean()  # noqa: E731
            else:
                params = list(fast.parameters())
                loss_fn = lambda: fast.example_loss(ex)  # noqa: E731
            for p in params:
                p.requires_grad_(True)
            opt = self.config.adapt_optimizer(params, lr=self.config.adapt_lr)
            steps, first, last = fit(loss_fn, opt, budget, self.config.adapt_window, self.config.adapt_tol)
        for p in fast.parameters():
            p.requires_grad_(False)
        return AdaptedBaseline(fast, steps, first, last)

    def prior(self) -> "AdaptedBaseline":
        """The trained (meta-)model without adaptation."""
        return AdaptedBaseline(self, 0, float("nan"), float("nan"))


def fit(loss_fn: Callable[[], torch.Tensor], opt: torch.optim.Optimizer, budget: int, window: int,
        tol: float) -> tuple[int, float, float]:
    """Minimise ``loss_fn`` with ``opt`` for at most ``budget`` steps, stopping early when the mean loss
    of a window of ``window`` steps improves on the previous window's by less than ``tol`` (relative).
    Returns (steps taken, first loss, mean loss of the last window)."""
    steps, first, prev, acc, n = 0, float("nan"), None, 0.0, 0
    last = float("nan")
    while steps < budget:
        opt.zero_grad(set_to_none=True)
        loss = loss_fn()
        value = float(loss.detach())
        if not math.isfinite(value):
            raise DivergedError(f"adaptation loss is {value} at step {steps}")
        loss.backward()
        opt.step()
        if steps == 0:
            first = value
        steps += 1
        acc, n = acc + value, n + 1
        if n == window:
            last = acc / n
            if prev is not None and prev - last < tol * prev:
                break
            prev, acc, n = last, 0.0, 0
    if n and (last != last or n < window):  # partial last window
        last = acc / n
    return steps, first, last


class AdaptedBaseline(DeltaPredictor):
    """A fine-tuned (or the unadapted) baseline network: ``predict`` / ``rollout`` of the shared interface.

    ``adapt_steps``: gradient steps taken; ``loss_first`` / ``loss_last``: example loss at the first step
    and mean over the last early-stop window.
    """

    def __init__(self, model: Baseline, adapt_steps: int, loss_first: float, loss_last: float):
        self.model, self.adapt_steps, self.loss_first, self.loss_last = model, adapt_steps, loss_first, loss_last

    def predict_delta(self, state: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor) -> torch.Tensor:
        dev = self.model.delta_scale.device
        return self.model.predict_delta(state.to(dev), control.to(dev), embedding.to(dev)).to(state.dtype)


# ---------------------------------------------------------------------- training objectives
class RolloutObjective(Objective):
    """mlp / node: the rollout loss on all N windows of every world (nothing is adapted in training)."""

    def loss(self, batch: TrajectoryBatch, generator: torch.Generator) -> torch.Tensor:
        return rollout_loss(self.model.predict_delta, self.model.delta_scale, batch, self.cfg.horizon,
                            self.cfg.rollouts_per_query, generator)


class MAMLObjective(Objective):
    """First-order MAML: per world, ``inner_steps`` SGD steps (lr ``adapt_lr``) on the one-step loss of
    its N_ex example windows, then the rollout loss of its N_q query windows at the adapted (fast)
    weights, averaged over worlds.

    The fast weights enter the query loss as ``meta + (fast - meta).detach()``: equal to the fast
    weights in value, with an identity Jacobian to the meta-weights, so ``backward`` gives the
    first-order meta-gradient (the query gradient at the fast weights) without a graph through the
    inner updates.
    """

    def __init__(self, model: Baseline, cfg: TrainConfig):
        if not isinstance(model.config, MAMLConfig):
            raise ConfigError(f"MAMLObjective needs a MAMLConfig, got {type(model.config).__name__}")
        super().__init__(model, cfg)

    def loss(self, batch: TrajectoryBatch, generator: torch.Generator) -> torch.Tensor:
        model, cfg = self.model, self.cfg
        meta = dict(model.named_parameters())
        F = batch.pose.shape[0]
        total = batch.pose.new_zeros(())
        for f in range(F):
            world = TrajectoryBatch(batch.pose[f:f + 1], batch.control[f:f + 1], batch.embedding[f:f + 1])
            ex = world.select(slice(0, cfg.num_examples)).transitions()
            ex = Transitions(ex.pose[0], ex.control[0], ex.embedding[0], ex.next_pose[0])
            fast = {n: p.detach().clone().requires_grad_(True) for n, p in meta.items()}
            for _ in range(model.config.inner_steps):  # inner SGD, first order: no graph through the updates
                grads = torch.autograd.grad(model.example_loss(ex, fast), list(fast.values()))
                fast = {n: (p - model.config.adapt_lr * g).detach().requires_grad_(True)
                        for (n, p), g in zip(fast.items(), grads)}
            at_fast = {n: meta[n] + (fast[n] - meta[n]).detach() for n in meta}
            delta = lambda x, u, e: model.predict_delta(x, u, e, at_fast)  # noqa: E731
            total = total + rollout_loss(delta, model.delta_scale, world.select(slice(cfg.num_examples, None)),
                                         cfg.horizon, cfg.rollouts_per_query, generator) / F
        return total
