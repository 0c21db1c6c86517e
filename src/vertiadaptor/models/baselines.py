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
VA's least squares minimises), plus ``adapt_pull * sum ||p - p_trained||^2``
over the adapted weights. It stops early when the mean loss over a window of
``adapt_window`` steps improves on the previous window's by less than
``adapt_tol`` (relative); the adapted predictor reports the steps taken.

Two configurations (docs/models.md, ``evaluate/tuning.py``): the paper's (the
defaults above) and a *tuned* one. Its options, each off by default:

* ``adapt_holdout > 0``: the last, contiguous part of the buffer is held out;
  adaptation trains on the rest and, every ``adapt_window`` steps, measures
  the held-out rollout loss (``adapt_holdout_horizon``-step rollouts from
  every held-out step, sigma-weighted as in training); it stops after
  ``adapt_patience`` checks without improvement and returns the best weights
  seen, the unadapted model being candidate 0 (so the result is never worse
  than the prior on the held-out part);
* ``adapt_solver = "ridge"`` (``mlp``): the last layer in closed form,
  ``W = argmin ||F W - Y||^2 / M + lam ||W - W_trained||^2`` (bias row
  included, float64, Cholesky), ``lam`` by contiguous K-fold cross-validation
  over :data:`RIDGE_LAMBDAS` (``inf``, the trained layer, included);
* ``adapt_pull``, ``adapt_freeze_conditioning`` (the embedding compressors
  are not adapted);
* ``maml``: a budget of ``inner_steps``, the step count it was meta-trained for.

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
from typing import Callable, ClassVar, Literal

import torch
from torch import nn
from torch.func import functional_call

