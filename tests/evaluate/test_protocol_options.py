"""evaluate's protocol options: the other-drive buffer rotating over a world's drives (--buffers), --protocol
same-drive (adapt on a drive's start, score its next seconds) and --terrain-at predicted (codes looked up at the
predicted poses)."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from vertiadaptor import cli
from vertiadaptor.errors import ConfigError
from vertiadaptor.evaluate import EvalProtocol, EvaluateConfig, load_eval_worlds
from vertiadaptor.models import api
from vertiadaptor.models.metrics import accuracy

SAME = EvalProtocol(adapt_seconds=1.2, score_seconds=2.0, protocol="same-drive", horizon=4, max_horizon=8)


def test_adapt_seconds_and_examples_are_one_buffer():
    assert EvalProtocol(adapt_seconds=28.1).examples == EvalProtocol().examples == 281
    assert EvalProtocol(examples=12, adapt_seconds=1.2).examples == 12 and SAME.examples == 12
    assert SAME.score_steps == 20 and EvalProtocol().score_steps == 422
    with pytest.raises(ConfigError, match="disagree"):
        EvalProtocol(examples=30, adapt_seconds=1.2)
    with pytest.raises(ConfigError, match="shorter than a query window"):
        EvalProtocol(protocol="same-drive", score_seconds=0.5, max_horizon=8)


def test_an_error_of_two_fields_names_both_and_the_command_line_their_flags(tmp_path, capsys):
    with pytest.raises(ConfigError) as e:
        EvalProtocol(examples=5, adapt_seconds=1.0)
    assert str(e.value) == "examples 5 and adapt_seconds 1 (10 transitions) disagree: give one of them"
    assert e.value.fields == ("examples", "adapt_seconds")
    argv = ["--data", str(tmp_path / "d"), "--runs", str(tmp_path / "r"), "--out", str(tmp_path / "o"),
            "--examples", "5", "--adapt-seconds", "1"]
    for command in ("evaluate", "ceiling"):
        assert cli.main([command, *argv]) == 2
        assert capsys.readouterr().err == ("error: --examples 5 and --adapt-seconds 1 (10 transitions) disagree: "
                                           "give one of them\n")


@pytest.mark.parametrize("score_s", [2.0, 3.6], ids=["drives-outlast-the-window", "drives-end-early"])
def test_same_drive_adapts_on_each_drive_start_and_scores_every_pose_after_it(recorded_dataset, score_s):
    """One problem per drive with a scored window after its buffer; a drive that ended before buffer + score
    window (the fixture's drives have at most 40 transitions) is kept with the stretch it has."""
    store = recorded_dataset
    protocol = dataclasses.replace(SAME, score_seconds=score_s)
    problems, skipped = load_eval_worlds(store, store.world_hashes(), None, protocol)
    assert problems and len({w.name for w in problems}) + len(skipped) == 6
    M, S, H = 12, round(score_s / 0.1), 8
    ended_early = cut = 0
    for name in {w.name for w in problems}:
        mine = [w for w in problems if w.name == name]
        long_enough = [i for i, e in enumerate(mine[0].episodes) if len(e.control) >= M + H]
        assert [w.buffer_episode for w in mine] == long_enough  # one problem per drive with one scored window
        for w in mine:
            e = w.buffer_episode
            assert w.buffer_steps(M) == {(e, t) for t in range(M)}
            torch.testing.assert_close(w.buffer(M).pose.double(), torch.from_numpy(w.episodes[e].pose[:M]),
                                       atol=1e-5, rtol=0)
            end = min(M + S, len(w.episodes[e].control))  # a drive that ended early: the stretch it has
            ended_early, cut = ended_early + (end < M + S), cut + (end < len(w.episodes[e].control))
            want = {(e, t0) for t0 in range(M, end - H + 1)}  # every pose whose window ends in the scored S
            assert {tuple(s) for s in w.queries.source.tolist()} == want and len(w.queries) == len(want)
            steps = {(e, t0 + t) for e, t0 in want for t in range(H)}
            assert w.query_steps() == steps and not steps & w.buffer_steps(M)
            assert max(t for _, t in steps) < end
    assert (ended_early > 0) == (score_s == 3.6) and (cut > 0) == (score_s == 2.0)


def test_other_drive_rotates_the_buffer_over_every_drive_and_scores_the_others(recorded_dataset):
    """Each long enough drive is the buffer of one problem, scored only on the world's other drives; --buffers 1
    keeps the first drive's problem alone, the same as before the rotation."""
    store = recorded_dataset
    every = EvalProtocol(examples=12, horizon=4, max_horizon=8, query_stride=3)
    problems, _ = load_eval_worlds(store, store.world_hashes(), None, every)
    first, _ = load_eval_worlds(store, store.world_hashes(), None, EvalProtocol(examples=12, horizon=4, max_horizon=8,
                                                                              query_stride=3, buffers=1))
    rotated = 0
    for name in {w.name for w in problems}:
        mine = [w for w in problems if w.name == name]
        long_enough = [i for i, e in enumerate(mine[0].episodes) if len(e.control) >= 12]
        assert [w.buffer_episode for w in mine] == long_enough
        for w in mine:
            episodes = {int(e) for e, _ in w.queries.source}
            assert episodes and (w.buffer_episode not in episodes or len(w.episodes) == 1)
            assert not w.buffer_steps(12) & w.query_steps()
        (one,) = [w for w in first if w.name == name]
        assert one.buffer_episode == mine[0].buffer_episode
        np.testing.assert_array_equal(one.queries.source, mine[0].queries.source)
        rotated += len(mine) > 1
    assert rotated  # the fixture has worlds of several drives
    with pytest.raises(ConfigError, match="buffers"):
        EvalProtocol(buffers=0)


class _Replay:
    """A predictor that steps to the pose its code holds (``code[:6]``): with the logged codes, the logged path."""

    adapt_steps = 0

    def predict(self, state, control, embedding, previous_pose=None, previous_controls=None):
        return embedding[..., :6].clone()

    def rollout(self, x0, controls, embeddings, previous_pose=None, previous_controls=None):
        return torch.cat([x0[:, None], embeddings[..., :6]], 1)


def _replay_queries(recorded_dataset):
    """Query windows whose code at each step holds the next logged pose, and the lookup of the logged code at a
    logged pose (nearest logged pose)."""
    w = load_eval_worlds(recorded_dataset, recorded_dataset.world_hashes(), None,
                         EvalProtocol(examples=12, horizon=4, max_horizon=8, query_stride=3))[0][0]
    q = w.queries
    q.embedding = q.pose[:, 1:].clone()
    table_pose, table_code = q.pose[:, :-1].reshape(-1, 6), q.embedding.reshape(-1, 6)

    def logged(poses):
        return table_code[(poses[:, None] - table_pose[None]).abs().sum(-1).argmin(1)]
    return q, logged


def test_predicted_terrain_equals_logged_when_the_prediction_follows_the_logged_path(recorded_dataset):
    q, logged = _replay_queries(recorded_dataset)
    at_logged = accuracy(_Replay(), q, 4, torch.ones(6))
    at_predicted = accuracy(_Replay(), q, 4, torch.ones(6), terrain=logged)
    assert at_predicted == at_logged and at_logged["mse"] < 1e-10
    shifted = accuracy(_Replay(), q, 4, torch.ones(6), terrain=lambda p: logged(p) + 0.1 * p[:, :1])
    assert shifted["mse"] > 1e-4  # a lookup that depends on the predicted pose changes the rollout
    x0, u = q.pose[:, 0], q.control
    torch.testing.assert_close(api.rollout(_Replay(), x0, u, logged), q.pose)  # the API's rollout: one helper


def _train(store, out, capsys):
    assert cli.main(["dataset", "split", str(store.path), "--test-fraction", "0.34", "--val-fraction", "0.17",
                     "--allow-missing-classes", "--json"]) == 0
    assert cli.main(["train", "--data", str(store.path), "--embeddings", "none", "--out", str(out), "--preset",
                     "tiny", "--steps", "1", "--num-trajectories", "4", "--num-examples", "2", "--no-progress"]) == 0
    capsys.readouterr()


def test_options_are_recorded_and_resume_refuses_the_other_option(recorded_dataset, tmp_path, capsys):
    run, out = tmp_path / "va", tmp_path / "eval"
    _train(recorded_dataset, run, capsys)
    base = ["evaluate", "--runs", str(run), "--data", str(recorded_dataset.path), "--out", str(out), "--embeddings",
            "none", "--adapt-seconds", "1.2", "--horizon", "4", "--max-horizon", "8", "--no-tuned", "--json"]
    assert cli.main(base + ["--protocol", "same-drive", "--score-seconds", "2.0"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["protocol"]["protocol"] == "same-drive" and res["protocol"]["examples"] == 12
    assert all(w["queries"] == 13 * len(w["buffer_episodes"]) for w in res["worlds"])
    for flag in (["--protocol", "other-drive"], ["--protocol", "same-drive", "--score-seconds", "2.0",
                                                 "--terrain-at", "predicted"]):
        capsys.readouterr()
        assert cli.main(base + ["--score-seconds", "2.0"] + flag) == 2
        assert ("protocol" if "other-drive" in flag else "terrain_at") in capsys.readouterr().err
    logged = tmp_path / "logged"  # without terrain codes, the lookup gives the logged zeros: the same numbers
    args = base[:6] + [str(logged)] + base[7:]
    assert cli.main(args) == 0 and cli.main(args[:6] + [str(tmp_path / "pred")] + args[7:] + ["--terrain-at",
                                                                                               "predicted"]) == 0
    mse = [json.loads((tmp_path / d / "results.json").read_text())["per_world"]["va"]["0"] for d in ("logged", "pred")]
    assert all(mse[0][n]["mse"] == pytest.approx(mse[1][n]["mse"], rel=1e-5) for n in mse[0])


def test_predicted_terrain_with_the_runs_swaes(tiny_runs, tmp_path, capsys):
    res = {}
    for at in ("logged", "predicted"):
        out = tmp_path / f"eval-{at}"
        assert cli.main(["evaluate", "--runs", str(tiny_runs / "va"), str(tiny_runs / "node"), "--data",
                         str(tiny_runs / "data.zarr"), "--out", str(out), "--examples", "12", "--horizon", "4",
                         "--max-horizon", "8", "--query-stride", "2", "--no-tuned", "--terrain-at", at, "--json"]) == 0
        res[at] = json.loads((out / "results.json").read_text())
    capsys.readouterr()
    for label in ("va", "node"):
        a, b = res["logged"]["mse"][label]["all"]["mean"], res["predicted"]["mse"][label]["all"]["mean"]
        assert np.isfinite(b) and a != b, label
    assert res["logged"]["mse"]["bicycle"] == res["predicted"]["mse"]["bicycle"]


def test_adaptation_precision_runs_the_va_adaptations_in_bf16_and_nothing_else(tiny_runs, tmp_path, capsys):
    """--adaptation-precision bf16: VA's adaptations in bf16 (other digits, within bf16's rounding of fp32's
    scores); the baselines, which fine-tune in fp32, and the bicycle score exactly as in fp32 (the same
    computation); the choice is recorded and a resume with the other one is refused."""
    res = {}
    for precision in ("fp32", "bf16"):
        out = tmp_path / f"eval-{precision}"
        assert cli.main(["evaluate", "--runs", str(tiny_runs / "va"), str(tiny_runs / "node"), "--data",
                         str(tiny_runs / "data.zarr"), "--out", str(out), "--examples", "12", "--horizon", "4",
                         "--max-horizon", "8", "--query-stride", "2", "--no-tuned", "--adaptation-precision",
                         precision, "--json"]) == 0
        res[precision] = json.loads((out / "results.json").read_text())
    capsys.readouterr()
    mse = {p: {label: r["mse"][label]["all"]["mean"] for label in ("va", "node", "bicycle")} for p, r in res.items()}
    assert mse["bf16"]["va"] != mse["fp32"]["va"] and mse["bf16"]["va"] == pytest.approx(mse["fp32"]["va"], rel=0.02)
    assert mse["bf16"]["node"] == mse["fp32"]["node"] and mse["bf16"]["bicycle"] == mse["fp32"]["bicycle"]
    assert cli.main(["evaluate", "--runs", str(tiny_runs / "va"), "--data", str(tiny_runs / "data.zarr"), "--out",
                     str(tmp_path / "eval-bf16"), "--examples", "12", "--horizon", "4", "--max-horizon", "8",
                     "--query-stride", "2", "--no-tuned", "--adaptation-precision", "fp32"]) == 2
    assert "adaptation_precision" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="adaptation_precision"):
        EvaluateConfig(adaptation_precision="fp16")
