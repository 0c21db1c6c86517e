"""Training checkpoints: one write order and one consistency check for every trainer (embed, models).

A checkpoint at step S is three atomic writes, in this order:

1. ``trainer-<S>.safetensors``: the trainer state (optimizer moments, RNG
   states as tensors; the JSON-able rest, the model's JSON and the sha256 of
   the model tensors in its metadata) -- one file, so it is whole or absent;
2. ``model.safetensors``: the model tensors, with the step and their sha256;
3. ``model.json``: the model's config and metadata, with the same step and sha256.

Only then are older ``trainer-*.safetensors`` removed, and with them the
temporary files a write killed midway left (``files.atomic_write`` stages
every file as a hidden ``.tmp`` beside it; a SIGKILL cannot remove it). The model files are
what inference reads (``model.json`` last, so a reader that sees it sees
matching weights); the weights file is what a resume trusts: it continues
from the trainer state whose step *and* model hash match
``model.safetensors``. A kill between any two writes therefore resumes
exactly: before (2) the previous trainer state still matches the previous
weights; between (2) and (3) the new trainer state matches the new weights
and ``model.json`` is rewritten from the copy in that state.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import torch
from safetensors import safe_open

from . import validate
from .errors import InputError
from .files import read_json, read_tensors, write_json, write_tensors

MODEL_WEIGHTS, MODEL_META = "model.safetensors", "model.json"
_TRAINER_GLOB = "trainer-*.safetensors"
_TEMPORARY_GLOBS = tuple(f".{name}.*.tmp" for name in (MODEL_WEIGHTS, MODEL_META, _TRAINER_GLOB))


def trainer_file(run_dir: Path, step: int) -> Path:
    return Path(run_dir) / f"trainer-{step:08d}.safetensors"


def tensors_digest(tensors: dict[str, torch.Tensor]) -> str:
    """sha256 (hex) over names, dtypes, shapes and bytes, in name order."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().contiguous().cpu()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def check_weights(recorded: object, tensors: dict[str, torch.Tensor], path: Path) -> None:
    """InputError naming ``path`` (the weights file ``tensors`` were read from) unless their sha256
    (:func:`tensors_digest`) is ``recorded``, the one its model.json holds: a weight altered on disk, or a
    model.json of another run, is refused on load."""
    digest = tensors_digest(tensors)
    if digest != recorded:
        raise InputError(f"the weights' sha256 is {digest}, but model.json records {recorded!r}: the weights were "
                         "altered, or model.json belongs to another run", path)


@dataclasses.dataclass
class Checkpoint:
    """A consistent checkpoint read back by :func:`load_latest`."""

    step: int
    model_tensors: dict[str, torch.Tensor]
    model_meta: dict
    trainer_tensors: dict[str, torch.Tensor]
    trainer_state: dict


def exists(run_dir: str | Path) -> bool:
    """True if ``run_dir`` holds model weights to resume from. A trainer state alone is what a kill
    during the run's first checkpoint leaves: nothing to resume (a new run there overwrites it)."""
    return (Path(run_dir) / MODEL_WEIGHTS).exists()


def remove_stale_temporaries(run_dir: str | Path) -> None:
    """Delete the temporary files of checkpoint writes killed midway (none is being written: one trainer a
    run folder)."""
    for pattern in _TEMPORARY_GLOBS:
        for stale in Path(run_dir).glob(pattern):
            stale.unlink(missing_ok=True)


def clear(run_dir: str | Path) -> None:
    """Delete a run folder's checkpoint (model files, trainer states, their temporaries)."""
    run_dir = Path(run_dir)
    for name in (MODEL_META, MODEL_WEIGHTS):
        (run_dir / name).unlink(missing_ok=True)
    for old in run_dir.glob(_TRAINER_GLOB):
        old.unlink(missing_ok=True)
    remove_stale_temporaries(run_dir)


