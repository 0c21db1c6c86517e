"""Fixtures of the reliability suite: the worlds and the collection config of the recorded dataset, a refused
command's one error line, a one-world Verti-Bench folder to damage, a flat world to import bags onto."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from vertiadaptor.cli import main
from vertiadaptor.collect.collector import CollectConfig
from vertiadaptor.worlds import World


@pytest.fixture
def refused(capsys):
    """``refused(argv, names)`` runs the CLI, asserts exit 2 and one ``error: NAMES...`` line on stderr, and
    returns the line."""
    def run(argv: list[str], names: str) -> str:
        capsys.readouterr()
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"error: {names}"), err
        return err[0]
    return run


@pytest.fixture
def verti_bench_world_11(verti_bench_dir, tmp_path) -> tuple[Path, Path, dict]:
    """(folder, config file, the config as parsed) of a Verti-Bench folder holding world 11 only, for a test to
    write a damaged config into."""
    src = tmp_path / "vb"
    (src / "Worlds").mkdir(parents=True)
    (src / "Configs" / "Final").mkdir(parents=True)
    shutil.copy(verti_bench_dir / "Worlds" / "11.bmp", src / "Worlds" / "11.bmp")
    config = src / "Configs" / "Final" / "config11_low.yaml"
    return src, config, yaml.safe_load((verti_bench_dir / "Configs" / "Final" / "config11_low.yaml").read_text())


@pytest.fixture
def recorded_config() -> CollectConfig:
    """The collection config of ``tests/conftest.py``'s recorded dataset."""
    return CollectConfig(2, 4.0, seed=0, start_margin_m=4.0)


@pytest.fixture
def recorded_worlds(_recorded_dataset_dir) -> list[tuple[Path, World]]:
    """(file, world) of the recorded dataset's six worlds, in collection order."""
    return [(f, World.load(f)) for f in sorted((_recorded_dataset_dir.parent / "worlds").glob("*.world.npz"))]


def _files(path: Path) -> dict[str, bytes]:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.fixture
def store_files():
    """``store_files(path, *folders)``: the files of a store (relative path -> bytes), only those under
    ``folders`` when given."""
    def files(path: Path, *folders: str) -> dict[str, bytes]:
        return {k: v for k, v in _files(path).items() if not folders or k.startswith(tuple(f + "/" for f in folders))}
    return files


@pytest.fixture(scope="session")
def flat_site(tmp_path_factory) -> Path:
    """A flat 20 m world file for the bags of ``bag_files.drive_bag`` to be imported onto."""
    world = World(heights=np.zeros((41, 41), np.float32), patch_class=np.full((3, 3), 1, np.uint8),
                  patch_friction=np.full((3, 3), 0.85, np.float32), patch_hardness=np.full((3, 3), -1, np.int8),
                  level="low", seed=0, name="site", kind="rigid", cell_m=0.5)
    return world.save(tmp_path_factory.mktemp("site") / "site")
