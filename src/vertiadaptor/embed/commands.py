"""CLI: ``vertiadaptor embed train|encode|show|probe``."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np
import torch
import tyro

from .. import validate
from ..commandline import Command, LongOptions, OutputOptions
from ..dataset.store import DatasetStore
from ..devices import Precision, select_device
from ..errors import ConfigError, InputError
from ..files import FIGURE_SUFFIXES, check_output_path
from ..progress import Progress
from .probe import ProbeConfig
from .training import SWAETrainConfig, train_swae


@dataclass
class SWAETrainCommand(LongOptions):
    """Train one SWAE (elevation or semantic) on patches cut at random logged poses of the
    train-split worlds; validation on the 'val' split (or one held-out world). Re-running
    with the same --out and options resumes (raise --steps to train further)."""

    data: Path
    """dataset store (``vertiadaptor collect --out``)"""
    out: Path
    """run directory: model.safetensors + model.json (+ trainer state, metrics.jsonl, result.json, tensorboard/)"""
    train: Annotated[SWAETrainConfig, tyro.conf.arg(name="")] = field(default_factory=SWAETrainConfig)


def run_swae_train(cmd: SWAETrainCommand) -> dict:
    return train_swae(DatasetStore(cmd.data), cmd.train, cmd.out, resume=cmd.resume, progress=cmd.progress)


@dataclass
class EncodeCommand(LongOptions):
    """Encode every logged pose (all T+1 poses of each episode) with both SWAEs and cache the
    (T+1, 128) codes in the dataset under a key hashed from both checkpoints. Resumable:
    episodes already cached under the key are skipped (--no-resume encodes them again)."""

    data: Path
    """dataset store whose logged poses are encoded"""
    elevation: Path
    """elevation SWAE checkpoint directory"""
    semantic: Path
    """semantic SWAE checkpoint directory"""
    batch: int = 256
    """patches per forward pass (bounds memory)"""
    precision: Precision = "fp32"
    """bf16: the networks under bfloat16 autocast (faster on AMX CPUs; codes of their own cache key); auto: bf16
    where the device multiplies bf16 in hardware, else fp32"""
    device: str = "cpu"
    """compute device: cpu, auto (CUDA when present), cuda, cuda:1, ..."""

    def __post_init__(self):
        if self.batch < 1:
            raise ConfigError(f"--batch must be >= 1, got {self.batch}")


def run_encode(cmd: EncodeCommand) -> dict:
    import time

    from .encoding import TerrainEncoder, encode_dataset

    store = DatasetStore(cmd.data)
    encoder = TerrainEncoder(cmd.elevation, cmd.semantic, select_device(cmd.device), cmd.precision, cmd.batch)
    t0 = time.perf_counter()
    states = encode_dataset(store, encoder, cmd.resume)
    state = next(states)
    with Progress(f"embed encode {encoder.key}", "ep", cmd.progress).start(state["total"], state["skipped"]) as bar:
        for state in states:
            bar.advance(1, poses_per_s=round(state["poses"] / max(time.perf_counter() - t0, 1e-9)))
    wall = time.perf_counter() - t0
    return {"key": encoder.key, "episodes": state["total"], "written": state["written"],
            "skipped": state["skipped"], "poses": state["poses"], "wall_s": wall,
            "poses_per_s": state["poses"] / wall if wall > 0 else 0.0,
            "precision": encoder.precision, "dataset": str(store.path)}


@dataclass
class ShowCommand(OutputOptions):
    """Figures: patches at random logged poses beside their reconstructions (both
    modalities) at --out, and a 2-D PCA of the codes coloured by world level, slope and the
    class under the vehicle at OUT_codes.png."""

    data: Path
    """dataset store the poses are drawn from"""
    elevation: Path
    """elevation SWAE checkpoint directory"""
    semantic: Path
    """semantic SWAE checkpoint directory"""
    out: Path = Path("embeddings.png")
    """reconstruction figure (PNG); the PCA goes beside it as OUT_codes.png"""
    examples: int = 6
    """patches shown beside their reconstructions"""
    samples: int = 600
    """logged poses in the PCA"""
    seed: int = 0
    """seed of the pose sample"""
    device: str = "cpu"
    """compute device: cpu, auto (CUDA when present), cuda, cuda:1, ..."""

    def __post_init__(self):
        if self.examples < 1 or self.samples < 1:
            raise ConfigError(f"--examples and --samples must be >= 1, got {self.examples}, {self.samples}")
        validate.seed(self.seed, "--seed")
        check_output_path(self.out, FIGURE_SUFFIXES, "--out")


def run_show(cmd: ShowCommand) -> dict:
    from .encoding import TerrainEncoder
    from .plots import plot_code_pca, plot_reconstructions

    store = DatasetStore(cmd.data)
    encoder = TerrainEncoder(cmd.elevation, cmd.semantic, select_device(cmd.device))
    rng = np.random.default_rng(cmd.seed)
    attrs = store.episode_attrs()
    if not attrs:
        raise InputError("dataset has no episodes", store.path)
    per_world: dict[str, list[np.ndarray]] = {}
    for eid, a in attrs.items():
        p = store.episode(eid).pose
        per_world.setdefault(a["world"], []).append(p[np.isfinite(p).all(-1)])
    worlds = sorted(per_world)
    pools = {w: np.concatenate(v) for w, v in per_world.items()}
    counts = np.array([len(pools[w]) for w in worlds], dtype=float)
    which = rng.choice(len(worlds), cmd.samples, p=counts / counts.sum())
    codes, classes, levels, slopes, ex_e, ex_s = [], [], [], [], [], []
    for k in np.unique(which):
        w = worlds[k]
        world = store.world(w)
        poses = pools[w][rng.integers(0, len(pools[w]), int((which == k).sum()))]
        elev, rgb = encoder.patches(world, torch.from_numpy(poses))
        codes.append(encoder.encode_patches(elev, rgb).cpu().numpy())
        ce, cs = encoder.cutters(world)
        lab = (cs or ce).classes(poses)
        c = lab.shape[-1] // 2
        classes.append(lab[:, c, c].cpu().numpy())
        levels += [world.level] * len(poses)
        gy, gx = np.gradient(elev.cpu().numpy().astype(np.float64), encoder.elevation.config.patch.cell_m, axis=(1, 2))
        slopes.append(np.degrees(np.arctan(np.hypot(gx, gy))).mean((1, 2)))
        ex_e.append(elev[: cmd.examples].cpu())
        ex_s.append(rgb[: cmd.examples].cpu())
        encoder._cutters.clear()
    codes_a = np.concatenate(codes)
    pick = np.linspace(0, sum(len(e) for e in ex_e) - 1, min(cmd.examples, sum(len(e) for e in ex_e))).astype(int)
    e_all, s_all = torch.cat(ex_e)[pick], torch.cat(ex_s)[pick]
    rec = plot_reconstructions(encoder, e_all, s_all, cmd.out,
                               f"SWAE reconstructions on {store.path.name} (elevation step {encoder.elevation.step}, "
                               f"semantic step {encoder.semantic.step}; heading to the right)")
    pca_path = cmd.out.with_name(cmd.out.stem + "_codes" + cmd.out.suffix)
    pca = plot_code_pca(codes_a, np.concatenate(classes), levels, np.concatenate(slopes), pca_path,
                        f"PCA of terrain codes at {len(codes_a)} logged poses of {store.path.name}")
    return {"reconstructions": str(rec), "codes": str(pca), "samples": len(codes_a), "key": encoder.key}


@dataclass
class ProbeCommand(OutputOptions):
    """Embedding quality check: linear probes from the semantic code to the class under the vehicle
    (and to the hardness of mud, sand and snow) and from the elevation code to the class, fitted on
    poses of the train-split worlds and scored on unseen worlds (test, else val split), plus the
    SWAEs' reconstruction error per class (docs/embeddings.md, "Quality check")."""

    data: Path
    """dataset store the poses are drawn from (its split layout chooses train and unseen worlds)"""
    elevation: Path
    """elevation SWAE checkpoint directory"""
    semantic: Path
    """semantic SWAE checkpoint directory"""
    probe: Annotated[ProbeConfig, tyro.conf.arg(name="")] = field(default_factory=ProbeConfig)
    out: Path | None = None
    """write the full result (probe tables, confusion matrices, per-class errors) to this JSON file"""
    batch: int = 256
    """patches per forward pass (bounds memory)"""
    device: str = "cpu"
    """compute device: cpu, auto (CUDA when present), cuda, cuda:1, ..."""

    def __post_init__(self):
        if self.batch < 1:
            raise ConfigError(f"--batch must be >= 1, got {self.batch}")


def run_probe(cmd: ProbeCommand) -> dict:
    from ..files import write_json
    from .encoding import TerrainEncoder
    from .probe import probe_embeddings

    store = DatasetStore(cmd.data)
    encoder = TerrainEncoder(cmd.elevation, cmd.semantic, select_device(cmd.device), batch_size=cmd.batch)
    result = probe_embeddings(store, encoder, cmd.probe)
    if cmd.out is not None:
        write_json(cmd.out, result)
        result = {**result, "out": str(cmd.out)}
    return result


COMMANDS = {
    "train": Command(SWAETrainCommand, run_swae_train, "train an elevation or semantic SWAE on a dataset"),
    "encode": Command(EncodeCommand, run_encode, "cache 64 + 64 terrain codes for every logged pose"),
    "show": Command(ShowCommand, run_show, "figures: reconstructions and a PCA of the codes"),
    "probe": Command(ProbeCommand, run_probe, "quality check: linear probes of the codes, reconstruction error "
                                              "per class"),
}
