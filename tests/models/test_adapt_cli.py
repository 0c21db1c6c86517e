"""``vertiadaptor adapt``: the ADAPTED folder, its equality with evaluation's adaptation, one-line errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import tiny_adapt_runs
import torch

from vertiadaptor import cli
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.evaluate import EvalProtocol, load_eval_worlds
from vertiadaptor.files import read_tensors
from vertiadaptor.models import api
from vertiadaptor.models.adaptation.settings import VAAdaptation

pytestmark = pytest.mark.usefixtures("one_thread")


def _buffer_episode(store: DatasetStore, world) -> str:
    """The id of the episode an EvalWorld's buffer comes from (matched by its poses)."""
    ids = [e for e, a in store.episode_attrs().items() if a["world"] == world.key]
    pose = world.episodes[world.buffer_episode].pose
    return next(e for e in ids if np.array_equal(store.episode(e).pose[:len(pose)], pose))


@pytest.mark.parametrize("method", ["va", "mlp"])
def test_adapt_on_the_buffer_equals_evaluations_adaptation(tiny_runs, method, tmp_path, capsys):
    store = DatasetStore(tiny_runs / "data.zarr")
    run = api.load(tiny_runs / method)
    protocol = EvalProtocol(examples=25, horizon=4, max_horizon=8, query_stride=3)
    world = load_eval_worlds(store, store.splits()["test"], api.embedding_key(run), protocol)[0][0]
    episode = _buffer_episode(store, world)
    out = tmp_path / "adapted"
    assert cli.main(["adapt", "--run", str(tiny_runs / method), "--data", str(store.path), "--episode", episode,
                     "--seconds", "2.5", "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["steps"] == 25 and summary["start_step"] == 0 and summary["method"] == method
    torch.manual_seed(0)
    want = run.model.adapt(world.buffer(protocol.examples)).adapted_state()
    got = read_tensors(out / api.ADAPTED_WEIGHTS)
    assert set(got) == set(want) and all(torch.equal(got[n], want[n].cpu()) for n in want)
    meta = json.loads((out / api.ADAPTED_META).read_text())
    assert meta["run"]["path"] == str(tiny_runs / method) and meta["data"] == str(store.path)
    assert meta["episode"] == episode and meta["window"] == {"start_step": 0, "steps": 25, "seconds": 2.5}
    assert meta["adapt_wall_s"] > 0 and (meta["adaptation"]["adaptation_ridge"] == run.model.config.adaptation_ridge
                                         if method == "va" else meta["adaptation"]["steps"] == 3)
    assert "ridge" not in meta["adaptation"]  # VA's adapted ridge under its own name only


def test_adapt_errors_are_one_line_naming_the_file(tiny_runs, tmp_path, capsys):
    data = tiny_runs / "data.zarr"
    episode = sorted(DatasetStore(data).episode_attrs())[0]
    base = ["adapt", "--data", str(data), "--out", str(tmp_path / "a")]
    cases = [
        (["--run", str(tiny_runs / "va"), "--episode", "nope"], f"{data}: no episode 'nope'"),
        (["--run", str(tiny_runs / "va"), "--episode", episode], f"{data}: a window of 281 transitions from step 0"),
        (["--run", str(tiny_runs / "va"), "--episode", episode, "--start-s", "3", "--seconds", "1.5"],
         "from step 30 does not fit"),
        (["--run", str(tiny_runs), "--episode", episode], f"{tiny_runs}: not a run directory"),
    ]
    for args, message in cases:
        assert cli.main([*base, *args]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("error: ") and message in err, err
    bare = tmp_path / "bare.zarr"  # the same episodes without their codes: says which embed encode to run
    shutil.copytree(data, bare, ignore=shutil.ignore_patterns("embeddings"))
    assert cli.main(["adapt", "--run", str(tiny_runs / "va"), "--data", str(bare), "--episode", episode,
                     "--seconds", "1", "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{bare}: episode {episode!r} has no terrain codes" in err
    assert f"vertiadaptor embed encode --data {bare} --elevation {(tiny_runs / 'elevation').resolve()}" in err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_adapt_takes_tuned_settings_or_a_ridge(tiny_runs, tmp_path, capsys):
    """--tuned-from reads a results file's tuned settings, named as now or flat as before they were one field."""
    data = tiny_runs / "data.zarr"
    episode = sorted(DatasetStore(data).episode_attrs())[0]
    base = ["adapt", "--run", str(tiny_runs / "va"), "--data", str(data), "--episode", episode, "--seconds", "2.5",
            "--json"]
    results, flat = tmp_path / "results.json", tmp_path / "flat-results.json"
    results.write_text(json.dumps({"tuning": {"va-tuned": {"0": {"overrides": {"ridge": 3.0, "centre": "prior"}}}}}))
    flat.write_text(json.dumps({"tuning": {"va-tuned": {"0": {"overrides": {"adapt_ridge": 3.0,
                                                                            "adapt_towards_prior": True}}}}}))
    run = api.load(tiny_runs / "va")
    examples, _ = api.episode_examples(run, data, episode, seconds=2.5)
    for i, (flags, settings) in enumerate(((["--tuned-from", str(results)], {"ridge": 3.0, "centre": "prior"}),
                                           (["--tuned-from", str(flat)], {"ridge": 3.0, "centre": "prior"}),
                                           (["--ridge", "10"], {"ridge": 10.0}),
                                           (["--tuned-from", str(results), "--ridge", "10"],
                                            {"ridge": 10.0, "centre": "prior"}))):
        out = tmp_path / f"adapted-{i}"
        assert cli.main([*base, *flags, "--out", str(out)]) == 0
        summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        meta = json.loads((out / api.ADAPTED_META).read_text())
        assert summary["adaptation"] == meta["adaptation"] and meta["adaptation"]["adaptation_ridge"] == settings["ridge"]
        assert meta["adaptation"]["centre"] == settings.get("centre", "zero")
        want = run.model.with_adaptation(VAAdaptation(**settings)).adapt(examples)
        assert torch.equal(read_tensors(out / api.ADAPTED_WEIGHTS)["alpha"], want.adapted_state()["alpha"])
    for args, message in ((["--run", str(tiny_runs / "mlp"), "--ridge", "1"], "--ridge sets VA's least-squares ridge"),
                          (["--run", str(tiny_runs / "node"), "--tuned-from", str(results)],
                           f"{results}: no tuned settings of node-tuned seed 0")):
        assert cli.main(["adapt", "--data", str(data), "--episode", episode, "--seconds", "2.5", "--out",
                         str(tmp_path / "x"), *args]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err, err
