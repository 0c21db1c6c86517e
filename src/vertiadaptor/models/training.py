"""Multi-step training of the VA bases through the least-squares solve (paper Algorithm 1).

Per optimizer step (times ``grad_accum`` micro-batches):

1. sample F worlds x N windows of L transitions from the training sampler;
2. per world, alpha* from all one-step transitions of the first N_ex windows
   (differentiable ridge least squares, ``VA.coefficients``);
3. on each of the N_q remaining windows, S rollouts of T_pred steps from
   random start offsets: predict the body-frame delta with alpha*, compose it
   into the world pose (``frames.compose_body_delta``), feed the predicted
   roll/pitch into the next step; controls and embeddings are the logged ones
   (the embedding at the *logged* pose: the terrain cannot be re-queried at a
   predicted pose from a dataset);
4. loss = sum over the T_pred steps of the squared pose error in units of the
   target scale sigma (``normalization.py``; yaw error wrapped), averaged
   over worlds x queries x rollouts (the paper sums; the mean keeps the
   learning rate independent of F, N_q, S);
5. Adam, cosine annealing lr -> lr_min over ``steps``.

Validation on held-out worlds adapts with ``VA.adapt`` (no gradient, chunked
Gram accumulation) and reports the same loss plus pose errors at the last
step, with the adapted and with the prior (unadapted) coefficients.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import torch

from ..errors import InputError
from ..frames import compose_body_delta, wrap_angle
from ..files import optimizer_from_flat, optimizer_to_flat, read_json, read_tensors, write_json, write_tensors
from .checkpoint import load_model, save_model
from .data import SamplerSplits, TrajectoryBatch, TrajectorySampler, Transitions
from .normalization import estimate_stats
from .va import VA, VAConfig


@dataclasses.dataclass
class TrainConfig:
    """All training hyperparameters; defaults are the paper's (Table I)."""

    model: VAConfig = dataclasses.field(default_factory=VAConfig)
    steps: int = 1000
    lr: float = 1e-3
    lr_min: float = 1e-5
    num_worlds: int = 5
    """F: environments per batch"""
    num_trajectories: int = 10
    """N: windows per environment"""
    num_examples: int = 4
    """N_ex: the first N_ex windows give the coefficients, the other N_q = N - N_ex are queries"""
    rollouts_per_query: int = 2
    """S"""
    horizon: int = 8
    """T_pred: rollout steps"""
    trajectory_length: int = 32
    """L: transitions per sampled window (>= horizon)"""
    grad_accum: int = 1
    """micro-batches (of F worlds each) per optimizer step"""
    grad_clip: float | None = None
    """clip the gradient norm (None: off, as in the paper)"""
    validate_every: int = 100
    validation_batches: int = 4
    checkpoint_every: int = 100
    stats_batches: int = 8
    """training batches used to estimate the normaliser"""
    seed: int = 0
    device: str = "auto"
    """auto | cpu | cuda | cuda:N"""

    def __post_init__(self) -> None:
        if not 1 <= self.num_examples < self.num_trajectories:
            raise ValueError(f"need 1 <= num_examples < num_trajectories, got {self.num_examples}, "
                             f"{self.num_trajectories}")
        if self.horizon > self.trajectory_length or self.horizon < 1:
            raise ValueError(f"horizon {self.horizon} must be in [1, trajectory_length={self.trajectory_length}]")


def preset(name: str) -> TrainConfig:
    """``paper``: Table I. ``demo``: ~15 min on 2 CPU cores. ``tiny``: CI, well under a minute."""
    if name == "paper":
        return TrainConfig()
    if name == "demo":
        return TrainConfig(model=VAConfig(k=12), steps=1000, trajectory_length=16, validate_every=100,
                           checkpoint_every=100)
    if name == "tiny":
        return TrainConfig(model=VAConfig(k=6, hidden=48, embed_hidden=32), steps=150, num_worlds=4,
                           trajectory_length=12, validate_every=50, validation_batches=2,
                           checkpoint_every=50, stats_batches=2)
    raise InputError(f"unknown preset {name!r} (tiny, demo, paper)")


def select_device(preference: str = "auto") -> torch.device:
    """The one place that picks the training device: CUDA when present, else CPU."""
    if preference == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(preference)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device {preference!r} requested but CUDA is not available")
    return dev