from ..dataset.contract import TrajectoryBatch, Transitions
from ..errors import ConfigError, DivergedError
from .basis import StackedMLP
from .conditioning import INPUT_DIM, STATE_DIM, Conditioning, motion_source
from .config import TrainConfig
from .losses import Objective, rollout_errors, rollout_loss, weighted_loss
from .normalization import NormalizerStats
from .predictor import DeltaPredictor, PerProblem, adapting_view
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
    adapt_holdout: float = 0.0
    """fraction of the buffer (its last, contiguous part) held out: > 0 trains on the rest, checks the held-out
    rollout loss every adapt_window steps and returns the best weights seen (the unadapted model included)"""
    adapt_holdout_horizon: int = 8
    """steps of the held-out rollouts (one from every held-out step; shorter if the held-out part is)"""
    adapt_patience: int = 3
    """with a holdout: stop after this many checks in a row without a held-out improvement"""
    adapt_pull: float = 0.0
    """L2 pull towards the trained weights: adds adapt_pull * sum ||p - p_trained||^2 over the adapted weights"""
    adapt_freeze_conditioning: bool = False
    """do not adapt the embedding compressors (conditioning.*)"""

    def __post_init__(self) -> None:
        if self.hidden < 1 or self.hidden_layers < 1 or self.embed_hidden < 1 or self.dt_s <= 0 \
                or self.adapt_lr <= 0 or self.adapt_window < 1 or self.adapt_tol < 0 or self.adapt_steps < 0:
            raise ConfigError(f"invalid {type(self).__name__}: need hidden, hidden_layers, embed_hidden, "
                              f"adapt_window >= 1, dt_s, adapt_lr > 0, adapt_tol, adapt_steps >= 0; got {self}")
        if not 0.0 <= self.adapt_holdout < 1.0 or self.adapt_holdout_horizon < 1 or self.adapt_patience < 1 \
                or not 0.0 <= self.adapt_pull < math.inf:
            raise ConfigError(f"invalid {type(self).__name__}: need 0 <= adapt_holdout < 1, adapt_holdout_horizon, "
                              f"adapt_patience >= 1 and a finite adapt_pull >= 0; got adapt_holdout="
                              f"{self.adapt_holdout}, adapt_holdout_horizon={self.adapt_holdout_horizon}, "
                              f"adapt_patience={self.adapt_patience}, adapt_pull={self.adapt_pull}")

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

    adapt_solver: Literal["adam", "ridge"] = "adam"
    """last-layer adaptation: adam (gradient steps) or ridge (closed form towards the trained layer, lambda by
    cross-validation over contiguous folds of the buffer)"""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.adapt_solver not in ("adam", "ridge"):
            raise ConfigError(f"adapt_solver must be adam or ridge, got {self.adapt_solver!r}")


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

    motion_input = False
    """True (``node_vel.NODEVel``): the previous step's motion is an input; every method then takes previous poses"""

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

    def normalized_delta(self, pose: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor,
                         previous_pose: torch.Tensor | None = None) -> torch.Tensor:
        """Body-frame delta / sigma ``(..., 6)``: poses ``(..., 6)``, controls ``(..., 2)``, embeddings ``(..., 128)``
        (velocity-aware: and previous poses ``(..., 6)``)."""
        previous = motion_source(self.motion_input, previous_pose, self.config.method)
        lead, held, s0 = self.conditioning.inputs(pose, control, embedding, previous)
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
                      previous_pose: torch.Tensor | None = None) -> torch.Tensor:
        """Body-frame delta ``(..., 6)``, at the model's weights or at ``params`` (name -> tensor)."""
        args = (pose, control, embedding, previous_pose)
        out = self(*args) if params is None else functional_call(self, params, args)
        return out * self.delta_scale

    def motion_delta(self, pose: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor,
                     previous_pose: torch.Tensor | None = None) -> torch.Tensor:
        """:meth:`predict_delta` at the model's weights in the ``losses.DeltaFn`` order (previous pose 4th)."""
        return self.predict_delta(pose, control, embedding, previous_pose=previous_pose)

    def example_loss(self, examples: Transitions, params: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """One-step loss: mean over samples, sum over outputs, of (pred/sigma - y/sigma)^2."""
        args = (examples.pose, examples.control, examples.embedding, examples.previous_pose)
        pred = self(*args) if params is None else functional_call(self, params, args)
        return (pred - self.conditioning.normalized_targets(examples.pose, examples.next_pose)).pow(2).sum(-1).mean()

    # ----------------------------------------------------------------- adaptation
    def with_adaptation(self, config: BaselineConfig) -> "Baseline":
        """This model (weights shared, not copied) adapting per ``config``, which may differ from the
        model's own config in adaptation settings (``adapt_*``) only."""
        return adapting_view(self, config)

    def adapt(self, examples: Transitions, max_steps: int | None = None) -> "AdaptedBaseline | PerProblem":
        """Fine-tune on ``examples`` per the method and config; returns a new predictor (the model is unchanged).

        Examples ``(M, ·)`` give an :class:`AdaptedBaseline`; ``(P, M, ·)`` fine-tune P copies, one per
        problem, as a ``PerProblem``. ``max_steps`` overrides the config's budget.
        """
        if examples.pose.dim() == 3:
            return PerProblem([self.adapt(examples.problem(i), max_steps) for i in range(examples.pose.shape[0])])
        if examples.pose.dim() != 2:
            raise ValueError(f"examples must be (M, ·) or (P, M, ·), got pose {tuple(examples.pose.shape)}")
        if len(examples) < 1:
            raise ValueError("adaptation needs at least one example transition")
        examples.check_finite()
        cfg = self.config
        train, held = split_holdout(examples.to(self.delta_scale.device), cfg.adapt_holdout)
        budget = cfg.adapt_steps if max_steps is None else max_steps
        fast = copy.deepcopy(self).eval()
        for p in fast.parameters():
            p.requires_grad_(False)
        holdout = None if held is None else lambda: holdout_loss(fast, held, cfg.adapt_holdout_horizon)  # noqa: E731
        if cfg.method == "mlp":  # last layer only: features are fixed, computed once
            with torch.no_grad():
                feats = fast.features(train.pose, train.control, train.embedding)
                y = fast.conditioning.normalized_targets(train.pose, train.next_pose)
            w, b = fast.last_layer()
            params = [w, b]
            loss_fn = lambda: (torch.matmul(feats, w[0]) + b[0] - y).pow(2).sum(-1).mean()  # noqa: E731
        else:
            params = [p for n, p in fast.named_parameters()
                      if not (cfg.adapt_freeze_conditioning and n.startswith("conditioning."))]
            loss_fn = lambda: fast.example_loss(train)  # noqa: E731
        if getattr(cfg, "adapt_solver", "adam") == "ridge":
            result = ridge_last_layer(feats, y, w, b, holdout)
        else:
            if cfg.adapt_pull > 0:
                anchors = [p.detach().clone() for p in params]
                data_loss = loss_fn
                loss_fn = lambda: data_loss() + cfg.adapt_pull * sum(  # noqa: E731
                    (p - a).pow(2).sum() for p, a in zip(params, anchors))
            with torch.enable_grad():
                for p in params:
                    p.requires_grad_(True)
                result = fit(loss_fn, cfg.adapt_optimizer(params, lr=cfg.adapt_lr), budget, cfg.adapt_window,
                             cfg.adapt_tol, holdout, cfg.adapt_patience)
                for p in params:
                    p.requires_grad_(False)
        return AdaptedBaseline(fast, result)

    def prior(self) -> "AdaptedBaseline":
        """The trained (meta-)model without adaptation."""
        return AdaptedBaseline(self, FitResult(0, 0, float("nan"), float("nan")))


# ---------------------------------------------------------------------- adaptation helpers
@dataclasses.dataclass
class FitResult:
    """What an adaptation did. ``steps``: gradient steps behind the returned weights (0: the prior won, or a
    closed form); ``steps_run``: gradient steps computed; ``loss_first`` / ``loss_last``: adaptation loss at the
    first step and mean over the last early-stop window; ``holdout_steps`` / ``holdout_losses``: the held-out
    checks (step 0 = the unadapted model; empty without a holdout); ``ridge_lambda``: the lambda chosen by
    cross-validation (ridge only) and ``ridge_cv`` its CV loss per :data:`RIDGE_LAMBDAS` entry."""

    steps: int
    steps_run: int
    loss_first: float
    loss_last: float
    holdout_steps: list[int] = dataclasses.field(default_factory=list)
    holdout_losses: list[float] = dataclasses.field(default_factory=list)
    diverged: bool = False
    ridge_lambda: float | None = None
    ridge_cv: list[float] = dataclasses.field(default_factory=list)


def split_holdout(examples: Transitions, fraction: float) -> tuple[Transitions, Transitions | None]:
    """(training part, held-out part = the last ``round(fraction * M)`` transitions, at least one); no holdout
    (None) for ``fraction = 0``."""
    if fraction <= 0:
        return examples, None
    m = len(examples)
    n_held = max(1, round(fraction * m))
    if m - n_held < 1:
        raise ValueError(f"adapt_holdout {fraction} leaves no training example in a buffer of {m} transitions")
    return examples.slice(slice(0, m - n_held)), examples.slice(slice(m - n_held, None))


def holdout_windows(held: Transitions, horizon: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rollout windows of ``held`` ``(n, ·)``: one from every step whose next ``T`` transitions are contiguous
    (``next_pose[t] == pose[t + 1]``), ``T = horizon``, or shorter where no window of that length exists.
    Returns poses ``(W, T+1, 6)``, controls ``(W, T, 2)``, embeddings ``(W, T, E)``."""
    idx = _holdout_index(held, horizon)
    poses = torch.cat([held.pose[idx], held.next_pose[idx[:, -1:]]], dim=1)
    return poses, held.control[idx], held.embedding[idx]


def _holdout_index(held: Transitions, horizon: int) -> torch.Tensor:
    """The transitions ``(W, T)`` of :func:`holdout_windows`."""
    n = len(held)
    joined = torch.isclose(held.next_pose[:-1], held.pose[1:], rtol=1e-6, atol=1e-6).all(-1)
    run = torch.cat([joined.new_zeros(1, dtype=torch.long), (~joined).long().cumsum(0)])  # segment id per step
    for T in range(min(horizon, n), 0, -1):
        starts = torch.nonzero(run[:n - T + 1] == run[T - 1:]).flatten()
        if len(starts):
            break
    return starts[:, None] + torch.arange(T, device=starts.device)


@torch.no_grad()
def holdout_loss(model: Baseline, held: Transitions, horizon: int) -> float:
    """Sigma-weighted rollout loss (``losses.weighted_loss``: sum over steps and DoFs, mean over windows) of
    ``model`` on the :func:`holdout_windows` of ``held`` (velocity-aware: from the pose before each window)."""
    previous = held.previous_pose[_holdout_index(held, horizon)[:, 0]] if model.motion_input else None
    return float(weighted_loss(rollout_errors(model.motion_delta, *holdout_windows(held, horizon), previous),
                               model.delta_scale))


def fit(loss_fn: Callable[[], torch.Tensor], opt: torch.optim.Optimizer, budget: int, window: int,
        tol: float, holdout: Callable[[], float] | None = None, patience: int = 3) -> FitResult:
    """Minimise ``loss_fn`` with ``opt`` for at most ``budget`` steps, stopping early when the mean loss
    of a window of ``window`` steps improves on the previous window's by less than ``tol`` (relative).

    With ``holdout`` (a held-out loss of the current weights): it is checked before the first step, at the
    end of every window and after the last step; adaptation also stops after ``patience`` checks in a row
    without a strict improvement, or at a non-finite loss (instead of raising), and the weights of the best
    check are written back into the optimizer's parameters (ties go to the earlier check, so to the prior)."""
    params = [p for group in opt.param_groups for p in group["params"]]
    checks_steps: list[int] = []
    checks: list[float] = []
    best: tuple[float, int, list[torch.Tensor]] | None = None

    def check(step: int) -> bool:
        nonlocal best
        value = float(holdout())
        value = value if math.isfinite(value) else math.inf
        checks_steps.append(step)
        checks.append(value)
        if best is None or value < best[0]:
            best = (value, step, [p.detach().clone() for p in params])
            return True
        return False

    steps, first, prev, acc, n, stale, diverged = 0, float("nan"), None, 0.0, 0, 0, False
    last = float("nan")
    if holdout is not None:
        check(0)
    while steps < budget:
        opt.zero_grad(set_to_none=True)
        loss = loss_fn()
        value = float(loss.detach())
        if not math.isfinite(value):
            if holdout is None:
                raise DivergedError(f"adaptation loss is {value} at step {steps}")
            diverged = True
            break
        loss.backward()
        opt.step()
        if steps == 0:
            first = value
        steps += 1
        acc, n = acc + value, n + 1
        if n == window:
            last = acc / n
            stop = prev is not None and prev - last < tol * prev
            if holdout is not None:
                stale = 0 if check(steps) else stale + 1
                stop = stop or stale >= patience
            if stop:
                break
            prev, acc, n = last, 0.0, 0
    if n and (last != last or n < window):  # partial last window
        last = acc / n
    if holdout is None:
        return FitResult(steps, steps, first, last)
    if not diverged and checks_steps[-1] != steps:
        check(steps)
    with torch.no_grad():
        for p, v in zip(params, best[2]):
            p.copy_(v)
    return FitResult(best[1], steps, first, last, checks_steps, checks, diverged)


RIDGE_LAMBDAS = (*(10.0 ** e for e in range(-6, 4)), math.inf)
"""lambda grid of the ridge last layer: 1e-6 .. 1e3, one per decade, and inf (= the trained layer)"""
RIDGE_FOLDS = 5
"""contiguous cross-validation folds of the buffer (fewer if it has fewer transitions)"""


def ridge_solve(feats: torch.Tensor, y: torch.Tensor, w0: torch.Tensor, lam: float) -> torch.Tensor:
    """``argmin_W ||feats W - y||^2 / M + lam ||W - w0||^2`` for feats ``(M, d)``, y ``(M, o)``, w0 ``(d, o)``
    (float64; Cholesky of ``feats^T feats / M + lam I``, no inverse); ``lam = inf`` gives ``w0``."""
    return _ridge_from_sums(feats.T @ feats, feats.T @ y, feats.shape[0], w0, lam)


def _ridge_from_sums(gram: torch.Tensor, cross: torch.Tensor, m: int, w0: torch.Tensor, lam: float) -> torch.Tensor:
    """:func:`ridge_solve` from ``gram = F^T F`` ``(d, d)`` and ``cross = F^T y`` ``(d, o)`` over ``m`` samples."""
    if math.isinf(lam):
        return w0.clone()
    a = gram / m + lam * torch.eye(gram.shape[0], dtype=gram.dtype, device=gram.device)
    return torch.cholesky_solve(cross / m + lam * w0, torch.linalg.cholesky(a))


def ridge_cv(feats: torch.Tensor, y: torch.Tensor, w0: torch.Tensor, lambdas=RIDGE_LAMBDAS,
             folds: int = RIDGE_FOLDS) -> tuple[float, list[float]]:
    """The lambda of ``lambdas`` with the lowest K-fold cross-validated loss (mean over held-out samples, sum
    over outputs, of the squared error; folds contiguous, ``K = min(folds, M)``), and every lambda's CV loss
    (ties: the larger lambda, the one closer to the trained layer). With one example: the largest finite lambda."""
    m = feats.shape[0]
    k = min(folds, m)
    if k < 2:
        finite = [lam for lam in lambdas if math.isfinite(lam)]
        return max(finite) if finite else math.inf, []
    parts = [(feats[idx], y[idx]) for idx in torch.arange(m, device=feats.device).tensor_split(k)]
    sums = [(f.T @ f, f.T @ t) for f, t in parts]  # per fold, so each complement is total - fold
    gram, cross = sum(g for g, _ in sums), sum(c for _, c in sums)
    cv = []
    for lam in lambdas:
        err = 0.0
        for (f, t), (g, c) in zip(parts, sums):
            w = _ridge_from_sums(gram - g, cross - c, m - f.shape[0], w0, lam)
            err += float((f @ w - t).pow(2).sum())
        cv.append(err / m)
    best = min(range(len(cv)), key=lambda i: (cv[i], -lambdas[i]))
    return lambdas[best], cv


def ridge_last_layer(feats: torch.Tensor, y: torch.Tensor, w: nn.Parameter, b: nn.Parameter,
                     holdout: Callable[[], float] | None) -> FitResult:
    """Write the ridge last layer (:func:`ridge_solve` at the :func:`ridge_cv` lambda, bias as a ones column)
    into ``w`` ``(1, h, o)`` / ``b`` ``(1, 1, o)``; with ``holdout``, keep the trained layer if the ridge one is not
    strictly better on it."""
    fa = torch.cat([feats, feats.new_ones(feats.shape[0], 1)], dim=1).double()
    w0 = torch.cat([w[0], b[0]], dim=0).double()
    lam, cv = ridge_cv(fa, y.double(), w0)
    sol = ridge_solve(fa, y.double(), w0, lam).to(w.dtype)
    losses = [holdout()] if holdout is not None else []
    with torch.no_grad():
        w[0].copy_(sol[:-1])
        b[0].copy_(sol[-1:])
        if holdout is not None:
            losses.append(holdout())
            if not losses[1] < losses[0]:  # the prior wins
                w[0].copy_(w0[:-1].to(w.dtype))
                b[0].copy_(w0[-1:].to(b.dtype))
    return FitResult(0, 0, float("nan"), float("nan"), [0, 0] if losses else [], losses, ridge_lambda=lam,
                     ridge_cv=cv)


class AdaptedBaseline(DeltaPredictor):
    """A fine-tuned (or the unadapted) baseline network: ``predict`` / ``rollout`` of the shared interface.

    ``adapt_steps``: gradient steps behind the returned weights (0: the unadapted model won on the held-out
    part, or a closed form); ``steps_run``: gradient steps computed (the cost); ``loss_first`` / ``loss_last``:
    adaptation loss at the first step and mean over the last early-stop window; ``holdout_steps`` /
    ``holdout_losses``: the held-out checks (step 0: the unadapted model); ``fit``: all of it (:class:`FitResult`).
    """

    def __init__(self, model: Baseline, fit: FitResult):
        self.model, self.fit = model, fit
        self.motion_input = model.motion_input
        self.adapt_steps, self.steps_run = fit.steps, fit.steps_run
        self.loss_first, self.loss_last = fit.loss_first, fit.loss_last
        self.holdout_steps, self.holdout_losses = fit.holdout_steps, fit.holdout_losses

    def predict_delta(self, state: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor,
                      previous_pose: torch.Tensor | None = None) -> torch.Tensor:
        dev = self.model.delta_scale.device
        previous = None if previous_pose is None else previous_pose.to(dev)
        return self.model.predict_delta(state.to(dev), control.to(dev), embedding.to(dev),
                                        previous_pose=previous).to(state.dtype)


# ---------------------------------------------------------------------- training objectives
class RolloutObjective(Objective):
    """mlp / node: the rollout loss on all N windows of every world (nothing is adapted in training)."""

    def loss(self, batch: TrajectoryBatch, generator: torch.Generator) -> torch.Tensor:
        return rollout_loss(self.model.motion_delta, self.scale, batch, self.cfg.horizon,
                            self.cfg.rollouts_per_query, generator, motion=self.model.motion_input)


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
            total = total + rollout_loss(delta, self.scale, world.select(slice(cfg.num_examples, None)),
                                         cfg.horizon, cfg.rollouts_per_query, generator) / F
        return total
