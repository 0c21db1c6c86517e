"""CLI: ``vertiadaptor dataset info|split``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

from ..cli import Command, OutputOptions
from ..errors import InputError
from .patches import plot_patches
from .store import DatasetStore


@dataclass
class InfoCommand(OutputOptions):
    """Worlds, episodes, samples, hours, outcome counts, levels and classes of a dataset."""

    dataset: Annotated[Path, tyro.conf.Positional]


def run_info(cmd: InfoCommand) -> dict:
    return DatasetStore(cmd.dataset).info()


@dataclass
class SplitCommand(OutputOptions):
    """World-level train/val/test split. Worlds are named by name or content hash
    (comma-separated); without --test-worlds a seeded random fraction is held out."""

    dataset: Annotated[Path, tyro.conf.Positional]
    test_worlds: str = ""
    val_worlds: str = ""
    test_fraction: float = 0.2
    val_fraction: float = 0.1
    seed: int = 0


def _resolve(store: DatasetStore, names: str) -> list[str]:
    by_name = {store.world_meta(k)["name"]: k for k in store.world_hashes()}
    out = []
    for item in (t.strip() for t in names.split(",") if t.strip()):
        key = by_name.get(item, item if item in store.world_hashes() else None)
        if key is None:
            raise InputError(f"unknown world {item!r}; known: {', '.join(sorted(by_name))}", store.path)
        out.append(key)
    return out


def run_split(cmd: SplitCommand) -> dict:
    store = DatasetStore(cmd.dataset)
    keys = store.world_hashes()
    if not keys:
        raise InputError("dataset has no worlds", store.path)
    rng = np.random.default_rng(cmd.seed)
    test = _resolve(store, cmd.test_worlds)
    val = _resolve(store, cmd.val_worlds)
    rest = [k for k in rng.permutation(keys).tolist() if k not in test and k not in val]
    if not cmd.test_worlds:
        n = int(round(cmd.test_fraction * len(keys)))
        test, rest = rest[:n], rest[n:]
    if not cmd.val_worlds:
        n = int(round(cmd.val_fraction * len(keys)))
        val, rest = rest[:n], rest[n:]
    if not rest:
        raise InputError("split leaves no training worlds", store.path)
    splits = {"train": sorted(rest), "val": sorted(val), "test": sorted(test)}
    store.set_splits(splits)
    names = {k: store.world_meta(k)["name"] for k in keys}
    return {"train": len(splits["train"]), "val": len(splits["val"]), "test": len(splits["test"]),
            "worlds": {s: [names[k] for k in v] for s, v in splits.items()}}


@dataclass
class ShowCommand(OutputOptions):
    """Draw a logged episode on its world with the elevation and RGB patches at a few poses."""

    dataset: Annotated[Path, tyro.conf.Positional]
    out: Path
    """PNG to write"""
    episode: str = ""
    """episode id (default: the first episode of the store)"""
    patches: int = 3
    """number of poses whose patches are shown"""


def run_show(cmd: ShowCommand) -> dict:
    store = DatasetStore(cmd.dataset)
    ids = store.episode_ids()
    if not ids:
        raise InputError("dataset has no episodes", store.path)
    episode = store.episode(cmd.episode or ids[0])
    world = store.world(episode.world)
    path = plot_patches(world, episode.pose, cmd.out, num_show=cmd.patches,
                        title=f"{episode.id} on {world.name} ({world.level}, {episode.outcome})")
    return {"figure": str(path), "episode": episode.id, "world": world.name, "steps": episode.num_transitions,
            "outcome": episode.outcome}


COMMANDS = {
    "info": Command(InfoCommand, run_info, "summarise a dataset store"),
    "split": Command(SplitCommand, run_split, "world-level train/val/test split"),
    "show": Command(ShowCommand, run_show, "draw an episode with its terrain patches"),
}
