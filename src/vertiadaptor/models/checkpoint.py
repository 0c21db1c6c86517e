"""Model files: safetensors for tensors, JSON for everything else; never pickle.

A run directory holds

    model.safetensors   model state (weights + normaliser buffers + alpha prior), with step and sha256
                        (the sha256 is recomputed on every load and must be model.json's)
    model.json          {"format", "version", "method", "step", "sha256", "model": the method's config,
                         "stats": NormalizerStats, "training": TrainConfig | null, "data": {...}}
    trainer-<S>.safetensors   optimizer moments, RNG, history (training only; ``vertiadaptor.checkpoints``)

(model.json's ``data.path``, the dataset store trained on, is relative to the run directory unless absolute:
``files.recorded_path``; :func:`training_store` resolves it. A packed run, ``models.packing``, records none:
its ``swae`` names its own SWAE checkpoints, relative to it, and ``data.trained_on`` the store as provenance.
Its weights may be stored in bfloat16: they are read back as float32.)

Every reader of a run directory takes it through :func:`run_folder`, where the name ``pretrained`` is the prior
shipped with the package (:data:`PRETRAINED_DIR`).

``vertiadaptor.checkpoints`` owns the write order and the consistency check
(trainer state first, model last; resume checks step and hash). The method
named in model.json is looked up in the registry. Version 1 files (before
the shared conditioning module) are read by renaming their tensors; version 1
and 2 files hold the adaptation settings flat in ``model`` (``adapt_*``),
:func:`nested_adaptation` reads them into the config's ``adaptation`` field.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from .. import validate
from ..checkpoints import MODEL_META, MODEL_WEIGHTS, check_weights, tensors_digest
from ..errors import InputError
from ..files import read_json, read_tensors, resolve_recorded, write_json, write_tensors
from .adaptation.settings import FLAT_NAMES, from_flat_names, with_added_fields
from .config import TrainConfig
from .normalization import NormalizerStats
from .registry import get_method, method_of

FORMAT = "vertiadaptor.va"
VERSION = 3
"""3: the config's adaptation settings in its field ``adaptation``; 2: flat ``adapt_*`` fields"""
PRETRAINED = "pretrained"
PRETRAINED_DIR = Path(__file__).resolve().parent / "pretrained"
"""the pretrained prior shipped with the package, a packed run (``make pretrained`` builds it)"""
_V1_CONDITIONING = ("elevation_encoder.", "semantic_encoder.", "embedding_mean", "embedding_std", "control_mean",
                    "control_std", "delta_scale")


@dataclasses.dataclass
class Run:
    """A trained run read back: its model, the method's name, and the loop settings it was trained with."""

    model: torch.nn.Module
    method: str
    step: int
    training: TrainConfig | None
    meta: dict


def model_files(model: torch.nn.Module, training: TrainConfig | None = None,
                extra: dict | None = None) -> tuple[dict[str, torch.Tensor], dict]:
    """The tensors and the JSON (without step and hash) that describe ``model``."""
    meta = {"format": FORMAT, "version": VERSION, "method": method_of(model.config),
            "model": dataclasses.asdict(model.config),
            "stats": dataclasses.asdict(model.conditioning.stats()),
            "training": None if training is None else dataclasses.asdict(training), **(extra or {})}
    return dict(model.state_dict()), meta


def save_model(model: torch.nn.Module, run_dir: str | Path, step: int = 0,
               training: TrainConfig | None = None) -> None:
    """Write model.safetensors then model.json (a model alone, e.g. exported; the trainer writes its
    checkpoints through ``vertiadaptor.checkpoints.save``)."""
    run_dir = Path(run_dir)
    tensors, meta = model_files(model, training)
    digest = tensors_digest(tensors)
    write_tensors(run_dir / MODEL_WEIGHTS, tensors, {"step": str(step), "sha256": digest, "format": FORMAT})
    write_json(run_dir / MODEL_META, {**meta, "step": step, "sha256": digest})


def _upgrade_v1(run_dir: Path, meta: dict, state: dict[str, torch.Tensor]) -> tuple[dict, dict[str, torch.Tensor]]:
    """A version 1 model: config fields that moved, tensors renamed, the loop settings from trainer.json."""
    method = meta.get("method", "va")
    config = {k: v for k, v in meta["model"].items() if k not in ("seed", "method")}
    if method != "maml":
        config.pop("inner_steps", None)
    if config.get("adapt_steps", 0) is None:
        config.pop("adapt_steps")
    state = {("conditioning." + k if k.startswith(_V1_CONDITIONING) else k): v for k, v in state.items()}
    training = None
    if (run_dir / "trainer.json").exists():
        trainer = read_json(run_dir / "trainer.json")
        if not isinstance(trainer, dict) or not isinstance(trainer.get("config"), dict):
            raise InputError("a version 1 trainer.json needs its 'config' object", run_dir / "trainer.json")
        training = {k: v for k, v in trainer["config"].items() if k != "model"}
    return {**meta, "method": method, "model": config, "training": training}, state


