"""World names are unique in a store, splits are by world hash and shown by name, and a split whose test
worlds hold a surface class no training world has is refused."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vertiadaptor.cli import main
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.errors import InputError
from vertiadaptor.worlds import World
from vertiadaptor.worlds.classes import CLASS_NAMES


def _world(name: str, classes: list[int], height: float = 0.0) -> World:
    """A flat rigid 8 m world of one 2 x 2 patch grid holding ``classes`` (rigid ids)."""
    grid = np.array(classes * (4 // len(classes)), np.uint8).reshape(2, 2)
    return World(heights=np.full((81, 81), height, np.float32), patch_class=grid,
                 patch_friction=np.full((2, 2), 0.6, np.float32), patch_hardness=np.full((2, 2), -1, np.int8),
                 level="low", seed=0, name=name, kind="rigid", patch_m=4.0)


@pytest.fixture
def worlds_store(tmp_path) -> DatasetStore:
    """Four worlds: a and b hold clay/concrete, c dirt/grass, d clay/rock."""
    store = DatasetStore(tmp_path / "worlds.zarr", create=True)
    for name, classes in (("a", [0, 1]), ("b", [1, 0]), ("c", [2, 3]), ("d", [0, 5])):
        store.add_world(_world(name, classes))
    return store


def _split(capsys, store, *flags) -> tuple[int, dict | str]:
    capsys.readouterr()
    rc = main(["dataset", "split", str(store.path), *flags, "--json"])
    captured = capsys.readouterr()
    return rc, json.loads(captured.out.strip().splitlines()[-1]) if rc == 0 else captured.err.strip()


def test_a_second_world_of_the_same_name_is_refused(worlds_store):
    again = _world("a", [0, 1])
    assert worlds_store.add_world(again) == again.content_hash()  # the same world: a no-op
    regenerated = _world("a", [0, 1], height=0.5)
    with pytest.raises(InputError, match="already holds a different world named 'a'"):
        worlds_store.add_world(regenerated)
    assert len(worlds_store.world_hashes()) == 4


def test_split_is_by_hash_and_shown_by_name(worlds_store, capsys):
    rc, result = _split(capsys, worlds_store, "--test-worlds", "b", "--val-worlds", "c")
    assert rc == 0, result
    assert result["worlds"] == {"train": sorted(["a", "d"], key=lambda n: _world_hash(worlds_store, n)),
                                "val": ["c"], "test": ["b"]}
    assert worlds_store.splits()["test"] == [_world_hash(worlds_store, "b")]


def _world_hash(store: DatasetStore, name: str) -> str:
    return next(k for k in store.world_hashes() if store.world_meta(k)["name"] == name)


def test_split_reports_train_classes_and_refuses_test_classes_not_in_train(worlds_store, capsys):
    rc, result = _split(capsys, worlds_store, "--test-worlds", "a", "--val-worlds", "c")
    assert rc == 0 and result["train_classes"] == [CLASS_NAMES[i] for i in (0, 1, 5)]
    assert result["test_classes_not_in_train"] == {}
    assert result["val_classes_not_in_train"] == {"dirt": "c", "grass": "c"}
    before = worlds_store.splits()
    rc, err = _split(capsys, worlds_store, "--test-worlds", "c,d", "--val-worlds", "")
    assert rc == 2 and len(err.splitlines()) == 1
    assert err.startswith(f"error: {worlds_store.path}: the test worlds hold surface classes no training world "
                          "has: dirt (c), grass (c), rock (d)")
    assert worlds_store.splits() == before  # nothing stored
    rc, result = _split(capsys, worlds_store, "--test-worlds", "c,d", "--allow-missing-classes")
    assert rc == 0 and result["test_classes_not_in_train"] == {"dirt": "c", "grass": "c", "rock": "d"}
    assert sorted(result["worlds"]["test"]) == ["c", "d"]


def test_collecting_a_regenerated_world_of_the_same_name_is_refused(tmp_path, capsys):
    """A world regenerated under its old name, collected again into the same store."""
    worlds, store = tmp_path / "worlds", tmp_path / "data.zarr"
    _world("w", [0, 1]).save(worlds / "w")
    argv = ["collect", "--worlds", str(worlds), "--out", str(store), "--episodes-per-world", "1", "--seconds", "1",
            "--start-margin-m", "1", "--no-progress", "--json"]
    assert main(argv) == 0
    _world("w", [0, 1], height=0.5).save(worlds / "w")
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {store}: the store already holds a different world named 'w'")
    assert len(DatasetStore(store).world_hashes()) == 1
