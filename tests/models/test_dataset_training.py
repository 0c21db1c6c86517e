"""VA training end to end on a recorded dataset (collect -> split -> train)."""

import json

import pytest

from vertiadaptor import cli
from vertiadaptor.collect.collector import CollectConfig, collect
from vertiadaptor.collect.executors import LocalExecutor
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.errors import InputError
from vertiadaptor.models import open_sampler
from vertiadaptor.worlds import World, generate_world


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("vads")
    worlds = []
    for k, level in enumerate(("low", "medium", "high", "low", "medium", "high")):
        w = generate_world(level, "mixed", k, size_m=20.0)
        worlds.append((w.save(root / "worlds" / w.name), w))
    store = DatasetStore(root / "data.zarr", create=True)
    list(collect(store, worlds, CollectConfig(2, 4.0, seed=0, start_margin_m=4.0), LocalExecutor(1)))
    return store


def test_open_sampler_needs_split_and_embeddings(dataset):
    with pytest.raises(InputError, match="embed encode"):
        open_sampler(str(dataset.path))
    with pytest.raises(InputError, match="dataset split"):
        open_sampler(str(dataset.path), embeddings="none")


def test_train_va_on_dataset(dataset, tmp_path, capsys):
    assert cli.main(["dataset", "split", str(dataset.path), "--test-fraction", "0.17", "--val-fraction", "0.17",
                     "--json"]) == 0
    capsys.readouterr()
    splits = open_sampler(str(dataset.path), embeddings="none")
    assert splits.train.num_worlds == 4 and splits.validation.num_worlds == 1
    rc = cli.main(["train", "--data", str(dataset.path), "--embeddings", "none", "--out", str(tmp_path / "run"),
                   "--preset", "tiny", "--steps", "2", "--no-progress", "--json"])
    assert rc == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["steps"] == 2 and result["data"]["source"] == "dataset"
