"""The one training loop, for every method of the registry.

Per optimizer step (times ``grad_accum`` micro-batches): sample F worlds x N
windows of L transitions from the training sampler, take the method's
objective (``losses.Objective``: Algorithm 1 for VA, the rollout loss for
NODE / MLP, inner adaptation then the query loss for MAML), backpropagate;
then gradient-norm clipping (optional; the norm is logged either way), Adam
and cosine annealing lr -> lr_min over ``steps``. Every ``validate_every`` steps (and at the end) the objective
refreshes what the model derives from the training data (VA: its prior
coefficients) and the model is adapted and rolled out on the validation worlds (``evaluation.evaluate``); every
``checkpoint_every`` steps and at the end a checkpoint is written
(``vertiadaptor.checkpoints``: trainer state first, model last). TensorBoard
scalars go to ``out/tensorboard``, validation rows to ``out/metrics.jsonl``.

The model's initial weights, the normaliser statistics (training worlds
only), the batches and the rollout offsets all derive from ``cfg.seed``; a
resumed run continues from its last checkpoint with the same optimizer,
scheduler, sampler RNG, validation history and training-loss EMA, so a run
killed and resumed ends bit-identical to an uninterrupted one, summary
included (but ``wall_s`` and ``resumed_from``). Resuming a finished run
changes nothing and says so.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import torch

from .. import checkpoints
from ..dataset.contract import SamplerSplits
from ..devices import resolve_precision, select_device
from ..errors import DivergedError, InputError
from ..files import optimizer_from_flat, optimizer_to_flat, read_json, write_json, write_text
from .checkpoint import FORMAT, model_files, run_from
from .config import TrainConfig
from .evaluation import RolloutProtocol, evaluate
from .normalization import estimate_stats
from .registry import get_method, method_of


def _validation_protocol(cfg: TrainConfig) -> RolloutProtocol:
    return RolloutProtocol.of_training(cfg, cfg.validation_batches, cfg.seed + 12345)


def _write_metrics(out: Path, history: list[dict]) -> None:
    write_text(out / "metrics.jsonl", "".join(json.dumps(row) + "\n" for row in history))


def _finished_result(out: Path, step: int) -> dict | None:
    """The run's result.json if it is the summary of checkpoint ``step`` (the run ended there), else None."""
    path = out / "result.json"
    if not path.exists():
        return None
    result = read_json(path)
    return result if result.get("steps") == step else None


