"""The one training loop of every trainer (the SWAEs, the kinodynamic models); a trainer is a :class:`Task`.

:func:`fit` runs a task for ``LoopConfig.steps`` optimizer steps. Step t
(0-based): the learning rate is :func:`lr_at` (cosine from ``lr`` at step 0
to ``lr_min`` at step ``steps``); ``task.micro_batches`` losses
``task.loss(t)`` run under autocast (bfloat16 when ``precision`` resolves to
bf16, ``devices.resolve_precision``) and are backpropagated (each divided by
the count); the gradient norm is clipped at ``task.grad_clip`` (off: None) and
logged either way; one Adam step. TensorBoard scalars go to
``OUT/tensorboard`` (``train/loss``, ``train/lr``, ``train/grad_norm``, the
task's own ``train/<name>``, ``val/<name>``). Every ``validate_every`` steps
and at the last one, ``task.validate()`` gives a history row ``{"step",
"train_loss", "val": {...}}`` (``OUT/metrics.jsonl``); every
``checkpoint_every`` steps and at the end a checkpoint
(``vertiadaptor.checkpoints``: the optimizer, the history, the loss EMA, the
schedule, the run's configuration and the task's own state first, the model
last). A loss that is not finite raises ``DivergedError``.

Resume (``vertiadaptor.resume``): a run folder that holds a checkpoint is
continued when its recorded configuration equals the one asked for (but the
fields of :data:`RESUMABLE`: ``steps`` may grow to train further); otherwise
the run is refused naming the differing fields; ``resume=False`` deletes the
run's files and starts from scratch. The task restores every random state it
owns, so a run killed and resumed in the same process settings ends
bit-identical to an uninterrupted one; resuming a finished run changes nothing
and says so.
"""

from __future__ import annotations

import abc
import dataclasses
import json
import math
import shutil
import time
from pathlib import Path
from typing import Callable

import torch
from torch import nn

from . import checkpoints, validate
from .devices import Precision, precision_autocast, resolve_precision, select_device
from .errors import ConfigError, DivergedError, InputError
from .files import optimizer_from_flat, optimizer_to_flat, read_json, write_json, write_text
from .progress import Progress
from .resume import check_same

RESUMABLE = ("steps", "checkpoint_every", "device", "tensorboard")
"""loop fields a resumed run may change: they do not shape the weights up to the checkpoint"""
RUN_FILES = ("metrics.jsonl", "result.json")
"""files of a run folder besides its checkpoint and ``tensorboard/``"""


@dataclasses.dataclass
class LoopConfig:
    """The options every trainer shares (the flags of ``train`` and ``embed train`` alike)."""

    steps: int = 1000
    """optimizer steps (raise it and run the same command again to train further)"""
    lr: float = 1e-3
    """Adam learning rate at step 0 (cosine schedule down to --lr-min at the last step)"""
    lr_min: float = 1e-5
    """learning rate at the end of the cosine schedule"""
    validate_every: int = 100
    """optimizer steps between validations (also run at the last step)"""
    checkpoint_every: int = 100
    """optimizer steps between checkpoints (also written at the end)"""
    precision: Precision = "fp32"
    """bf16: the training loss's matrix products and convolutions in bfloat16 (autocast); the weights, the
    optimizer, validation and every later use of the model stay fp32. auto: bf16 where the device multiplies
    bf16 in hardware (AMX or AVX512-BF16 CPUs, GPUs with bf16), else fp32"""
    seed: int = 0
    """seed of the initial weights and of every random draw of training"""
    device: str = "auto"
    """compute device: auto (CUDA when present), cpu, cuda, cuda:N"""
    tensorboard: bool = True
    """write TensorBoard scalars to OUT/tensorboard"""

    def __post_init__(self) -> None:
        with validate.of_field("seed"):
            validate.seed(self.seed, "seed")
        bad = [f for f in ("steps", "validate_every", "checkpoint_every") if getattr(self, f) < 1]
        if bad or not 0 < self.lr_min <= self.lr:
            raise ConfigError(f"need positive {', '.join(bad) or 'steps, validate_every, checkpoint_every'} and "
                              f"0 < lr_min <= lr; got steps={self.steps}, validate_every={self.validate_every}, "
                              f"checkpoint_every={self.checkpoint_every}, lr={self.lr}, lr_min={self.lr_min}")


def lr_at(cfg: LoopConfig, step: int) -> float:
    """The learning rate of optimizer step ``step`` (0-based): lr_min + (lr - lr_min) (1 + cos(pi t / steps)) / 2."""
    t = min(step / cfg.steps, 1.0)
    return cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1.0 + math.cos(math.pi * t))


