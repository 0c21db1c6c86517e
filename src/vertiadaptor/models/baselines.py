"""The paper's baselines under VA's interface (DESIGN.md section 6, paper section IV-C).

Every baseline is one network ``[24, h, h, h, h, 6]`` (ReLU; the architecture
of one VA basis, a ``StackedMLP`` with ``num = 1``) with the same input as VA,
``[s (6), e_elev (8), e_sem (8), steer, speed]``, the same embedding
compressors (trained with the network) and the same normaliser
(:class:`NormalizerStats`: network outputs and losses are in units of the
target scale sigma, so losses compare with VA's):

* ``mlp``: the network maps ``s(0) = [0, 0, 0, roll_t, pitch_t, 0]`` and the
  held inputs to the body-frame delta / sigma directly (no ODE).
  ``adapt`` fine-tunes the last layer only (Adam, lr 5e-3, up to 40,000 steps).
* ``node``: the network is ds/dt (in sigma/dt), integrated by the same
  hand-written RK4 as VA over dt (= VA with k = 1 and alpha = 1).
  ``adapt`` fine-tunes all weights (Adam, lr 5e-3, up to 500 steps).
* ``maml``: the ``mlp`` network meta-trained with first-order MAML (inner:
  ``inner_steps`` SGD steps, lr 5e-3, on the one-step loss of a world's
  example windows; outer: the rollout loss of its query windows at the
  adapted weights, whose gradient is applied to the meta-weights).
  ``adapt`` runs the same inner SGD (lr 5e-3) on all weights, up to 20,000 steps.

Adaptation minimises the one-step loss on the examples: mean over samples,
sum over the six outputs, of ``(pred/sigma - y/sigma)^2`` (the residual that
VA's least squares minimises). It stops early when the mean loss over a
window of ``adapt_window`` steps improves on the previous window's by less
than ``adapt_tol`` (relative); the adapted predictor reports the steps taken.

Training (``train_baseline``) uses VA's multi-step rollout loss (``training.py``:
S rollouts of T_pred steps, sigma-weighted pose error) on all N windows of
each world for ``mlp`` / ``node`` (nothing is adapted during their training),
and on the N_q query windows after inner adaptation on the N_ex example
windows for ``maml``.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Callable, Literal

import torch
from torch import nn
from torch.func import functional_call

from ..errors import InputError
from ..frames import compose_body_delta
from ..files import write_json
from .basis import StackedMLP
from .data import RAW_EMBED_DIM, SamplerSplits, TrajectoryBatch, Transitions
from .normalization import NormalizerStats, estimate_stats
from .predictor import DeltaPredictor
from .rk4 import rk4_increment
from .va import COMPRESSED_DIM, INPUT_DIM, STATE_DIM, VA, _compressor

BASELINES = ("mlp", "node", "maml")

PAPER_ADAPT_STEPS = {"mlp": 40_000, "node": 500, "maml": 20_000}
"""Adaptation step budgets of the paper (section IV-C)."""


@dataclasses.dataclass
class BaselineConfig:
    """Architecture, adaptation and meta-training settings (defaults: the paper's, for ``mlp``)."""

    method: Literal["mlp", "node", "maml"] = "mlp"
    hidden: int = 313
    """hidden width; 313 = floor(64 sqrt 24), the width of one VA basis at k = 24"""
    hidden_layers: int = 4
    embed_hidden: int = 64
    use_elevation: bool = True
    use_semantic: bool = True
    dt_s: float = 0.1
    adapt_lr: float = 5e-3
    adapt_steps: int | None = None
    """adaptation step budget; None: the paper's (mlp 40,000, node 500, maml 20,000)"""
    adapt_window: int = 50
    """early stop: compare the mean example loss of consecutive windows of this many steps"""
    adapt_tol: float = 1e-3
    """early stop when a window's mean loss improves on the previous one's by less than this fraction"""
    inner_steps: int = 5
    """maml: inner SGD steps per world during meta-training"""
    seed: int = 0

    def __post_init__(self) -> None:
        if self.method not in BASELINES:
            raise ValueError(f"unknown baseline {self.method!r} (known: {', '.join(BASELINES)})")
        if self.hidden < 1 or self.dt_s <= 0 or self.adapt_window < 1 or self.adapt_tol < 0 \
                or self.inner_steps < 1 or (self.adapt_steps is not None and self.adapt_steps < 0):
            raise ValueError(f"invalid BaselineConfig {self}")

    @property
    def layer_sizes(self) -> list[int]:
        return [INPUT_DIM] + [self.hidden] * self.hidden_layers + [STATE_DIM]

    @property
    def adapt_budget(self) -> int:
        return PAPER_ADAPT_STEPS[self.method] if self.adapt_steps is None else self.adapt_steps


class Baseline(nn.Module):
    """One network + embedding compressors + normaliser; ``adapt(examples) -> AdaptedBaseline``."""

    # The conditioning and normaliser are VA's (same buffers and compressors, same code).
    context = VA.context
    set_stats = VA.set_stats
    stats = VA.stats
    normalized_targets = VA.normalized_targets

    def __init__(self, config: BaselineConfig | None = None, stats: NormalizerStats | None = None):
        super().__init__()
        self.config = config = config or BaselineConfig()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            self.net = StackedMLP(1, config.layer_sizes)
            self.elevation_encoder = _compressor(config.embed_hidden) if config.use_elevation else None
            self.semantic_encoder = _compressor(config.embed_hidden) if config.use_semantic else None
        for name, size, value in (("embedding_mean", RAW_EMBED_DIM, 0.0), ("embedding_std", RAW_EMBED_DIM, 1.0),
                                  ("control_mean", 2, 0.0), ("control_std", 2, 1.0),
                                  ("delta_scale", STATE_DIM, 1.0)):
            self.register_buffer(name, torch.full((size,), value))
        self.set_stats(stats or NormalizerStats.identity(RAW_EMBED_DIM))
        expected = self.expected_num_parameters(config)
        if self.num_parameters() != expected:
            raise AssertionError(f"{config.method} has {self.num_parameters()} parameters, expected {expected}")

    @property
    def method(self) -> str:
        return self.config.method

    @staticmethod
    def expected_num_parameters(config: BaselineConfig) -> int:
        s = config.layer_sizes
        h = config.embed_hidden
        comp = 64 * h + h + h * h + h + h * COMPRESSED_DIM + COMPRESSED_DIM
        return sum(i * o + o for i, o in zip(s[:-1], s[1:])) + comp * (int(config.use_elevation) +
                                                                        int(config.use_semantic))

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def last_layer(self) -> tuple[nn.Parameter, nn.Parameter]:
        return self.net.weights[-1], self.net.biases[-1]

    # ----------------------------------------------------------------- forward
    def _inputs(self, pose: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor):
        lead = pose.shape[:-1]
        if pose.shape[-1] != STATE_DIM or control.shape[:-1] != lead or embedding.shape[:-1] != lead:
            raise ValueError(f"pose {tuple(pose.shape)}, control {tuple(control.shape)}, embedding "
                             f"{tuple(embedding.shape)} do not share leading dims")
        ctx = self.context(control, embedding).reshape(-1, INPUT_DIM - STATE_DIM)  # (B, 18)
        s0 = pose.new_zeros(ctx.shape[0], STATE_DIM)
        s0[:, 3:5] = pose.reshape(-1, STATE_DIM)[:, 3:5]
        return lead, ctx, s0

    def features(self, pose: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor) -> torch.Tensor:
        """mlp / maml: activations ``(B, h)`` entering the last layer (poses flattened to B)."""
        _, ctx, s0 = self._inputs(pose, control, embedding)
        x = torch.cat([s0, ctx], dim=-1)
        for w, b in zip(self.net.weights[:-1], self.net.biases[:-1]):
            x = torch.relu(torch.matmul(x, w[0]) + b[0])
        return x

    def normalized_delta(self, pose: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor) -> torch.Tensor:
        """Body-frame delta / sigma ``(..., 6)``: poses ``(..., 6)``, controls ``(..., 2)``, embeddings ``(..., 128)``."""
        lead, ctx, s0 = self._inputs(pose, control, embedding)
        if self.config.method == "node":
            pre = self.net.first_layer_partial(ctx, STATE_DIM)  # (1, B, h): held inputs, once per step
            rate_scale = self.delta_scale / self.config.dt_s
            out = rk4_increment(lambda s: self.net(s, first_pre=pre) * rate_scale, s0[None],
                                self.config.dt_s)[0] / self.delta_scale
        else:
            out = self.net(torch.cat([s0, ctx], dim=-1))[0]
        return out.reshape(*lead, STATE_DIM)

    def predict_delta(self, pose: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor) -> torch.Tensor:
        return self.normalized_delta(pose, control, embedding) * self.delta_scale

    def example_loss(self, examples: Transitions) -> torch.Tensor:
        """One-step loss: mean over samples, sum over outputs, of (pred/sigma - y/sigma)^2."""
        err = self.normalized_delta(examples.pose, examples.control, examples.embedding) - \
            self.normalized_targets(examples.pose, examples.next_pose)
        return err.pow(2).sum(-1).mean()

    # ----------------------------------------------------------------- adaptation
    def adapt(self, examples: Transitions, max_steps: int | None = None) -> "AdaptedBaseline":
        """Fine-tune on ``examples`` (``(M, ·)``, one world) per the method; returns a new predictor.

        The model itself is not changed. ``max_steps`` overrides the config's budget.
        """
        if examples.pose.dim() != 2:
            raise ValueError(f"baselines adapt to one world at a time: examples (M, ·), got pose "
                             f"{tuple(examples.pose.shape)}")
        if len(examples) < 1:
            raise ValueError("adaptation needs at least one example transition")
        examples.check_finite()
        ex = examples.to(self.delta_scale.device)
        budget = self.config.adapt_budget if max_steps is None else max_steps
        fast = copy.deepcopy(self).eval()
        for p in fast.parameters():
            p.requires_grad_(False)
        with torch.enable_grad():
            if self.config.method == "mlp":  # last layer only: features are fixed, computed once
                with torch.no_grad():
                    feats = fast.features(ex.pose, ex.control, ex.embedding)
                    y = fast.normalized_targets(ex.pose, ex.next_pose)
                w, b = fast.last_layer()
                w.requires_grad_(True), b.requires_grad_(True)
                params = [w, b]
                loss_fn = lambda: (torch.matmul(feats, w[0]) + b[0] - y).pow(2).sum(-1).mean()  # noqa: E731
                opt = torch.optim.Adam(params, lr=self.config.adapt_lr)
            else:
                params = list(fast.parameters())
                for p in params:
                    p.requires_grad_(True)
                loss_fn = lambda: fast.example_loss(ex)  # noqa: E731
                opt = (torch.optim.Adam if self.config.method == "node" else torch.optim.SGD)(
                    params, lr=self.config.adapt_lr)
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
            raise FloatingPointError(f"adaptation loss is {value} at step {steps}")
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


# ---------------------------------------------------------------------- training
def baseline_preset(name: str, method: str):
    """VA's ``training.preset`` with the model swapped for a baseline of the same width as one VA basis;
    adaptation budgets: the paper's for ``paper``, /10 for ``demo``, /100 (node /10) for ``tiny``."""
    from .training import preset

    if method not in BASELINES:
        raise InputError(f"unknown baseline {method!r} (known: {', '.join(BASELINES)})")
    cfg = preset(name)
    va = cfg.model
    budget = {"paper": PAPER_ADAPT_STEPS[method], "demo": max(PAPER_ADAPT_STEPS[method] // 10, 500),
              "tiny": max(PAPER_ADAPT_STEPS[method] // 100, 50)}[name]
    cfg.model = BaselineConfig(method=method, hidden=va.hidden_dim, hidden_layers=va.hidden_layers,
                               embed_hidden=va.embed_hidden, dt_s=va.dt_s, adapt_steps=budget,
                               adapt_window=50 if name == "paper" else 20,
                               inner_steps=5 if name != "tiny" else 2)
    return cfg


def rollout_loss(model: nn.Module, batch: TrajectoryBatch, cfg, generator: torch.Generator | None,
                 params: dict | None = None) -> torch.Tensor:
    """VA's training loss (``training.weighted_loss`` of an S x T_pred rollout) on all windows of ``batch``;
    ``params`` evaluates the model at other weights (``torch.func.functional_call``)."""
    from .training import pose_error, query_windows, weighted_loss

    poses, controls, embeddings = query_windows(batch, cfg.horizon, cfg.rollouts_per_query, generator)
    call = model.predict_delta if params is None else (lambda *a: _call(model, params, False, *a))
    x, errs = poses[:, :, 0], []
    for t in range(controls.shape[2]):
        x = compose_body_delta(x, call(x, controls[:, :, t], embeddings[:, :, t]))
        errs.append(pose_error(x, poses[:, :, t + 1]))
    return weighted_loss(model, torch.stack(errs, 2))


class _DeltaCall(nn.Module):
    """``predict_delta`` (or ``normalized_delta``) as a module's forward, for ``functional_call``."""

    def __init__(self, model: Baseline, normalized: bool):
        super().__init__()
        self.model, self.normalized = model, normalized

    def forward(self, pose, control, embedding):
        f = self.model.normalized_delta if self.normalized else self.model.predict_delta
        return f(pose, control, embedding)


def _call(model: Baseline, params: dict, normalized: bool, *args) -> torch.Tensor:
    return functional_call(_DeltaCall(model, normalized), {f"model.{k}": v for k, v in params.items()}, args)


def _example_loss_at(model: Baseline, params: dict, examples: Transitions) -> torch.Tensor:
    err = _call(model, params, True, examples.pose, examples.control, examples.embedding) \
        - model.normalized_targets(examples.pose, examples.next_pose)
    return err.pow(2).sum(-1).mean()


def batch_loss(model: Baseline, batch: TrajectoryBatch, cfg, generator: torch.Generator,
               grad_scale: float = 1.0) -> torch.Tensor:
    """The training loss of one batch; for maml the first-order meta-gradient (times ``grad_scale``) is
    accumulated into the parameters' ``.grad`` here and the returned loss is detached; otherwise call
    ``backward`` on it."""
    if model.method != "maml":
        return rollout_loss(model, batch, cfg, generator)
    F = batch.pose.shape[0]
    names = [n for n, _ in model.named_parameters()]
    meta = [p for _, p in model.named_parameters()]
    total = 0.0
    for f in range(F):
        world = TrajectoryBatch(batch.pose[f:f + 1], batch.control[f:f + 1], batch.embedding[f:f + 1])
        ex = world.select(slice(0, cfg.num_examples)).transitions()
        ex = Transitions(ex.pose[0], ex.control[0], ex.embedding[0], ex.next_pose[0])
        fast = {n: p.detach().clone().requires_grad_(True) for n, p in zip(names, meta)}
        for _ in range(model.config.inner_steps):  # inner SGD, first order: no graph through the updates
            grads = torch.autograd.grad(_example_loss_at(model, fast, ex), list(fast.values()))
            fast = {n: (p - model.config.adapt_lr * g).detach().requires_grad_(True)
                    for (n, p), g in zip(fast.items(), grads)}
        q = rollout_loss(model, world.select(slice(cfg.num_examples, None)), cfg, generator, fast) / F
        grads = torch.autograd.grad(q, list(fast.values()))
        for p, g in zip(meta, grads):
            p.grad = grad_scale * g if p.grad is None else p.grad + grad_scale * g
        total += float(q.detach())
    return torch.tensor(total)


def train_baseline(cfg, data: SamplerSplits, out: str | Path, progress: bool = True) -> dict:
    """Train the baseline ``cfg.model`` (a :class:`BaselineConfig`) with ``cfg`` (a ``TrainConfig``):
    Adam ``cfg.lr`` with cosine decay to ``cfg.lr_min`` over ``cfg.steps``, validation through
    ``training.evaluate`` (adapt + rollout), checkpoints as VA's (``checkpoint.save_model``).
    No resume. Returns a JSON-able summary (also written to ``result.json``)."""
    from tqdm import tqdm

    from .checkpoint import save_model
    from .training import evaluate, select_device

    out = Path(out)
    if (out / "trainer.json").exists():
        raise InputError("a run already exists here; choose another --out (baselines cannot --resume)", out)
    device = select_device(cfg.device)
    gen = torch.Generator().manual_seed(cfg.seed)
    stats = estimate_stats(data.train, torch.Generator().manual_seed(cfg.seed + 777), cfg.stats_batches,
                           num_worlds=max(cfg.num_worlds, 8), length=cfg.trajectory_length)
    model = Baseline(cfg.model, stats).to(device).train()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.steps, eta_min=cfg.lr_min)
    nw = min(cfg.num_worlds, data.train.num_worlds)
    history: list[dict] = []
    t0 = time.perf_counter()
    loss_ema = total = None
    out.mkdir(parents=True, exist_ok=True)
    for step in tqdm(range(cfg.steps), disable=not progress, file=sys.stderr, desc=f"train {model.method}",
                     dynamic_ncols=True):
        opt.zero_grad(set_to_none=True)
        total = 0.0
        for _ in range(cfg.grad_accum):
            batch = data.train.sample(nw, cfg.num_trajectories, cfg.trajectory_length, gen).to(device)
            loss = batch_loss(model, batch, cfg, gen, grad_scale=1.0 / cfg.grad_accum)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"training loss is {float(loss)} at step {step}")
            if loss.requires_grad:  # maml has accumulated its gradient already
                (loss / cfg.grad_accum).backward()
            total += float(loss.detach()) / cfg.grad_accum
        if cfg.grad_clip:
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        sched.step()
        loss_ema = total if loss_ema is None else 0.9 * loss_ema + 0.1 * total
        done = step + 1
        if done % cfg.validate_every == 0 or done == cfg.steps:
            val = evaluate(model, data.validation, cfg, seed=cfg.seed + 12345, device=device)
            history.append({"step": done, "train_loss": total, **{f"val_{k}": v for k, v in val.items()}})
            with (out / "metrics.jsonl").open("a") as f:
                f.write(json.dumps(history[-1]) + "\n")
        if done % cfg.checkpoint_every == 0 or done == cfg.steps:
            save_model(model, out, done)
            write_json(out / "trainer.json", {"step": done, "method": model.method,
                                              "config": dataclasses.asdict(cfg), "history": history})
    result = {"method": model.method, "out": str(out), "device": str(device), "steps": cfg.steps,
              "resumed_from": None, "wall_s": time.perf_counter() - t0, "num_parameters": model.num_parameters(),
              "adapt_budget": model.config.adapt_budget, "train_loss_ema": loss_ema,
              **(history[-1] if history else {})}
    result.pop("step", None)
    write_json(out / "result.json", result)
    return result

