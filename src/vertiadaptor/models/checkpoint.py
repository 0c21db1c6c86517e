"""Checkpoints: safetensors for tensors, JSON for everything else; never pickle.

A run directory holds

    model.safetensors   model state (weights + normaliser buffers + alpha prior)
    model.json          {"format", "version", "method", "step", "model": VAConfig | BaselineConfig,
                         "stats": NormalizerStats}   ("method" absent in old runs: "va")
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


def save_model(model, run_dir: str | Path, step: int = 0) -> None:
    """Write a VA or a ``baselines.Baseline`` (its ``method`` recorded in model.json)."""
    run_dir = Path(run_dir)
    write_tensors(run_dir / "model.safetensors", model.state_dict(), {"step": str(step), "format": FORMAT})
    write_json(run_dir / "model.json", {"format": FORMAT, "version": VERSION,
                                         "method": getattr(model, "method", "va"), "step": step,
                                         "model": dataclasses.asdict(model.config),
                                         "stats": dataclasses.asdict(model.stats())})


def load_model(run_dir: str | Path, map_location: str | torch.device = "cpu"):
    """The model of a run directory (or of a directory holding model.json + model.safetensors):
    a VA, or a ``baselines.Baseline`` if model.json names another method."""
    run_dir = Path(run_dir)
    meta = read_json(run_dir / "model.json")
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise InputError(f"not a {FORMAT} v{VERSION} model (format {meta.get('format')}, "
                         f"version {meta.get('version')})", run_dir / "model.json")
    method = meta.get("method", "va")
    if method == "va":
        model = VA(VAConfig(**meta["model"]), NormalizerStats(**meta["stats"]))
    else:
        from .baselines import BASELINES, Baseline, BaselineConfig

        if method not in BASELINES or meta["model"].get("method") != method:
            raise InputError(f"unknown method {method!r} (config says {meta['model'].get('method')!r})",
                             run_dir / "model.json")
        model = Baseline(BaselineConfig(**meta["model"]), NormalizerStats(**meta["stats"]))
    state = read_tensors(run_dir / "model.safetensors", meta["step"])
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        raise InputError(f"weights do not match the config ({e})", run_dir / "model.safetensors") from e
    return model.to(map_location)