class Task(abc.ABC):
    """What :func:`fit` trains: ``model`` (on its device), the loss of one micro-batch, validation, the model
    files of a checkpoint and the task's own resumable state."""

    model: nn.Module
    weights_format: str
    """``format`` written into the weights' metadata"""
    micro_batches: int = 1
    """losses (micro-batches) per optimizer step"""
    grad_clip: float | None = None
    """gradient-norm clipping (None: off)"""

    @abc.abstractmethod
    def loss(self, step: int) -> tuple[torch.Tensor, dict[str, float]]:
        """A scalar loss of one micro-batch of step ``step``, differentiable in the model's parameters, and
        diagnostics logged as ``train/<name>``."""

    @abc.abstractmethod
    def validate(self) -> dict:
        """Validation metrics (JSON-able; scalars are logged as ``val/<name>``)."""

    @abc.abstractmethod
    def model_files(self) -> tuple[dict[str, torch.Tensor], dict]:
        """The model's tensors and JSON (``checkpoints.save``)."""

    def state(self) -> tuple[dict[str, torch.Tensor], dict]:
        """Tensors and JSON of the task's own resumable state (e.g. a sampler's RNG)."""
        return {}, {}

    def load_state(self, tensors: dict[str, torch.Tensor], state: dict) -> None:
        """Restore what :meth:`state` returned."""

    def summary(self) -> dict:
        """Extra fields of the run's result."""
        return {}


def clear_run(out: Path) -> None:
    """Delete a run folder's checkpoint, history, result and TensorBoard logs (nothing else in it)."""
    checkpoints.clear(out)
    for name in RUN_FILES:
        (out / name).unlink(missing_ok=True)
    shutil.rmtree(out / "tensorboard", ignore_errors=True)


def _resume_from(out: Path, cfg: LoopConfig, record: dict,
                 upgrade_record: Callable[[dict], dict]) -> checkpoints.Checkpoint:
    ckpt = checkpoints.load_latest(out)
    trainer = checkpoints.trainer_file(out, ckpt.step)
    state = ckpt.trainer_state
    missing = [k for k in ("config", "optimizer", "scheduler", "history") if k not in state]
    if missing:
        raise InputError(f"this trainer state has no {', '.join(missing)} (written by an older version?): it "
                         "cannot be resumed; resume=False starts the run again", trainer, field="resume")
    validate.mapping(state["config"], "state.config", trainer)
    optimizer = validate.mapping(state["optimizer"], "state.optimizer", trainer)
    validate.has_keys(optimizer, ("param_groups", "scalars"), "state.optimizer", trainer)
    validate.mapping(optimizer["scalars"], "state.optimizer.scalars", trainer)
    scheduler = validate.has_keys(validate.mapping(state["scheduler"], "state.scheduler", trainer), ("steps",),
                                  "state.scheduler", trainer)
    validate.integer(scheduler["steps"], "state.scheduler.steps", trainer, at_least=1)
    history = state["history"]
    if not isinstance(history, list) or not all(isinstance(row, dict) for row in history):
        raise InputError("state.history must be a list of JSON objects", trainer)
    if state.get("train_loss_ema") is not None:
        validate.number(state["train_loss_ema"], "state.train_loss_ema", trainer)
    validate.mapping(state.get("task", {}), "state.task", trainer)
    check_same(upgrade_record(state["config"]), record, out, ignore=RESUMABLE)
    return ckpt


def _finished_result(out: Path, step: int) -> dict | None:
    """The run's result.json if it is the summary of checkpoint ``step`` (the run ended there), else None."""
    path = out / "result.json"
    if not path.exists():
        return None
    result = read_json(path)
    return result if result.get("steps") == step else None


def _scalars(values: dict) -> dict[str, float]:
    return {k: float(v) for k, v in values.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}


