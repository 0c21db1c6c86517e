"""Checkpoints: safetensors for tensors, JSON for everything else; never pickle.

A run directory holds

    model.safetensors   model state (weights + normaliser buffers + alpha prior)
    model.json          {"format", "version", "step", "model": VAConfig, "stats": NormalizerStats}
    trainer.safetensors optimizer moments, RNG state            (training only)
    trainer.json        step, TrainConfig, optimizer param groups, scheduler state

Every file is written atomically (``vertiadaptor.files``). The JSON files are written
last and each safetensors file carries the step in its metadata, so a reader
can detect a checkpoint interrupted between files (``load_*`` raise
``InputError`` naming the file).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from ..errors import InputError
from ..files import read_json, read_tensors, write_json, write_tensors
from .normalization import NormalizerStats
from .va import VA, VAConfig

FORMAT = "vertiadaptor.va"
VERSION = 1


def save_model(model: VA, run_dir: str | Path, step: int = 0) -> None:
    run_dir = Path(run_dir)
    write_tensors(run_dir / "model.safetensors", model.state_dict(), {"step": str(step), "format": FORMAT})
    write_json(run_dir / "model.json", {"format": FORMAT, "version": VERSION, "step": step,
                                         "model": dataclasses.asdict(model.config),
                                         "stats": dataclasses.asdict(model.stats())})


def load_model(run_dir: str | Path, map_location: str | torch.device = "cpu") -> VA:
    """The model of a run directory (or of a directory holding model.json + model.safetensors)."""
    run_dir = Path(run_dir)
    meta = read_json(run_dir / "model.json")
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise InputError(f"not a {FORMAT} v{VERSION} model (format {meta.get('format')}, "
                         f"version {meta.get('version')})", run_dir / "model.json")
    model = VA(VAConfig(**meta["model"]), NormalizerStats(**meta["stats"]))
    state = read_tensors(run_dir / "model.safetensors", meta["step"])
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        raise InputError(f"weights do not match the config ({e})", run_dir / "model.safetensors") from e
    return model.to(map_location)
