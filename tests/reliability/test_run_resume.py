"""Runs killed while checkpointing resume to exactly the uninterrupted run, summary included; resuming a
finished run changes nothing."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file

from vertiadaptor.dataset import SamplerSplits, SyntheticFamily
from vertiadaptor.models import TrainConfig, VAConfig, train

SMALL = VAConfig(k=3, hidden=12, embed_hidden=8)
CFG = TrainConfig(steps=6, num_worlds=3, num_trajectories=5, num_examples=2, trajectory_length=10, validate_every=2,
                  validation_batches=1, checkpoint_every=2, stats_batches=1)
PER_SESSION = ("wall_s", "resumed_from", "out")
"""summary fields that describe the session (wall times), not the run; and the validation's ``adapt_s``"""


@pytest.fixture(scope="module")
def data() -> SamplerSplits:
    return SamplerSplits(*SyntheticFamily(seed=0).splits(32, 8))


@pytest.fixture(scope="module")
def uninterrupted(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("full") / "run"
    return out, train(SMALL, CFG, data, out, progress=False)


def _run_files(out) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(out.iterdir()) if p.is_file()}


def _summary(result: dict) -> dict:
    val = {k: v for k, v in result["val"].items() if k != "adapt_s"}
    return {**{k: v for k, v in result.items() if k not in PER_SESSION}, "val": val}


def _history(out) -> list[dict]:
    return [_summary(json.loads(line)) for line in (out / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.parametrize("writes", [0, 1, 2])
def test_a_kill_during_a_checkpoint_then_resume_equals_the_uninterrupted_run(writes, data, uninterrupted, tmp_path,
                                                                            kill_checkpoint, monkeypatch):
    """Killed at step 4 before its trainer state (0), after it (1) or after the weights (2)."""
    full_dir, full = uninterrupted
    out = tmp_path / "run"
    kill_checkpoint(4, writes)
    with pytest.raises(KeyboardInterrupt):
        train(SMALL, CFG, data, out, progress=False)
    monkeypatch.undo()
    resumed = train(SMALL, CFG, data, out, progress=False)
    assert resumed["resumed_from"] == (4 if writes == 2 else 2)
    assert _summary(resumed) == _summary(full) and resumed["train_loss_ema"] is not None
    expected = _run_files(full_dir)
    got = _run_files(out)
    assert got.keys() == expected.keys()
    assert got["model.json"] == expected["model.json"]  # its sha256 is the digest of every model tensor
    a, b = load_file(str(out / "model.safetensors")), load_file(str(full_dir / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)  # bit-identical
    assert _history(out) == _history(full_dir) and [row["step"] for row in _history(out)] == [2, 4, 6]


def test_resuming_a_finished_run_changes_nothing_and_says_so(data, uninterrupted, tmp_path):
    full_dir, full = uninterrupted
    before = {p.relative_to(full_dir): (p.read_bytes(), p.stat().st_mtime_ns) for p in full_dir.rglob("*")
              if p.is_file()}
    again = train(SMALL, CFG, data, full_dir, progress=False)
    assert again["note"].startswith("already trained to step 6 of 6; nothing changed")
    assert {k: v for k, v in again.items() if k != "note"} == json.loads((full_dir / "result.json").read_text())
    after = {p.relative_to(full_dir): (p.read_bytes(), p.stat().st_mtime_ns) for p in full_dir.rglob("*")
             if p.is_file()}
    assert after == before