def train(model_config: Any, cfg: TrainConfig, data: SamplerSplits, out: str | Path, resume: bool = False,
          progress: bool = True, stop_after: int | None = None) -> dict:
    """Train the method of ``model_config`` (a registered config) per ``cfg`` on ``data.train``,
    validating on ``data.validation``; write the run to ``out``.

    ``resume=True`` continues the run in ``out`` from its last consistent
    checkpoint (the saved model and loop settings win over the arguments,
    except that ``cfg.steps`` can extend the run). ``stop_after`` ends the run
    early at that step (with a checkpoint) as if interrupted; the schedule is
    still the one of ``cfg.steps``. Returns a JSON-able summary (also written
    to ``out/result.json``).
    """
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    out = Path(out)
    history: list[dict] = []
    start = 0
    loss_ema = None
    if resume:
        ckpt = checkpoints.load_latest(out)
        run = run_from(ckpt.model_meta, ckpt.model_tensors, out)
        if run.training is None:
            raise InputError("the model was saved without its training settings; it cannot be resumed", out)
        cfg = dataclasses.replace(run.training, steps=max(cfg.steps, run.training.steps))
        model, model_config, start = run.model, run.model.config, ckpt.step
        finished = _finished_result(out, start)
        if start >= cfg.steps and finished is not None:
            return {**finished, "note": f"already trained to step {start} of {cfg.steps}; nothing changed "
                                        "(pass a larger --steps to train further)"}
        history = ckpt.trainer_state["history"]
        loss_ema = ckpt.trainer_state.get("train_loss_ema")
        _write_metrics(out, history)
    else:
        if checkpoints.exists(out):
            raise InputError("a run already exists here; pass --resume or choose another --out", out)
        stats = estimate_stats(data.train, torch.Generator().manual_seed(cfg.seed + 777), cfg.stats_batches,
                               num_worlds=max(cfg.num_worlds, 8), num_trajectories=cfg.num_trajectories,
                               length=cfg.trajectory_length)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            model = get_method(method_of(model_config)).model(model_config, stats)
    name = method_of(model_config)
    device = select_device(cfg.device)
    precision = resolve_precision(cfg.precision, device)
    model.to(device).train()
    objective = get_method(name).objective(model, cfg)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.steps, eta_min=cfg.lr_min)
    gen = torch.Generator().manual_seed(cfg.seed)
    if resume:
        optimizer_from_flat(opt, {k: v.to(device) if k.startswith("optimizer.") and v.dim() > 0 else v
                                  for k, v in ckpt.trainer_tensors.items()}, ckpt.trainer_state["optimizer"])
        sched.load_state_dict(ckpt.trainer_state["scheduler"])
        sched.T_max = cfg.steps
        gen.set_state(ckpt.trainer_tensors["rng.sampler"])

    def save(step: int) -> None:
        tensors, rest = optimizer_to_flat(opt)
        tensors["rng.sampler"] = gen.get_state()
        checkpoints.save(out, step, *model_files(model, cfg, {"data": data.description}), tensors,
                         {"optimizer": rest, "scheduler": sched.state_dict(), "history": history,
                          "train_loss_ema": loss_ema}, FORMAT)

    nw = min(cfg.num_worlds, data.train.num_worlds)
    writer = SummaryWriter(str(out / "tensorboard"), purge_step=start if resume else None)
    t0 = time.perf_counter()
    end = cfg.steps if stop_after is None else min(cfg.steps, stop_after)
    bar = tqdm(range(start, end), initial=start, total=cfg.steps, disable=not progress,
               file=sys.stderr, desc=f"train {name}", dynamic_ncols=True)
    step = start
    try:
        for step in bar:
            opt.zero_grad(set_to_none=True)
            total = 0.0
            for _ in range(cfg.grad_accum):
                batch = data.train.sample(nw, cfg.num_trajectories, cfg.trajectory_length, gen).to(device)
                with torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16"):
                    loss = objective.loss(batch, gen)
                if not torch.isfinite(loss):
                    raise DivergedError(f"training loss is {float(loss)} at step {step} (non-finite data, or "
                                        "a learning rate too large?)")
                (loss / cfg.grad_accum).backward()
                total += float(loss.detach()) / cfg.grad_accum
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip or float("inf"))
            opt.step()
            sched.step()
            loss_ema = total if loss_ema is None else 0.9 * loss_ema + 0.1 * total
            writer.add_scalar("train/loss", total, step + 1)
            writer.add_scalar("train/lr", opt.param_groups[0]["lr"], step + 1)
            writer.add_scalar("train/grad_norm", float(grad_norm), step + 1)
            for scalar, value in objective.scalars().items():
                writer.add_scalar(f"train/{scalar}", value, step + 1)
            bar.set_postfix(loss=f"{loss_ema:.3g}")
            done = step + 1
            if done % cfg.validate_every == 0 or done == cfg.steps:
                objective.refresh(data.train)
                val = evaluate(model, data.validation, _validation_protocol(cfg), device)
                history.append({"step": done, "train_loss": total, **{f"val_{k}": v for k, v in val.items()}})
                for k, v in val.items():
                    writer.add_scalar(f"val/{k}", v, done)
                with (out / "metrics.jsonl").open("a") as f:
                    f.write(json.dumps(history[-1]) + "\n")
            if done % cfg.checkpoint_every == 0 or done == end:
                save(done)
    finally:
        writer.close()
    if start >= end:  # nothing to do: already trained that far
        step = start - 1
    result = {"method": name, "out": str(out), "device": str(device), "precision": precision, "steps": step + 1,
              "resumed_from": start if resume else None, "wall_s": time.perf_counter() - t0,
              "num_parameters": model.num_parameters(), "model": dataclasses.asdict(model.config),
              "train_loss_ema": loss_ema, **(history[-1] if history else {})}
    result.pop("step", None)
    write_json(out / "result.json", result)
    return result
