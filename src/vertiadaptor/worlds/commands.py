"""CLI commands of the worlds stage: generate, import-verti-bench, show, info."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Iterable

import tyro

from .. import validate
from ..commandline import Command, OutputOptions, comma_separated
from ..errors import ConfigError
from ..files import FIGURE_SUFFIXES, check_output_path
from .generate import generate_world, grid_cells
from .hidden import NO_HIDDEN, HiddenChoice
from .plot import plot_world
from .verti_bench import find_worlds, import_world
from .world import LEVELS, MAX_CELL_M, MIN_SIZE_M, Kind, Level, World, check_grid, resolve_world


def _save_all(worlds: Iterable[World], out: Path) -> dict:
    """Save each world (as it is made) into ``out``; the command's result."""
    saved = [{"path": str(w.save(out / w.name)), **w.summary()} for w in worlds]
    return {"out": str(out), "worlds": saved, "count": len(saved)}


@dataclass(kw_only=True)
class GenerateConfig:
    """Which procedural worlds to make: COUNT worlds per level, one surface kind."""

    count: int = 1
    """worlds per level"""
    levels: Annotated[tuple[Level, ...], comma_separated(Level)] = LEVELS
    """comma-separated levels among low, medium, high"""
    kind: Kind = "rigid"
    """surface kind: rigid, deformable or mixed"""
    seed: int = 0
    """base seed; world k of a level uses seed + k"""
    size_m: float = 129.0
    """edge length of the square world in metres"""
    cell_m: float = 0.1
    """height-map cell size in metres"""
    hidden: HiddenChoice = NO_HIDDEN
    """hidden terrain multipliers, one seeded draw a world (recorded in the world file, applied by the simulator,
    never a model input): none (all 1), default (drag=0.5-2,friction=0.6-1.4,rolling=0.5-2,sinkage=0.5-2) or
    RANGES such as friction=0.6-1.4,sinkage=0.5-2 (names not given keep their default range)"""

    def __post_init__(self):
        if not self.levels:
            raise ConfigError("--levels is empty")
        for level in self.levels:
            if level not in LEVELS:
                raise ConfigError(f"--levels: unknown level {level!r}; choose from {', '.join(LEVELS)}")
        if self.count < 1:
            raise ConfigError(f"--count must be >= 1 (got {self.count})")
        if not (math.isfinite(self.size_m) and self.size_m >= MIN_SIZE_M):
            raise ConfigError(f"--size-m must be a finite number >= {MIN_SIZE_M:g} (got {self.size_m})")
        if not (math.isfinite(self.cell_m) and 0 < self.cell_m <= min(self.size_m / 2, MAX_CELL_M)):
            raise ConfigError(f"--cell-m must be positive and at most half of --size-m and {MAX_CELL_M:g} m "
                              f"(got {self.cell_m})")
        validate.seed(self.seed, "--seed")
        check_grid(grid_cells(self.size_m, self.cell_m), f"--size-m {self.size_m:g} at --cell-m {self.cell_m:g}")


@dataclass
class GenerateCommand(OutputOptions):
    """Generate procedural worlds: COUNT worlds per level."""

    out: Path
    """output directory for *.world.npz files"""
    generate: Annotated[GenerateConfig, tyro.conf.arg(name="")] = field(default_factory=GenerateConfig)


def run_generate(cmd: GenerateCommand) -> dict:
    cfg = cmd.generate
    worlds = (generate_world(level, cfg.kind, cfg.seed + k, cfg.size_m, cfg.cell_m, hidden=cfg.hidden)
              for level in cfg.levels for k in range(cfg.count))
    return _save_all(worlds, cmd.out)


@dataclass(kw_only=True)
class WorldImportConfig:
    """Which Verti-Bench worlds to import and how to scale them."""

    ids: Annotated[tuple[int, ...], comma_separated(int),
                   tyro.conf.arg(help_behavior_hint="(default: every world)")] = ()
    """comma-separated world ids (e.g. 1,2,5)"""
    terrain_scale: float = 1.0
    """uniform scale of terrain extent, heights and start/goal positions"""
    rock_scale: float = 0.1
    """scale of Verti-Bench's full-size rocks (0 drops rocks)"""
    hidden: HiddenChoice = NO_HIDDEN
    """hidden terrain multipliers, one draw a world seeded by its id (recorded in the world file, applied by the
    simulator, never a model input): none (all 1), default (drag=0.5-2,friction=0.6-1.4,rolling=0.5-2,sinkage=0.5-2) or
    RANGES such as friction=0.6-1.4,sinkage=0.5-2 (names not given keep their default range)"""

    def world_ids(self, available: Iterable[int]) -> list[int]:
        """The ids to import: the listed ones, else all of ``available``."""
        return list(self.ids) if self.ids else list(available)


@dataclass
class ImportCommand(OutputOptions):
    """Import worlds from a Verti-Bench folder (Worlds/, Configs/Final/)."""

    src: Annotated[Path, tyro.conf.Positional]
    """Verti-Bench folder, e.g. verti-bench/envs/data/BenchMaps/sampled_maps"""
    out: Path
    """output directory for *.world.npz files"""
    import_: Annotated[WorldImportConfig, tyro.conf.arg(name="")] = field(default_factory=WorldImportConfig)


def run_import(cmd: ImportCommand) -> dict:
    cfg = cmd.import_
    ids = cfg.world_ids(find_worlds(cmd.src))
    return _save_all((import_world(cmd.src, i, cfg.terrain_scale, cfg.rock_scale, hidden=cfg.hidden) for i in ids),
                     cmd.out)


@dataclass
class ShowCommand(OutputOptions):
    """Draw a world: height map, class map with legend, start/goal markers."""

    world: Annotated[Path, tyro.conf.Positional]
    """a *.world.npz file"""
    out: Path
    """PNG to write"""

    def __post_init__(self):
        check_output_path(self.out, FIGURE_SUFFIXES, "--out")


def run_show(cmd: ShowCommand) -> dict:
    world = World.load(resolve_world(cmd.world))
    return {"figure": str(plot_world(world, cmd.out)), **world.summary()}


@dataclass
class InfoCommand(OutputOptions):
    """Print a world's level, kind, size, classes and slope statistics."""

    world: Annotated[Path, tyro.conf.Positional]
    """a *.world.npz file"""


def run_info(cmd: InfoCommand) -> dict:
    return World.load(resolve_world(cmd.world)).summary()


COMMANDS = {
    "generate": Command(GenerateCommand, run_generate, "generate procedural worlds"),
    "import-verti-bench": Command(ImportCommand, run_import, "import worlds from a Verti-Bench folder"),
    "show": Command(ShowCommand, run_show, "draw a world to PNG"),
    "info": Command(InfoCommand, run_info, "summarise a world"),
}
