"""A dataset store's copy of a world: hidden multipliers kept, checked, and covered by verify."""

import json

import numpy as np
import pytest

from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.errors import InputError
from vertiadaptor.worlds import World
from vertiadaptor.worlds.hidden import HiddenTerrain

HIDDEN = HiddenTerrain(friction=0.7, sinkage=1.8, drag=0.55, rolling=1.3)


def _world(hidden: HiddenTerrain) -> World:
    return World(heights=np.linspace(0, 1, 81 * 81, dtype=np.float32).reshape(81, 81),
                 patch_class=np.array([[0, 7], [8, 1]], np.uint8),
                 patch_friction=np.array([[0.6, 0.5], [0.4, 0.9]], np.float32),
                 patch_hardness=np.array([[-1, 2], [0, -1]], np.int8), level="low", seed=3, name="w",
                 kind="mixed", patch_m=4.0, hidden=hidden)


def _edit_attrs(store: DatasetStore, key: str, change) -> None:
    path = store.path / "worlds" / key / "zarr.json"
    meta = json.loads(path.read_text())
    change(meta["attributes"])
    path.write_text(json.dumps(meta))


@pytest.fixture
def store(tmp_path) -> DatasetStore:
    return DatasetStore(tmp_path / "d.zarr", create=True)


def test_hidden_multipliers_survive_the_store(store):
    world = _world(HIDDEN)
    key = store.add_world(world)
    assert key == world.content_hash() != _world(HiddenTerrain()).content_hash()
    assert store.world_meta(key)["hidden"] == {"friction": 0.7, "sinkage": 1.8, "drag": 0.55, "rolling": 1.3}
    back = DatasetStore(store.path).world(key)
    assert back.hidden == HIDDEN and back.content_hash() == key
    np.testing.assert_array_equal(back.patch_friction, world.patch_friction)
    assert DatasetStore(store.path).verify()["worlds"] == {}


def test_a_world_stored_before_hidden_multipliers_reads_as_ones(store):
    key = store.add_world(_world(HiddenTerrain()))
    _edit_attrs(store, key, lambda a: a.pop("hidden"))
    assert DatasetStore(store.path).world(key).hidden.is_default()
    assert DatasetStore(store.path).verify()["worlds"] == {}


def test_altered_hidden_multipliers_are_found(store):
    key = store.add_world(_world(HIDDEN))
    _edit_attrs(store, key, lambda a: a["hidden"].update(friction=1.4))
    with pytest.raises(InputError, match=f"world w \\({key}\\): its content hash is [0-9a-f]{{16}}, not its folder"):
        DatasetStore(store.path).world(key)
    assert "was altered" in DatasetStore(store.path).verify()["worlds"][key]


@pytest.mark.parametrize("bad, message", [({"friction": 0.0}, r"hidden.friction must be in \(0, 10.0\], got 0.0"),
                                          ({"grip": 1.0}, r"unknown multiplier\(s\) \['grip'\]")])
def test_invalid_hidden_multipliers_name_the_world_and_its_file(store, bad, message):
    key = store.add_world(_world(HIDDEN))
    _edit_attrs(store, key, lambda a: a.update(hidden=bad))
    with pytest.raises(InputError, match=message) as e:
        DatasetStore(store.path).world(key)
    assert e.value.path == store.path / "worlds" / key / "zarr.json" and f"({key})" in e.value.problem
    assert key in DatasetStore(store.path).verify()["worlds"]
