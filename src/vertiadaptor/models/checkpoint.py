"""Checkpoints: safetensors for tensors, JSON for everything else; never pickle.

A run directory holds

    model.safetensors   model state (weights + normaliser buffers + alpha prior)
    model.json          {"format", "version", "step", "model": VAConfig, "stats": NormalizerStats}
    trainer.safetensors optimizer moments, RNG state            (training only)
    trainer.json        step, TrainConfig, optimizer param groups, scheduler state

Every file is written to a temporary file in the same directory and moved
into place with ``os.replace`` (atomic on POSIX). The JSON files are written
last and each safetensors file carries the step in its metadata, so a reader
can detect a checkpoint interrupted between files (``load_*`` raise
``InputError`` naming the file).
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from safetensors import safe_open

from ..errors import InputError
from .normalization import NormalizerStats
from .va import VA, VAConfig

FORMAT = "vertiadaptor.va"
VERSION = 1


def _atomic_write(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json(path: Path, obj: Any) -> None:
    _atomic_write(path, lambda tmp: Path(tmp).write_text(json.dumps(obj, indent=2) + "\n"))


def write_tensors(path: Path, tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> None:
    tensors = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    _atomic_write(path, lambda tmp: save_file(tensors, tmp, metadata=metadata))


def read_json(path: Path) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError as e:
        raise InputError("missing checkpoint file", path) from e
    except json.JSONDecodeError as e:
        raise InputError(f"not valid JSON ({e})", path) from e


def read_tensors(path: Path, step: int | None = None) -> dict[str, torch.Tensor]:
    if not Path(path).exists():
        raise InputError("missing checkpoint file", path)
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
        tensors = load_file(str(path))
    except Exception as e:  # safetensors raises its own error types
        raise InputError(f"not a readable safetensors file ({e})", path) from e
    if step is not None and meta.get("step") != str(step):
        raise InputError(f"step {meta.get('step')} does not match the JSON's step {step} "
                         "(checkpoint interrupted while writing?)", path)
    return tensors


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


def optimizer_to_flat(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    """Split an optimizer state dict into tensors (safetensors) and JSON-able rest."""
    sd = opt.state_dict()
    tensors, scalars = {}, {}
    for pid, st in sd["state"].items():
        for name, v in st.items():
            if isinstance(v, torch.Tensor):
                tensors[f"optimizer.{pid}.{name}"] = v
            else:
                scalars[f"{pid}.{name}"] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def optimizer_from_flat(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], rest: dict) -> None:
    state: dict[int, dict] = {}
    for key, v in tensors.items():
        if key.startswith("optimizer."):
            _, pid, name = key.split(".", 2)
            state.setdefault(int(pid), {})[name] = v
    for key, v in rest["scalars"].items():
        pid, name = key.split(".", 1)
        state.setdefault(int(pid), {})[name] = v
    opt.load_state_dict({"state": state, "param_groups": rest["param_groups"]})
