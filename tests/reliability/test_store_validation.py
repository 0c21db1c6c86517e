"""One check of the data at the store boundary (``store.check_episode_arrays``): an episode with a non-finite or
absurd value is refused when written (from a bag, from the simulator) and reported when read, by ``verify`` and
by every reader alike, naming the store and the episode."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import zarr

from bag_files import drive_bag
from vertiadaptor.cli import main
from vertiadaptor.dataset.sampler import DatasetSampler
from vertiadaptor.dataset.store import DatasetStore, Episode
from vertiadaptor.errors import InputError

STAMPS_S = 1.0 + 0.05 * np.arange(40)
"""a 2 s drive, a pose and a command every 0.05 s (the bad values below at 0.2-0.35 s, where the 0.1 s grid
samples them)"""
BAD_BAGS = {
    "a NaN speed command": ({"commands": dict.fromkeys(range(4, 8), (0.1, float("nan")))}, "speed command nan"),
    "an infinite speed command": ({"commands": dict.fromkeys(range(4, 8), (0.1, float("inf")))}, "speed command inf"),
    "a 1e300 speed command": ({"commands": dict.fromkeys(range(4, 8), (0.1, 1e300))}, "speed command 1e+300"),
    "a NaN steering command": ({"commands": dict.fromkeys(range(4, 8), (float("nan"), 1.0))}, "steering command nan"),
    "a NaN twist speed": ({"speeds": dict.fromkeys(range(4, 8), float("nan"))}, "measured speed nan"),
}


@pytest.mark.parametrize("case", list(BAD_BAGS))
def test_a_bag_with_a_non_finite_or_absurd_value_is_refused_at_import(case, flat_site, tmp_path, refused):
    change, message = BAD_BAGS[case]
    bag = drive_bag(tmp_path / "bad", STAMPS_S, **change)
    line = refused(["dataset", "import-rosbag", str(bag), "--out", str(tmp_path / "d.zarr"), "--odom-topic", "/odom",
                    "--cmd-topic", "/cmd", "--world", str(flat_site)], f"{bag}: episode bad-0000: ")
    assert message in line and "must be finite" in line
    assert not (tmp_path / "d.zarr").exists()


def test_the_sound_bag_imports(flat_site, tmp_path, capsys):
    bag = drive_bag(tmp_path / "ok", STAMPS_S)
    assert main(["dataset", "import-rosbag", str(bag), "--out", str(tmp_path / "d.zarr"), "--odom-topic", "/odom",
                 "--cmd-topic", "/cmd", "--world", str(flat_site), "--json"]) == 0
    store = DatasetStore(tmp_path / "d.zarr")
    assert store.verify() == {"worlds": {}, "episodes": {}, "embeddings": {}}
    assert store.episode("ok-0000").num_transitions >= 18


def _episode(recorded_dataset: DatasetStore, **arrays) -> Episode:
    """The recorded dataset's first episode as a new one (id ``new-0000``) with ``arrays`` replaced."""
    return dataclasses.replace(recorded_dataset.episode(recorded_dataset.episode_ids()[0]), id="new-0000", **arrays)


BAD_ARRAYS = {
    "a NaN position": (lambda e: {"pose": np.where(np.arange(6) == 0, np.nan, e.pose)}, "pose[0] has position nan"),
    "a position 1e9 m out": (lambda e: {"pose": e.pose + [1e9, 0, 0, 0, 0, 0]}, "position 1e+09"),
    "a yaw of 100 rad": (lambda e: {"pose": e.pose + [0, 0, 0, 0, 0, 100]}, "roll / pitch / yaw"),
    "a steer of 3": (lambda e: {"control": e.control * [3e3, 1]}, "steering command"),
    "an infinite speed": (lambda e: {"speed_mps": e.speed_mps * np.float32(np.inf)}, "measured speed"),
    "times going back": (lambda e: {"time_s": e.time_s[::-1].copy()}, "time_s must be finite and increasing"),
    "a pose too few": (lambda e: {"pose": e.pose[:-1]}, "pose has shape"),
    "text controls": (lambda e: {"control": e.control.astype(str)}, "control must be a numeric array"),
}


@pytest.mark.parametrize("case", list(BAD_ARRAYS))
def test_writing_an_implausible_episode_is_refused_naming_the_store_and_the_episode(case, recorded_dataset,
                                                                                     store_files):
    change, message = BAD_ARRAYS[case]
    good = _episode(recorded_dataset)
    before = store_files(recorded_dataset.path, "episodes")
    with pytest.raises(InputError, match="episode new-0000: ") as e:
        recorded_dataset.write_episode(_episode(recorded_dataset, **change(good)))
    assert message in e.value.problem and e.value.path == recorded_dataset.path
    assert store_files(recorded_dataset.path, "episodes") == before


def test_an_episode_altered_on_disk_is_refused_alike_by_verify_and_every_reader(recorded_dataset, capsys):
    """A speed command rewritten as inf through zarr (its checksum valid): verify flags the episode, and reading it,
    for info, for training samples or directly, is the same error naming the episode and the store."""
    store = recorded_dataset
    victim = store.episode_ids()[1]
    zarr.open_array(store.path / "episodes" / victim / "control", mode="a")[3, 1] = np.inf
    problem = f"episode {victim}: control[3] has speed command inf; it must be finite with magnitude at most 50 m/s"
    assert store.verify()["episodes"] == {victim: problem}
    for read in (lambda: store.episode(victim), store.info, lambda: DatasetSampler(store, "train")):
        with pytest.raises(InputError) as e:
            read()
        assert e.value.problem == problem and str(store.path) in str(e.value.path)
    assert main(["dataset", "verify", str(store.path), "--json"]) == 2
    out = capsys.readouterr()
    assert json.loads(out.out.strip().splitlines()[-1])["damaged_episodes"] == {victim: problem}
    assert main(["dataset", "verify", str(store.path), "--repair", "--json"]) == 2
    capsys.readouterr()
    assert victim not in store.episode_ids() and main(["dataset", "verify", str(store.path)]) == 0


def test_an_episode_naming_a_world_outside_the_store_is_refused_by_train_info_and_verify(recorded_dataset, tmp_path,
                                                                                        refused, capsys):
    path = recorded_dataset.path
    victim = recorded_dataset.episode_ids()[0]
    meta_file = path / "episodes" / victim / "zarr.json"
    meta = json.loads(meta_file.read_text())
    meta["attributes"]["world"] = "../../x"
    meta_file.write_text(json.dumps(meta))
    problem = f"episode {victim}: its world ../../x is not in the store"
    assert main(["dataset", "split", str(path), "--allow-missing-classes"]) == 0  # a split reads worlds only
    capsys.readouterr()
    for argv in (["train", "--method", "va", "--data", str(path), "--out", str(tmp_path / "run"), "--preset", "tiny",
                  "--steps", "1", "--embeddings", "none", "--no-progress"],
                 ["dataset", "info", str(path)]):
        assert problem in refused(argv, f"{meta_file}: ")
    assert not (tmp_path / "run" / "model.json").exists()
    assert main(["dataset", "verify", str(path), "--json"]) == 2
    assert problem in json.loads(capsys.readouterr().out.strip().splitlines()[-1])["damaged_episodes"][victim]