def save(run_dir: str | Path, step: int, model_tensors: dict[str, torch.Tensor], model_meta: dict,
         trainer_tensors: dict[str, torch.Tensor], trainer_state: dict, weights_format: str) -> None:
    """Write a checkpoint at ``step`` in the order of the module docstring.

    ``model_meta`` is the model's JSON (``step`` and ``sha256`` are added);
    ``trainer_state`` any JSON-able trainer state; ``weights_format`` goes in
    the model weights' metadata.
    """
    run_dir = Path(run_dir)
    digest = tensors_digest(model_tensors)
    model_json = {**model_meta, "step": int(step), "sha256": digest}
    this = trainer_file(run_dir, step)
    write_tensors(this, trainer_tensors, {"step": str(step), "model_sha256": digest,
                                          "state": json.dumps(trainer_state), "model_json": json.dumps(model_json)})
    write_tensors(run_dir / MODEL_WEIGHTS, model_tensors, {"step": str(step), "sha256": digest,
                                                           "format": weights_format})
    write_json(run_dir / MODEL_META, model_json)
    for old in run_dir.glob(_TRAINER_GLOB):
        if old != this:
            old.unlink(missing_ok=True)
    remove_stale_temporaries(run_dir)


def _metadata(path: Path) -> dict:
    try:
        with safe_open(str(path), framework="pt") as f:
            return f.metadata() or {}
    except Exception as e:  # safetensors raises its own error types
        raise InputError(f"not a readable safetensors file ({e})", path) from None


def load_latest(run_dir: str | Path) -> Checkpoint:
    """The last consistent checkpoint of ``run_dir`` (module docstring); repairs an interrupted
    ``model.json`` and removes trainer states that belong to no weights. ``InputError`` says what to do
    when nothing consistent is left."""
    run_dir = Path(run_dir)
    remove_stale_temporaries(run_dir)
    weights = run_dir / MODEL_WEIGHTS
    if not weights.exists():
        raise InputError("no checkpoint to resume (model.safetensors is missing; the run was stopped before "
                         "its first checkpoint was complete): run it again to start it afresh", run_dir)
    step = _step_of(_metadata(weights), weights)
    model_tensors = read_tensors(weights, step)
    digest = tensors_digest(model_tensors)
    trainer = trainer_file(run_dir, step)
    if not trainer.exists():
        raise InputError(f"model.safetensors is at step {step} but {trainer.name} is missing, so the "
                         "optimizer state of these weights is lost; the model itself is usable, but to "
                         "train further start a new out folder (resume=False starts this one again)", run_dir,
                         field=("out", "resume"))
    meta = _metadata(trainer)
    if meta.get("model_sha256") != digest or meta.get("step") != str(step):
        raise InputError(f"{trainer.name} does not belong to model.safetensors (step {meta.get('step')} vs "
                         f"{step}, model hash differs: the files come from different runs?); start a new out "
                         "folder or pass resume=False", run_dir, field=("out", "resume"))
    model_meta = _json_field(meta, "model_json", trainer)
    state = _json_field(meta, "state", trainer)
    on_disk = read_json(run_dir / MODEL_META) if (run_dir / MODEL_META).exists() else {}
    if not isinstance(on_disk, dict) or on_disk.get("step") != step or on_disk.get("sha256") != digest:
        write_json(run_dir / MODEL_META, model_meta)
    for other in run_dir.glob(_TRAINER_GLOB):
        if other != trainer:
            other.unlink(missing_ok=True)
    return Checkpoint(step, model_tensors, model_meta, read_tensors(trainer, step), state)


def _step_of(meta: dict, path: Path) -> int:
    """The ``step`` of a safetensors file's metadata: an integer >= 0."""
    try:
        step = int(meta.get("step", ""))
    except ValueError:
        raise InputError(f"metadata step must be an integer, got {meta.get('step')!r}", path) from None
    return validate.integer(step, "metadata step", path, at_least=0)


def _json_field(meta: dict, name: str, path: Path) -> dict:
    """The JSON object in the metadata field ``name`` of a trainer state."""
    try:
        value = json.loads(validate.text(meta.get(name), f"metadata {name}", path))
    except json.JSONDecodeError as e:
        raise InputError(f"metadata {name} is not valid JSON ({e})", path) from None
    return validate.mapping(value, f"metadata {name}", path)
