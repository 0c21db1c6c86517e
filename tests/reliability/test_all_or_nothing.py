"""Multi-input commands are all-or-nothing, and values read from a results file or a flag are checked before any
work: a refused import writes nothing, refused tuned settings start no evaluation, a refused robot family creates
no store."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bag_files import drive_bag
from vertiadaptor.cli import main
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.evaluate import results as results_module
from vertiadaptor.models import api

PROTOCOL = ["--examples", "12", "--horizon", "4", "--max-horizon", "8", "--query-stride", "3", "--no-progress"]


def _import(bags, out, site) -> list[str]:
    return ["dataset", "import-rosbag", *map(str, bags), "--out", str(out), "--odom-topic", "/odom", "--cmd-topic",
            "/cmd", "--world", str(site)]


def test_an_import_with_one_conflicting_bag_writes_nothing(flat_site, tmp_path, capsys, refused, store_files):
    """``import-rosbag new other/ok`` into a store holding another bag named ok."""
    store, stamps = tmp_path / "d.zarr", 1.0 + 0.05 * np.arange(40)
    assert main(_import([drive_bag(tmp_path / "ok", stamps)], store, flat_site)) == 0
    (tmp_path / "other").mkdir()
    new, other = drive_bag(tmp_path / "new", stamps), drive_bag(tmp_path / "other" / "ok", stamps + 5.0)
    before = store_files(store, "episodes", "worlds")
    line = refused(_import([new, other], store, flat_site), f"{store}: episode ok-0000 came from another bag")
    assert "bag_start_ns" in line
    assert store_files(store, "episodes", "worlds") == before  # no new-0000
    assert main(_import([new], store, flat_site)) == 0  # the sound bag alone imports
    assert DatasetStore(store).episode_ids() == ["new-0000", "ok-0000"]


BAD_OVERRIDES = {
    "lr NaN": ({"lr": float("nan")}, "lr must be finite, got nan"),
    "holdout a string": ({"holdout": "abc"}, "holdout must be a number, got 'abc'"),
    "steps 1.5": ({"steps": 1.5}, "steps must be an integer, got 1.5"),
    "steps true": ({"steps": True}, "steps must be an integer, got True"),
    "holdout 1.5": ({"holdout": 1.5}, "adaptation.holdout must be a number in [0, 1)"),
    "an unknown field": ({"speed": 1}, "unknown field(s) speed"),
}


@pytest.mark.parametrize("case", list(BAD_OVERRIDES))
def test_tuned_settings_read_from_results_are_checked_before_any_work(case, tiny_runs, tmp_path, refused,
                                                                      monkeypatch):
    overrides, message = BAD_OVERRIDES[case]
    bad = tmp_path / "results.json"
    bad.write_text(json.dumps({"tuning": {"node-tuned": {"0": {"overrides": overrides}}}}))

    def no_work(*args, **kwargs):
        raise AssertionError("the evaluation started")
    monkeypatch.setattr(results_module, "_run_all", no_work)
    line = refused(["evaluate", "--runs", str(tiny_runs / "node"), "--data", str(tiny_runs / "data.zarr"), "--out",
                    str(tmp_path / "e"), "--tuned-from", str(bad), *PROTOCOL],
                   f"{bad}: tuning.node-tuned.0.overrides")
    assert message in line


def test_adapt_checks_the_tuned_settings_before_adapting(tiny_runs, tmp_path, refused, monkeypatch):
    bad = tmp_path / "results.json"
    bad.write_text(json.dumps({"tuning": {"node-tuned": {"0": {"overrides": {"lr": float("nan")}}}}}))

    def no_work(*args, **kwargs):
        raise AssertionError("the adaptation started")
    monkeypatch.setattr(api, "adapt_episode", no_work)
    episode = DatasetStore(tiny_runs / "data.zarr").episode_ids()[0]
    refused(["adapt", "--run", str(tiny_runs / "node"), "--data", str(tiny_runs / "data.zarr"), "--episode", episode,
             "--out", str(tmp_path / "a"), "--tuned-from", str(bad)],
            f"{bad}: tuning.node-tuned.0.overrides.lr must be finite, got nan")
    assert not (tmp_path / "a").exists()


def test_a_refused_robot_family_creates_no_store_and_the_corrected_command_runs(tmp_path, recorded_worlds, refused):
    worlds = tmp_path / "worlds"
    worlds.mkdir()
    path, _ = recorded_worlds[0]
    (worlds / path.name).write_bytes(path.read_bytes())
    argv = ["collect", "--worlds", str(worlds), "--out", str(tmp_path / "d.zarr"), "--episodes-per-world", "1",
            "--seconds", "0.5", "--no-progress"]
    line = refused([*argv, "--robot", "random:mass=0.5"], "--robot random: mass")
    assert "0.5" in line and not (tmp_path / "d.zarr").exists()
    assert main([*argv, "--robot", "random:mass=3"]) == 0
