"""CLI commands of the worlds stage: generate, import-verti-bench, show, info."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Iterable

import tyro

from ..cli import Command, OutputOptions
from ..errors import InputError
from .generate import generate_world
from .plot import plot_world
from .verti_bench import find_worlds, import_world
from .world import KINDS, LEVELS, World, resolve_world


def _csv(text: str, name: str) -> list[str]:
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise InputError(f"--{name} is empty")
    return items


def _save_all(worlds: Iterable[World], out: Path) -> dict:
    """Save each world (as it is made) into ``out``; the command's result."""
    saved = [{"path": str(w.save(out / w.name)), **w.summary()} for w in worlds]
    return {"out": str(out), "worlds": saved, "count": len(saved)}


@dataclass
class GenerateConfig(OutputOptions):
    """Generate procedural worlds: COUNT worlds per level."""

    out: Path
    """output directory for *.world.npz files"""
    count: int = 1
    """worlds per level"""
    levels: str = "low,medium,high"
    """comma-separated levels among low, medium, high"""
    kind: str = "rigid"
    """surface kind: rigid, deformable or mixed"""
    seed: int = 0
    """base seed; world k of a level uses seed + k"""
    size_m: float = 129.0
    """edge length of the square world in metres"""
    cell_m: float = 0.1
    """height-map cell size in metres"""


def run_generate(cfg: GenerateConfig) -> dict:
    levels = _csv(cfg.levels, "levels")
    for level in levels:
        if level not in LEVELS:
            raise InputError(f"--levels: unknown level {level!r}; choose from {', '.join(LEVELS)}")
    if cfg.kind not in KINDS:
        raise InputError(f"--kind: unknown kind {cfg.kind!r}; choose from {', '.join(KINDS)}")
    if cfg.count < 1:
        raise InputError(f"--count must be >= 1 (got {cfg.count})")
    worlds = (generate_world(level, cfg.kind, cfg.seed + k, cfg.size_m, cfg.cell_m)
              for level in levels for k in range(cfg.count))
    return _save_all(worlds, cfg.out)


@dataclass
class ImportConfig(OutputOptions):
    """Import worlds from a Verti-Bench folder (Worlds/, Configs/Final/)."""

    src: Annotated[Path, tyro.conf.Positional]
    """Verti-Bench folder, e.g. verti-bench/envs/data/BenchMaps/sampled_maps"""
    out: Path
    """output directory for *.world.npz files"""
    ids: str = "all"
    """comma-separated world ids (e.g. 1,2,5) or 'all'"""
    terrain_scale: float = 1.0
    """uniform scale of terrain extent, heights and start/goal positions"""
    rock_scale: float = 0.1
    """scale of Verti-Bench's full-size rocks (0 drops rocks)"""


def run_import(cfg: ImportConfig) -> dict:
    available = find_worlds(cfg.src)
    if cfg.ids == "all":
        ids = list(available)
    else:
        try:
            ids = [int(t) for t in _csv(cfg.ids, "ids")]
        except ValueError:
            raise InputError(f"--ids must be comma-separated integers or 'all', got {cfg.ids!r}") from None
    return _save_all((import_world(cfg.src, i, cfg.terrain_scale, cfg.rock_scale) for i in ids), cfg.out)


@dataclass
class ShowConfig(OutputOptions):
    """Draw a world: height map, class map with legend, start/goal markers."""

    world: Annotated[Path, tyro.conf.Positional]
    """a *.world.npz file"""
    out: Path
    """PNG to write"""


def run_show(cfg: ShowConfig) -> dict:
    world = World.load(resolve_world(cfg.world))
    return {"figure": str(plot_world(world, cfg.out)), **world.summary()}


@dataclass
class InfoConfig(OutputOptions):
    """Print a world's level, kind, size, classes and slope statistics."""

    world: Annotated[Path, tyro.conf.Positional]
    """a *.world.npz file"""


def run_info(cfg: InfoConfig) -> dict:
    return World.load(resolve_world(cfg.world)).summary()


COMMANDS = {
    "generate": Command(GenerateConfig, run_generate, "generate procedural worlds"),
    "import-verti-bench": Command(ImportConfig, run_import, "import worlds from a Verti-Bench folder"),
    "show": Command(ShowConfig, run_show, "draw a world to PNG"),
    "info": Command(InfoConfig, run_info, "summarise a world"),
}