def fit(out: str | Path, cfg: LoopConfig, record: dict,
        build: Callable[[checkpoints.Checkpoint | None, torch.device], Task], *, resume: bool = True,
        progress: bool = True, desc: str = "train", stop_after: int | None = None,
        upgrade_record: Callable[[dict], dict] = lambda recorded: recorded) -> dict:
    """Run the task ``build(checkpoint or None, device)`` per ``cfg`` in ``out`` (module docstring).

    ``record`` is the run's configuration (JSON-able, with ``cfg``'s fields); a resume compares it with the
    checkpoint's, read by ``upgrade_record`` (a record an older version wrote, in the current layout).
    ``stop_after`` ends the run early at that step (with a checkpoint) as if interrupted; the
    schedule is still the one of ``cfg.steps``. Returns a JSON-able summary (also ``out/result.json``).

    Over 60 lines on purpose: it is the loop every trainer shares, read in its order (restore, step,
    validate, checkpoint, summarise); what differs between trainers is the :class:`Task`'s methods.
    """
    out = Path(out)
    checkpoints.remove_stale_temporaries(out)
    ckpt = None
    if checkpoints.exists(out):
        if resume:
            ckpt = _resume_from(out, cfg, record, upgrade_record)
        else:
            clear_run(out)
    start = 0 if ckpt is None else ckpt.step
    if ckpt is not None:
        cfg = dataclasses.replace(cfg, steps=max(cfg.steps, ckpt.trainer_state["scheduler"]["steps"]))
        record = {**record, "steps": cfg.steps}
        finished = _finished_result(out, start)
        if start >= cfg.steps and finished is not None:
            return {**finished, "note": f"already trained to step {start} of {cfg.steps}; nothing changed "
                                        "(more steps train it further)"}
    device = select_device(cfg.device)
    precision = resolve_precision(cfg.precision, device)
    task = build(ckpt, device)
    model = task.model
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    history: list[dict] = []
    loss_ema = None
    if ckpt is not None:
        state = ckpt.trainer_state
        try:
            optimizer_from_flat(opt, {k: v.to(device) if k.startswith("optimizer.") and v.dim() > 0 else v
                                      for k, v in ckpt.trainer_tensors.items()}, state["optimizer"])
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"state.optimizer does not fit the model's parameters ({type(e).__name__}: {e}); "
                             "resume=False starts the run again", checkpoints.trainer_file(out, start),
                             field="resume") from None
        task.load_state({k.removeprefix("task."): v for k, v in ckpt.trainer_tensors.items()
                         if k.startswith("task.")}, state.get("task", {}))
        history, loss_ema = state["history"], state.get("train_loss_ema")
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / "metrics.jsonl", "".join(json.dumps(row) + "\n" for row in history))

    def save(step: int) -> None:
        tensors, rest = optimizer_to_flat(opt)
        task_tensors, task_state = task.state()
        tensors.update({f"task.{k}": v for k, v in task_tensors.items()})
        schedule = {"kind": "cosine", "lr": cfg.lr, "lr_min": cfg.lr_min, "steps": cfg.steps}
        checkpoints.save(out, step, *task.model_files(), tensors,
                         {"config": record, "optimizer": rest, "scheduler": schedule, "history": history,
                          "train_loss_ema": loss_ema, "task": task_state}, task.weights_format)

    writer = None
    if cfg.tensorboard:
        from torch.utils.tensorboard import SummaryWriter
        writer = SummaryWriter(str(out / "tensorboard"), purge_step=start if ckpt is not None else None)

    def log(values: dict, prefix: str, step: int) -> None:
        if writer is not None:
            for k, v in _scalars(values).items():
                writer.add_scalar(f"{prefix}/{k}", v, step)

    end = cfg.steps if stop_after is None else min(cfg.steps, stop_after)
    t0 = time.perf_counter()
    last: dict[str, float] = {}
    bar = Progress(desc, "step", progress).start(cfg.steps, start)
    try:
        for step in range(start, end):
            lr = lr_at(cfg, step)
            for group in opt.param_groups:
                group["lr"] = lr
            opt.zero_grad(set_to_none=True)
            total, extra = 0.0, {}
            for _ in range(task.micro_batches):
                with precision_autocast(precision, device):
                    loss, extra = task.loss(step)
                if not torch.isfinite(loss):
                    raise DivergedError(f"training loss is {float(loss.detach())} at step {step} (non-finite data, or "
                                        "a learning rate too large?)")
                (loss / task.micro_batches).backward()
                total += float(loss.detach()) / task.micro_batches
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), task.grad_clip or float("inf"))
            opt.step()
            loss_ema = total if loss_ema is None else 0.9 * loss_ema + 0.1 * total
            done = step + 1
            last = {"loss": total, **_scalars(extra)}
            log({**last, "lr": lr, "grad_norm": float(grad_norm)}, "train", done)
            if done % cfg.validate_every == 0 or done == cfg.steps:
                val = task.validate()
                history.append({"step": done, "train_loss": total, "val": val})
                log(val, "val", done)
                with (out / "metrics.jsonl").open("a") as f:
                    f.write(json.dumps(history[-1]) + "\n")
            if done % cfg.checkpoint_every == 0 or done == end:
                save(done)
            bar.advance(1, loss=loss_ema)
    finally:
        bar.close()
        if writer is not None:
            writer.close()
    model.eval()
    result = {"out": str(out), "device": str(device), "precision": precision, "steps": max(end, start),
              "resumed_from": None if ckpt is None else start, "wall_s": time.perf_counter() - t0,
              "train_loss": last.get("loss"), "train_loss_ema": loss_ema, "train": last,
              "val": history[-1]["val"] if history else {}, **task.summary()}
    write_json(out / "result.json", result)
    return result
