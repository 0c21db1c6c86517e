"""The shared training loop against oracles: a quadratic whose optimum is known, the cosine schedule in closed
form, resume after an interruption equal to the uninterrupted run (same process), the resume rule, progress."""

from __future__ import annotations

import json
import math

import pytest
import torch
from torch import nn

from vertiadaptor import checkpoints, trainer
from vertiadaptor.errors import DivergedError, InputError
from vertiadaptor.progress import Progress


class Quadratic(trainer.Task):
    """``||A w - b||^2 / n`` (+ noise of the task's own generator, an RNG state to resume); records ``w``."""

    weights_format = "test"

    def __init__(self, A: torch.Tensor, b: torch.Tensor, noise: float = 0.0, seed: int = 0):
        self.model = nn.Module()
        self.model.w = nn.Parameter(torch.zeros(A.shape[1], dtype=torch.float64))
        self.A, self.b, self.noise = A, b, noise
        self.generator = torch.Generator().manual_seed(seed)
        self.seen: list[torch.Tensor] = []

    def loss(self, step: int):
        self.seen.append(self.model.w.detach().clone())
        shift = self.noise * torch.randn(self.b.shape, generator=self.generator, dtype=torch.float64)
        return (self.A @ self.model.w - self.b - shift).pow(2).mean(), {"w0": float(self.model.w[0].detach())}

    def validate(self) -> dict:
        optimum = torch.linalg.lstsq(self.A, self.b[:, None]).solution[:, 0]
        return {"distance": float((self.model.w.detach() - optimum).norm())}

    def model_files(self):
        return {"w": self.model.w.detach()}, {"format": "test"}

    def state(self):
        return {"rng": self.generator.get_state()}, {"seen": len(self.seen)}

    def load_state(self, tensors, state):
        self.generator.set_state(tensors["rng"])


def _problem():
    g = torch.Generator().manual_seed(3)
    return torch.randn(20, 4, generator=g, dtype=torch.float64), torch.randn(20, generator=g, dtype=torch.float64)


def _fit(out, cfg, task, **kw):
    def build(ckpt, device):
        if ckpt is not None:
            task.model.w.data.copy_(ckpt.model_tensors["w"])
        return task
    return trainer.fit(out, cfg, {"lr": cfg.lr, "steps": cfg.steps}, build, progress=False, **kw)


def test_the_loop_finds_the_optimum_of_a_quadratic(tmp_path):
    A, b = _problem()
    cfg = trainer.LoopConfig(steps=600, lr=0.05, lr_min=1e-4, validate_every=200, device="cpu", tensorboard=False)
    result = _fit(tmp_path, cfg, Quadratic(A, b))
    assert result["val"]["distance"] < 1e-3
    history = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [h["step"] for h in history] == [200, 400, 600]
    assert history[0]["val"]["distance"] > history[-1]["val"]["distance"]


def test_the_learning_rate_follows_the_cosine_in_closed_form(tmp_path):
    """With a constant gradient Adam moves every step by exactly lr / (1 + eps): the steps show the schedule."""

    class Constant(Quadratic):
        def loss(self, step):
            self.seen.append(self.model.w.detach().clone())
            return self.model.w.sum(), {}

    lr, lr_min, steps = 0.1, 0.01, 10
    cfg = trainer.LoopConfig(steps=steps, lr=lr, lr_min=lr_min, device="cpu", tensorboard=False)
    task = Constant(*_problem())
    _fit(tmp_path, cfg, task)
    moves = [float(a[0] - b[0]) for a, b in zip(task.seen, task.seen[1:])]
    expected = [lr_min + (lr - lr_min) * (1 + math.cos(math.pi * t / steps)) / 2 for t in range(steps - 1)]
    assert moves == pytest.approx([e / (1 + 1e-8) for e in expected], rel=1e-9)
    assert trainer.lr_at(cfg, 0) == lr and trainer.lr_at(cfg, steps) == pytest.approx(lr_min, rel=1e-12)


def test_resume_after_an_interruption_equals_the_uninterrupted_run(tmp_path):
    A, b = _problem()
    cfg = trainer.LoopConfig(steps=12, lr=0.05, validate_every=4, checkpoint_every=4, device="cpu",
                             tensorboard=False)
    full = _fit(tmp_path / "full", cfg, Quadratic(A, b, noise=0.3))
    part = _fit(tmp_path / "part", cfg, Quadratic(A, b, noise=0.3), stop_after=6)
    assert part["steps"] == 6 and checkpoints.load_latest(tmp_path / "part").step == 6
    resumed = _fit(tmp_path / "part", cfg, Quadratic(A, b, noise=0.3))  # a new process would build it anew
    assert resumed["resumed_from"] == 6 and resumed["steps"] == 12
    a = checkpoints.load_latest(tmp_path / "full").model_tensors["w"]
    c = checkpoints.load_latest(tmp_path / "part").model_tensors["w"]
    assert torch.equal(a, c)  # the very same computation: bit-identical
    assert resumed["train_loss"] == full["train_loss"] and resumed["train_loss_ema"] == full["train_loss_ema"]
    again = _fit(tmp_path / "part", cfg, Quadratic(A, b, noise=0.3))
    assert again["note"].startswith("already trained to step 12 of 12")


def test_another_configuration_is_refused_naming_the_field_and_no_resume_restarts(tmp_path):
    A, b = _problem()
    cfg = trainer.LoopConfig(steps=4, lr=0.05, device="cpu", tensorboard=False)
    _fit(tmp_path, cfg, Quadratic(A, b))
    other = trainer.LoopConfig(steps=8, lr=0.01, device="cpu", tensorboard=False)
    with pytest.raises(InputError, match=r"lr: 0\.05 there, 0\.01 here") as refused:
        _fit(tmp_path, other, Quadratic(A, b))
    assert "steps" not in str(refused.value)  # more steps train further
    restarted = _fit(tmp_path, other, Quadratic(A, b), resume=False)
    assert restarted["resumed_from"] is None and checkpoints.load_latest(tmp_path).trainer_state["config"]["lr"] == 0.01


def test_a_non_finite_loss_stops_the_run(tmp_path):
    A, b = _problem()
    cfg = trainer.LoopConfig(steps=4, device="cpu", tensorboard=False)
    with pytest.raises(DivergedError, match="step 0"):
        _fit(tmp_path, cfg, Quadratic(A, b * float("nan")))


def test_progress_goes_to_stderr_only(capsys):
    with Progress("work", "it").start(3) as bar:
        bar.advance(1, loss=0.5)
        bar.note("one line")
        bar.advance(2)
    captured = capsys.readouterr()
    assert captured.out == "" and "work: one line" in captured.err and "3/3" in captured.err
    with Progress("quiet", enabled=False).start(3) as bar:
        bar.advance(3)
        bar.note("nothing")
    assert capsys.readouterr() == ("", "")
