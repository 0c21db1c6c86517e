"""VA training end to end on a recorded dataset (collect -> split -> train)."""

import json

import pytest

from vertiadaptor import cli
from vertiadaptor.errors import InputError
from vertiadaptor.dataset import open_sampler


def test_open_sampler_needs_split_and_embeddings(recorded_dataset):
    with pytest.raises(InputError, match="embed encode"):
        open_sampler(recorded_dataset.path)
    with pytest.raises(InputError, match="dataset split"):
        open_sampler(recorded_dataset.path, embeddings="none")


def test_train_va_on_dataset(recorded_dataset, tmp_path, capsys):
    assert cli.main(["dataset", "split", str(recorded_dataset.path), "--test-fraction", "0.17", "--val-fraction", "0.17",
                     "--json"]) == 0
    capsys.readouterr()
    splits = open_sampler(recorded_dataset.path, embeddings="none")
    assert splits.train.num_worlds == 4 and splits.validation.num_worlds == 1
    rc = cli.main(["train", "--data", str(recorded_dataset.path), "--embeddings", "none", "--out", str(tmp_path / "run"),
                   "--preset", "tiny", "--steps", "2", "--num-trajectories", "5", "--num-examples", "2",
                   "--no-progress", "--json"])  # the fixture's 4 s episodes hold 5-6 disjoint windows of 12 steps
    assert rc == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["steps"] == 2 and result["data"]["source"] == "dataset"

