"""Portable runs: a run, its store and its SWAEs recorded with relative paths, moved together to another folder,
adapt, evaluate and roll out from yet another working directory (paths resolved against the file recording
them, docs/cli.md)."""

from __future__ import annotations

import json
import runpy
import shutil
import sys
from pathlib import Path

import pytest

import tiny_adapt_runs
from vertiadaptor import cli
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.files import recorded_path, resolve_recorded
from vertiadaptor.models import api

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "adapt_and_rollout.py"
PROTOCOL = ["--examples", "12", "--horizon", "4", "--max-horizon", "8", "--query-stride", "3"]

pytestmark = pytest.mark.usefixtures("one_thread")


def test_recorded_paths_are_relative_to_the_recording_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "data.zarr").mkdir()
    assert recorded_path("data.zarr", "runs/va") == "../../data.zarr"
    assert recorded_path(tmp_path / "data.zarr", "runs/va") == str(tmp_path / "data.zarr")
    assert resolve_recorded("../../data.zarr", "runs/va") == Path("data.zarr")
    assert resolve_recorded(str(tmp_path / "x"), "runs/va") == tmp_path / "x"
    assert resolve_recorded("data.zarr", "runs/va") == Path("data.zarr")  # an old, working-directory-relative record
    assert resolve_recorded("gone.zarr", "runs/va") == Path("runs/va/gone.zarr")  # neither: the file's own


@pytest.fixture(scope="module")
def moved(tiny_runs, tmp_path_factory) -> Path:
    """A project made with relative paths (store, SWAEs, codes, a 2-step VA run), then moved elsewhere; the
    original folder is gone, so nothing resolves against it."""
    root = tmp_path_factory.mktemp("portable")
    project = root / "project"
    project.mkdir()
    shutil.copytree(tiny_runs / "data.zarr", project / "data.zarr", ignore=shutil.ignore_patterns("embeddings"))
    for modality in ("elevation", "semantic"):
        shutil.copytree(tiny_runs / modality, project / modality)
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(project)
        tiny_adapt_runs.encode(Path("data.zarr"), Path("."))
        assert cli.main(["train", "--method", "va", "--data", "data.zarr", "--out", "runs/va", "--preset", "tiny",
                         "--steps", "2", "--num-trajectories", "5", "--num-examples", "2", "--no-progress",
                         "--json"]) == 0
    shutil.move(project, root / "elsewhere")
    (root / "cwd").mkdir()
    return root


def test_a_moved_run_records_paths_relative_to_its_files(moved):
    meta = json.loads((moved / "elsewhere" / "runs" / "va" / "model.json").read_text())
    assert meta["data"]["path"] == "../../data.zarr"
    store = DatasetStore(moved / "elsewhere" / "data.zarr")
    assert store.embedding_checkpoints(store.embedding_keys()[0]) == (moved / "elsewhere" / "elevation",
                                                                       moved / "elsewhere" / "semantic")


def test_a_moved_run_adapts_and_rolls_out_from_another_folder(moved, capsys, monkeypatch):
    monkeypatch.chdir(moved / "cwd")
    episode = sorted(DatasetStore("../elsewhere/data.zarr").episode_attrs())[0]
    assert cli.main(["adapt", "--run", "../elsewhere/runs/va", "--data", "../elsewhere/data.zarr", "--episode",
                     episode, "--seconds", "2.5", "--out", "adapted", "--json"]) == 0
    meta = json.loads(Path("adapted/adapted.json").read_text())
    assert meta["run"]["path"] == "../../elsewhere/runs/va" and meta["data"] == "../../elsewhere/data.zarr"
    capsys.readouterr()
    monkeypatch.chdir(moved)
    run, predictor, _ = api.load_adapted("cwd/adapted")
    assert run.method == "va" and predictor.adapted_state()["alpha"].shape[-1] == run.model.config.k
    monkeypatch.chdir(moved / "cwd")
    monkeypatch.setattr(sys, "argv", [str(EXAMPLE), "--run", "../elsewhere/runs/va", "--data",
                                      "../elsewhere/data.zarr", "--episode", episode, "--seconds", "2", "--out",
                                      "adapted-example", "--samples", "4", "--horizon", "3"])
    runpy.run_path(str(EXAMPLE), run_name="__main__")
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["method"] == "va" and result["poses"] == [4, 4, 6] and result["finite"]


def test_the_encode_hint_names_the_runs_swae_checkpoints(moved, capsys, monkeypatch):
    monkeypatch.chdir(moved / "cwd")
    shutil.copytree("../elsewhere/data.zarr", "bare.zarr", ignore=shutil.ignore_patterns("embeddings"))
    episode = sorted(DatasetStore("bare.zarr").episode_attrs())[0]
    assert cli.main(["adapt", "--run", "../elsewhere/runs/va", "--data", "bare.zarr", "--episode", episode,
                     "--out", "a"]) == 2
    err = capsys.readouterr().err
    assert "--elevation ../elsewhere/elevation --semantic ../elsewhere/semantic`" in err and "CKPT" not in err, err


@pytest.mark.slow
def test_a_moved_run_evaluates_all_of_a_store_from_another_folder(moved, capsys, monkeypatch):
    mine = tiny_adapt_runs.collect_store(moved / "mine", ("medium",), 40)
    tiny_adapt_runs.encode(mine, moved / "elsewhere")
    monkeypatch.chdir(moved / "cwd")
    assert cli.main(["evaluate", "--runs", "../elsewhere/runs/va", "--data", str(mine), "--split", "all", "--out",
                     "evaluation", *PROTOCOL, "--no-progress", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["worlds"] == 1 and summary["tuning_source"] == {"from": "validation",
                                                                  "data": "../elsewhere/data.zarr", "split": "val"}
    results = json.loads(Path("evaluation/results.json").read_text())
    assert results["tuning_source"]["data"] == "../../elsewhere/data.zarr"
    assert results["methods"]["va"]["runs"] == ["../../elsewhere/runs/va"] and results["data"] == str(mine)
