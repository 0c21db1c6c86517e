"""Damaged stores: checksummed chunks, missing chunks and broken metadata are errors naming the episode
and the array; ``dataset verify`` finds them and ``--repair`` lets ``collect`` write them again."""

from __future__ import annotations

import json

import numpy as np
import pytest
import zarr

from vertiadaptor.cli import main
from vertiadaptor.collect.collector import collect
from vertiadaptor.dataset.store import EPISODE_ARRAYS, DatasetStore
from vertiadaptor.errors import InputError
from vertiadaptor.parallel import LocalExecutor


def _chunk(store: DatasetStore, episode_id: str, array: str):
    (chunk,) = (p for p in (store.path / "episodes" / episode_id / array / "c").rglob("*") if p.is_file())
    return chunk


def _flip_bit(path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x10
    path.write_bytes(bytes(data))


DAMAGES = {
    "a deleted chunk": (lambda p: p.unlink(), "1 of 1 chunks are missing"),
    "a flipped bit": (_flip_bit, "unreadable chunk .*checksum"),
    "a truncated chunk": (lambda p: p.write_bytes(p.read_bytes()[:5]), "unreadable chunk"),
}


@pytest.mark.parametrize("damage", list(DAMAGES))
def test_a_damaged_chunk_is_an_error_naming_episode_and_array(damage, recorded_dataset):
    change, problem = DAMAGES[damage]
    episode_id = recorded_dataset.episode_ids()[1]
    change(_chunk(recorded_dataset, episode_id, "pose"))
    with pytest.raises(InputError, match=f"episode {episode_id} array pose: {problem}") as e:
        recorded_dataset.episode(episode_id)
    assert e.value.path == recorded_dataset.path / "episodes" / episode_id / "pose"


def test_chunks_carry_a_crc32c(recorded_dataset):
    episode_id = recorded_dataset.episode_ids()[0]
    codecs = zarr.open_array(recorded_dataset.path / "episodes" / episode_id / "control").metadata.codecs
    assert [c.to_dict()["name"] for c in codecs][-1] == "crc32c"


def test_verify_reports_the_damage_and_repair_lets_collect_rewrite_it(recorded_dataset, recorded_worlds,
                                                                      recorded_config, store_files, capsys):
    path = recorded_dataset.path
    reference = store_files(path, "episodes", "worlds")
    ids = recorded_dataset.episode_ids()
    world = recorded_dataset.episode(ids[0]).world  # ids[0] and ids[1] are the two episodes of one world
    _chunk(recorded_dataset, ids[0], "control").unlink()
    (path / "episodes" / ids[1] / "speed_mps" / "zarr.json").write_text("{broken")
    next(p for p in (path / "worlds" / world / "heights" / "c").rglob("*") if p.is_file()).unlink()
    assert main(["dataset", "verify", str(path), "--json"]) == 2
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert not report["ok"] and report["damaged"] == 3
    assert set(report["damaged_episodes"]) == {ids[0], ids[1]}
    assert "array control: 1 of 1 chunks are missing" in report["damaged_episodes"][ids[0]]
    assert "speed_mps has no readable zarr.json" in report["damaged_episodes"][ids[1]]
    assert list(report["damaged_worlds"]) == [world] and "array heights" in report["damaged_worlds"][world]
    assert main(["dataset", "verify", str(path), "--repair", "--json"]) == 2
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["repaired"]
    assert DatasetStore(path).incomplete_episodes() == {} and world not in DatasetStore(path).world_hashes()
    list(collect(DatasetStore(path), recorded_worlds, recorded_config, LocalExecutor(1)))
    assert store_files(path, "episodes", "worlds") == reference
    assert main(["dataset", "verify", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["ok"]


def test_episodes_of_stores_written_before_checksums_still_read(recorded_dataset):
    """An episode as the store wrote it before the crc32c and the completeness mark (attributes first, no
    chunk for an all-fill-value array) is listed and reads back."""
    episode_id = recorded_dataset.episode_ids()[0]
    episode = recorded_dataset.episode(episode_id)
    episode.speed_cmd_mps[:] = 0.0  # all fill value: zarr writes no chunk
    recorded_dataset.remove_episode(episode_id)
    attrs = {k: v for k, v in episode.attrs.items() if k != "arrays"}
    g = zarr.open_group(recorded_dataset.path / "episodes" / episode_id, mode="w", attributes=attrs)
    for name in EPISODE_ARRAYS:
        g.create_array(name, data=getattr(episode, name), chunks=getattr(episode, name).shape)
    assert not list((recorded_dataset.path / "episodes" / episode_id / "speed_cmd_mps").rglob("c/*"))
    assert episode_id in DatasetStore(recorded_dataset.path).episode_ids()
    legacy = DatasetStore(recorded_dataset.path).episode(episode_id)
    for name in EPISODE_ARRAYS:
        np.testing.assert_array_equal(getattr(legacy, name), getattr(episode, name))


@pytest.mark.parametrize("metadata", ['{"zarr_format": 3, "node_type": "array"}', "5"])
def test_malformed_array_metadata_is_an_error_naming_the_folder(metadata, recorded_dataset):
    world = recorded_dataset.world_hashes()[0]
    folder = recorded_dataset.path / "worlds" / world
    (folder / "heights" / "zarr.json").write_text(metadata)
    with pytest.raises(InputError, match=f"world .* \\({world}\\)") as e:
        DatasetStore(recorded_dataset.path).world(world)
    assert e.value.path in (folder, folder / "heights")