# ---------------------------------------------------------------------- loss
def pose_error(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """World-pose error ``(..., 6)`` with the yaw difference wrapped to (-pi, pi]."""
    d = pred - target
    return torch.cat([d[..., :5], wrap_angle(d[..., 5:])], dim=-1)


def query_windows(batch: TrajectoryBatch, horizon: int, rollouts: int, generator: torch.Generator | None):
    """Rollout windows from ``batch`` ``(F, Nq, ...)``: start offsets uniform in [0, L - T] (or 0 if
    ``generator`` is None). Returns poses ``(F, Nq*S, T+1, 6)``, controls ``(F, Nq*S, T, 2)``,
    embeddings ``(F, Nq*S, T, E)``."""
    F, Nq, L = batch.control.shape[:3]
    if generator is None:
        off = torch.zeros(F, Nq, rollouts, dtype=torch.long)
    else:
        off = torch.randint(0, L - horizon + 1, (F, Nq, rollouts), generator=generator)
    off = off.to(batch.pose.device)
    ar = torch.arange(horizon + 1, device=off.device)

    def take(x: torch.Tensor, n: int) -> torch.Tensor:
        idx = (off[..., None] + ar[:n])[..., None].expand(F, Nq, rollouts, n, x.shape[-1])
        src = x[:, :, None].expand(F, Nq, rollouts, *x.shape[2:])
        return torch.gather(src, 3, idx).reshape(F, Nq * rollouts, n, x.shape[-1])

    return take(batch.pose, horizon + 1), take(batch.control, horizon), take(batch.embedding, horizon)


def rollout_errors(model: VA, alpha: torch.Tensor, poses: torch.Tensor, controls: torch.Tensor,
                   embeddings: torch.Tensor) -> torch.Tensor:
    """Autoregressive rollout from ``poses[:, :, 0]``; alpha ``(F, k)`` or ``(k,)``.
    Returns the pose errors ``(F, B, T, 6)`` against ``poses[:, :, 1:]`` (world frame)."""
    x = poses[:, :, 0]
    errs = []
    for t in range(controls.shape[2]):
        x = compose_body_delta(x, model.predict_delta(x, controls[:, :, t], embeddings[:, :, t], alpha))
        errs.append(pose_error(x, poses[:, :, t + 1]))
    return torch.stack(errs, 2)


def weighted_loss(model: VA, errors: torch.Tensor) -> torch.Tensor:
    """Sum over steps and dims of (error / sigma)^2, mean over worlds and rollouts."""
    return ((errors / model.delta_scale) ** 2).sum(dim=(-1, -2)).mean()


def batch_loss(model: VA, batch: TrajectoryBatch, cfg: TrainConfig, generator: torch.Generator):
    """Algorithm 1's loss for one batch; returns (loss, alpha (F, k))."""
    examples = batch.select(slice(0, cfg.num_examples)).transitions()
    alpha = model.coefficients(examples)
    queries = batch.select(slice(cfg.num_examples, None))
    windows = query_windows(queries, cfg.horizon, cfg.rollouts_per_query, generator)
    return weighted_loss(model, rollout_errors(model, alpha, *windows)), alpha


def _adapt_all(model, examples: Transitions) -> list:
    """Adapted predictors for the F worlds of ``examples`` ``(F, M, ·)``: one batched predictor for VA
    (coefficients ``(F, k)``), else one per world."""
    if isinstance(model, VA):
        return [model.adapt(examples)]
    return [model.adapt(Transitions(examples.pose[f], examples.control[f], examples.embedding[f],
                                    examples.next_pose[f])) for f in range(examples.pose.shape[0])]


def predictor_errors(preds: list, poses: torch.Tensor, controls: torch.Tensor,
                     embeddings: torch.Tensor) -> torch.Tensor:
    """Pose errors ``(F, B, T, 6)`` of ``pred.rollout`` from ``poses[:, :, 0]``; ``preds`` holds one
    predictor for all F worlds or one per world."""
    if len(preds) == 1:
        traj = preds[0].rollout(poses[:, :, 0], controls, embeddings)
    else:
        traj = torch.stack([p.rollout(poses[f, :, 0], controls[f], embeddings[f]) for f, p in enumerate(preds)])
    return pose_error(traj[:, :, 1:], poses[:, :, 1:])


@torch.no_grad()
def evaluate(model, sampler: TrajectorySampler, cfg: TrainConfig, seed: int = 1234,
             device: torch.device | str = "cpu") -> dict:
    """Adapt on examples, roll out T_pred steps on queries (offset 0) of held-out worlds.

    ``model`` is any method with ``adapt(examples) -> Predictor`` and ``prior()`` (VA or a
    ``baselines.Baseline``); the rollouts go through the predictors' ``rollout``.
    Returns means over ``cfg.validation_batches`` batches: ``loss`` / ``loss_prior``
    (weighted, as in training, adapted / prior model), ``pos_err_m``
    (planar+vertical position error at the last step), ``yaw_err_rad``,
    ``rp_err_rad`` (roll/pitch, RMS) and the same for the prior; ``adapt_s``
    (wall seconds of adaptation per world) and ``adapt_steps`` (gradient steps
    per world; 0 for VA).
    """
    gen = torch.Generator().manual_seed(seed)
    was_training = model.training
    model.eval()
    sums: dict[str, float] = {}
    nw = min(cfg.num_worlds, sampler.num_worlds)
    adapt_s = adapt_steps = 0.0
    for _ in range(cfg.validation_batches):
        batch = sampler.sample(nw, cfg.num_trajectories, cfg.trajectory_length, gen).to(device)
        examples = batch.select(slice(0, cfg.num_examples)).transitions()
        windows = query_windows(batch.select(slice(cfg.num_examples, None)), cfg.horizon, 1, None)
        t0 = time.perf_counter()
        adapted = _adapt_all(model, examples)
        adapt_s += time.perf_counter() - t0
        adapt_steps += sum(getattr(p, "adapt_steps", 0) for p in adapted)
        for tag, preds in (("", adapted), ("_prior", [model.prior()])):
            err = predictor_errors(preds, *windows)
            last = err[:, :, -1]
            vals = {"loss": float(weighted_loss(model, err)),
                    "pos_err_m": float(last[..., :3].norm(dim=-1).mean()),
                    "yaw_err_rad": float(last[..., 5].abs().mean()),
                    "rp_err_rad": float(last[..., 3:5].pow(2).mean().sqrt())}
            for k, v in vals.items():
                sums[k + tag] = sums.get(k + tag, 0.0) + v / cfg.validation_batches
    n_adapt = max(cfg.validation_batches * nw, 1)
    sums["adapt_s"], sums["adapt_steps"] = adapt_s / n_adapt, adapt_steps / n_adapt
    model.train(was_training)
    return sums


# ---------------------------------------------------------------------- the loop
def train_config_from_json(d: dict) -> TrainConfig:
    """The TrainConfig of a trainer.json; ``model`` is a VAConfig, or a BaselineConfig if it names a method."""
    d = dict(d)
    if "method" in d["model"]:
        from .baselines import BaselineConfig

        d["model"] = BaselineConfig(**d["model"])
    else:
        d["model"] = VAConfig(**d["model"])
    return TrainConfig(**d)


def _save_trainer(out: Path, step: int, cfg: TrainConfig, model: VA, opt, sched, gen: torch.Generator,
                  extra: dict) -> None:
    save_model(model, out, step)
    tensors, opt_rest = optimizer_to_flat(opt)
    tensors["rng.sampler"] = gen.get_state()
    write_tensors(out / "trainer.safetensors", tensors, {"step": str(step)})
    write_json(out / "trainer.json", {"step": step, "config": dataclasses.asdict(cfg), "optimizer": opt_rest,
                                      "scheduler": sched.state_dict(), **extra})


def train(cfg: TrainConfig, data: SamplerSplits, out: str | Path, resume: bool = False,
          progress: bool = True, stop_after: int | None = None) -> dict:
    """Train a VA per ``cfg`` on ``data.train``, validating on ``data.validation``; write the run to ``out``.

    ``resume=True`` continues a run in ``out`` from its last checkpoint
    (weights, optimizer, scheduler, sampler RNG; the saved config wins over
    ``cfg`` except for ``steps``). ``stop_after`` ends the run early at that
    step (with a checkpoint) as if interrupted; the schedule is still the one
    of ``cfg.steps``. Returns a JSON-able summary.
    """
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    out = Path(out)
    device = select_device(cfg.device)
    start = 0
    gen = torch.Generator().manual_seed(cfg.seed)
    history: list[dict] = []
    if resume:
        state = read_json(out / "trainer.json")
        steps = cfg.steps
        cfg = train_config_from_json(state["config"])
        cfg.steps = max(steps, cfg.steps)
        model = load_model(out)
        start = int(state["step"])
        history = state.get("history", [])
    else:
        if (out / "trainer.json").exists():
            raise InputError("a run already exists here; pass --resume or choose another --out", out)
        stats = estimate_stats(data.train, torch.Generator().manual_seed(cfg.seed + 777), cfg.stats_batches,
                               num_worlds=max(cfg.num_worlds, 8), length=cfg.trajectory_length)
        model = VA(cfg.model, stats)
    model.to(device).train()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.steps, eta_min=cfg.lr_min)
    if resume:
        tensors = read_tensors(out / "trainer.safetensors", start)
        optimizer_from_flat(opt, {k: v.to(device) if k.startswith("optimizer.") and v.dim() > 0 else v
                                  for k, v in tensors.items()}, state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        sched.T_max = cfg.steps
        gen.set_state(tensors["rng.sampler"])
    nw = min(cfg.num_worlds, data.train.num_worlds)
    writer = SummaryWriter(str(out / "tensorboard"), purge_step=start if resume else None)
    t0 = time.perf_counter()
    loss_ema = None
    end = cfg.steps if stop_after is None else min(cfg.steps, stop_after)
    bar = tqdm(range(start, end), initial=start, total=cfg.steps, disable=not progress,
               file=sys.stderr, desc="train va", dynamic_ncols=True)
    step = start
    for step in bar:
        opt.zero_grad(set_to_none=True)
        total = 0.0
        alphas = []
        for _ in range(cfg.grad_accum):
            batch = data.train.sample(nw, cfg.num_trajectories, cfg.trajectory_length, gen).to(device)
            loss, alpha = batch_loss(model, batch, cfg, gen)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"training loss is {float(loss)} at step {step}")
            (loss / cfg.grad_accum).backward()
            total += float(loss.detach()) / cfg.grad_accum
            alphas.append(alpha.detach().reshape(-1, model.config.k))
        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(),
                                                   cfg.grad_clip if cfg.grad_clip else float("inf"))
        opt.step()
        sched.step()
        with torch.no_grad():  # the prior: running mean of the training worlds' coefficients
            mean_alpha = torch.cat(alphas).mean(0)
            if model.config.adaptive:
                model.alpha_prior.copy_(mean_alpha if step == 0 else 0.95 * model.alpha_prior + 0.05 * mean_alpha)
        loss_ema = total if loss_ema is None else 0.9 * loss_ema + 0.1 * total
        writer.add_scalar("train/loss", total, step + 1)
        writer.add_scalar("train/lr", opt.param_groups[0]["lr"], step + 1)
        writer.add_scalar("train/grad_norm", float(grad_norm), step + 1)
        bar.set_postfix(loss=f"{loss_ema:.3g}")
        done = step + 1
        if done % cfg.validate_every == 0 or done == cfg.steps:
            val = evaluate(model, data.validation, cfg, seed=cfg.seed + 12345, device=device)
            history.append({"step": done, "train_loss": total, **{f"val_{k}": v for k, v in val.items()}})
            for k, v in val.items():
                writer.add_scalar(f"val/{k}", v, done)
            with (out / "metrics.jsonl").open("a") as f:
                f.write(json.dumps(history[-1]) + "\n")
        if done % cfg.checkpoint_every == 0 or done == end:
            _save_trainer(out, done, cfg, model, opt, sched, gen, {"history": history})
    writer.close()
    if start >= end:  # nothing to do: already trained that far
        step = start - 1
    result = {"method": "va", "out": str(out), "device": str(device), "steps": step + 1,
              "resumed_from": start if resume else None, "wall_s": time.perf_counter() - t0,
              "num_parameters": model.num_parameters(),
              "train_loss_ema": loss_ema, **(history[-1] if history else {})}
    result.pop("step", None)
    write_json(out / "result.json", result)
    return result
