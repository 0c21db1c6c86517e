"""Fixtures of the reliability suite: the worlds and the collection config of the recorded dataset."""

from __future__ import annotations

from pathlib import Path

import pytest

from vertiadaptor.collect.collector import CollectConfig
from vertiadaptor.worlds import World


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