def nested_adaptation(model: dict, path: Path | None = None) -> dict:
    """A model config as model.json holds it (``model``), with adaptation settings saved flat (versions 1 and 2:
    ``adapt_ridge``, ``adapt_lr``, ...; ``adaptation_config.FLAT_NAMES``) moved into its ``adaptation`` field
    under their names now, and VA settings added since at the value the run adapted with
    (``settings.with_added_fields``: a run recorded before ``adaptation.precision`` adapted in fp32); a config
    with none of these as it is. InputError naming ``path`` for both forms."""
    flat = {k: v for k, v in model.items() if k in FLAT_NAMES}
    if flat and "adaptation" in model:
        raise InputError(f"model has both adaptation and the flat {', '.join(sorted(flat))}", path)
    recorded = from_flat_names(flat) if flat else model.get("adaptation")
    if not isinstance(recorded, dict):
        return model
    adaptation = with_added_fields(recorded)
    if not flat and adaptation is recorded:
        return model
    return {**{k: v for k, v in model.items() if k not in flat}, "adaptation": adaptation}


def run_folder(run_dir: str | Path) -> Path:
    """``run_dir`` as a path, but the name ``pretrained`` (where no such folder is in the working directory) is
    the shipped prior :data:`PRETRAINED_DIR`; InputError naming that folder when nothing is shipped there."""
    if str(run_dir) != PRETRAINED or Path(run_dir).exists():
        return Path(run_dir)
    if not (PRETRAINED_DIR / MODEL_META).is_file():
        raise InputError("no pretrained prior is shipped in this folder; build it with `make pretrained` in a "
                         "checkout of the project", PRETRAINED_DIR)
    return PRETRAINED_DIR


def read_model_json(run_dir: str | Path) -> dict:
    """The ``model.json`` of a run directory (:func:`run_folder`), its structure checked: an object of this
    format and a known version, with ``method`` (version 1: optional), ``step`` (an integer >= 0), ``sha256`` of
    the weights (version 1: optional), ``model`` and ``stats``."""
    path = run_folder(run_dir) / MODEL_META
    meta = validate.mapping(read_json(path), "model.json", path)
    if meta.get("format") != FORMAT or meta.get("version") not in (1, 2, VERSION):
        raise InputError(f"not a {FORMAT} v{VERSION} model (format {meta.get('format')}, "
                         f"version {meta.get('version')})", path)
    validate.has_keys(meta, ("step", "model", "stats") if meta["version"] == 1 else
                      ("method", "step", "sha256", "model", "stats"), "model.json", path)
    validate.integer(meta["step"], "step", path, at_least=0)
    validate.mapping(meta["model"], "model", path)
    validate.text(meta.get("method", "va"), "method", path)
    return meta


def training_store(meta: dict, run_dir: str | Path) -> Path | None:
    """The dataset store a run was trained on (model.json ``data.path``, resolved against the run directory:
    ``files.resolve_recorded``); None for a run trained on the synthetic family or recording none."""
    data = meta.get("data")
    if not isinstance(data, dict) or data.get("source") != "dataset" or not isinstance(data.get("path"), str):
        return None
    return resolve_recorded(data["path"], run_dir)


def load_run(run_dir: str | Path, map_location: str | torch.device = "cpu") -> Run:
    """The model of a run directory (:func:`run_folder`; or of a directory holding model.json +
    model.safetensors)."""
    run_dir = run_folder(run_dir)
    if not run_dir.is_dir():
        raise InputError("no such run directory (train one with `vertiadaptor train`)", run_dir)
    meta = read_model_json(run_dir)
    state = read_tensors(run_dir / MODEL_WEIGHTS, meta["step"])
    if meta["version"] != 1 or "sha256" in meta:  # version 1 files may predate the recorded hash
        check_weights(meta.get("sha256"), state, run_dir / MODEL_WEIGHTS)
    if meta["version"] == 1:
        meta, state = _upgrade_v1(run_dir, meta, state)
    return run_from(meta, state, run_dir, map_location)


def run_from(meta: dict, state: dict[str, torch.Tensor], run_dir: Path,
             map_location: str | torch.device = "cpu") -> Run:
    """The run described by a model.json ``meta`` (version 2 or 3) and its tensors ``state``
    (``run_dir`` names the files in errors): every value type-, finiteness- and range-checked."""
    path = run_dir / MODEL_META
    validate.has_keys(meta, ("method", "model", "stats"), "model.json", path)
    with validate.naming(path):
        method = get_method(meta["method"])
    saved = nested_adaptation(validate.mapping(meta["model"], "model", path), path)
    # a run saved before the shared conditioning settings held motion_input took it from its method's name
    config = validate.config(method.config, {**method.setting, **saved}, "model", path)
    if method_of(config) != meta["method"]:
        raise InputError(f"model.json names method {meta['method']!r} but its config is that of "
                         f"{method_of(config)!r}", path)
    model = method.build(config, NormalizerStats.from_json(meta["stats"], path), path)
    try:  # a packed run's bfloat16 weights are read back as float32
        model.load_state_dict({k: v.float() if v.dtype == torch.bfloat16 else v for k, v in state.items()})
    except RuntimeError as e:
        raise InputError(f"weights do not match the config ({e})", run_dir / MODEL_WEIGHTS) from e
    # a run saved before example_source existed drew its example windows from any drive
    training = None if meta.get("training") is None else validate.config(
        TrainConfig, {"example_source": "any", **meta["training"]}, "training", path)
    return Run(model.to(map_location), meta["method"], int(meta["step"]), training, meta)


def load_model(run_dir: str | Path, map_location: str | torch.device = "cpu") -> torch.nn.Module:
    """The model of a run directory: any registered method."""
    return load_run(run_dir, map_location).model
