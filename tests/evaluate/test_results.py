"""The test protocol, the metrics and results.json on a small recorded dataset."""

import json
import types

import numpy as np
import pytest
import torch

from vertiadaptor import cli
from vertiadaptor.evaluate import EvalProtocol, load_eval_worlds
from vertiadaptor.evaluate.aggregate import aggregate
from vertiadaptor.models.metrics import accuracy
from vertiadaptor.evaluate.protocol import _query_windows
from vertiadaptor.frames import wrap_angle
from vertiadaptor.models import DeltaPredictor

SMALL = EvalProtocol(examples=12, horizon=4, max_horizon=8, query_stride=3, max_queries=20)


def _split(store, capsys):
    assert cli.main(["dataset", "split", str(store.path), "--test-fraction", "0.34", "--val-fraction", "0.17",
                     "--allow-missing-classes", "--json"]) == 0
    capsys.readouterr()


def test_no_query_step_is_in_the_adaptation_buffer(recorded_dataset):
    worlds, skipped = load_eval_worlds(recorded_dataset, recorded_dataset.world_hashes(), None, SMALL)
    assert len({w.name for w in worlds}) + len(skipped) == 6 and worlds
    for w in worlds:
        assert not w.buffer_steps(SMALL.examples) & w.query_steps(), w.name
        assert len(w.buffer(SMALL.examples)) == SMALL.examples and len(w.queries) <= SMALL.max_queries
        ep = w.episodes[w.buffer_episode]  # the buffer is the episode's first transitions, unaltered
        torch.testing.assert_close(w.buffer(SMALL.examples).pose.double(), torch.from_numpy(ep.pose[:12]),
                                   atol=1e-5, rtol=0)
    q = _query_windows(worlds[0].episodes[:1], 0, SMALL)  # a single episode: queries only after the buffer
    assert len(q) and (q.source[:, 1] >= SMALL.examples).all()


class _StandStill(DeltaPredictor):
    def predict_delta(self, state, control, embedding):
        return torch.zeros_like(state)


def test_metrics_against_numpy(recorded_dataset):
    w = load_eval_worlds(recorded_dataset, recorded_dataset.world_hashes(), None, SMALL)[0][0]
    got = accuracy(_StandStill(), w.queries, SMALL.horizon, torch.ones(6))
    pose = w.queries.pose.double().numpy()  # standing still: the error at step t is pose_0 - pose_t
    err = pose[:, :1] - pose[:, 1:]
    err[..., 3:] = wrap_angle(err[..., 3:])
    np.testing.assert_allclose(got["mse"], (err[:, :4] ** 2).mean(), rtol=1e-5)
    np.testing.assert_allclose(got["mse_dof"], (err[:, :4] ** 2).reshape(-1, 6).mean(0), rtol=1e-5)
    np.testing.assert_allclose(got["loss"], (err[:, :4] ** 2).sum((1, 2)).mean(), rtol=1e-5)
    np.testing.assert_allclose(got["pos_err_m"], np.linalg.norm(err[..., :3], axis=-1).mean(0), rtol=1e-5)
    one = pose[:, :-1] - pose[:, 1:]
    one[..., 3:] = wrap_angle(one[..., 3:])
    np.testing.assert_allclose(got["one_step_rmse"], np.sqrt((one.reshape(-1, 6) ** 2).mean(0)), rtol=1e-5)


def test_evaluate_writes_results_for_runs_and_the_reference(recorded_dataset, tmp_path, capsys):
    _split(recorded_dataset, capsys)
    runs = []
    for method, seed, extra in (("va", 0, []), ("va", 1, []), ("node", 0, ["--adaptation.steps", "3"])):
        run = tmp_path / f"{method}{seed}"
        assert cli.main(["train", "--method", method, "--data", str(recorded_dataset.path), "--embeddings", "none",
                         "--out", str(run), "--preset", "tiny", "--steps", "2", "--seed", str(seed),
                         "--num-trajectories", "5", "--num-examples", "2", "--no-progress", *extra]) == 0
        runs.append(str(run))
    capsys.readouterr()
    out = tmp_path / "eval"
    assert cli.main(["evaluate", "--runs", *runs, "--data", str(recorded_dataset.path), "--out", str(out),
                     "--embeddings", "none", "--examples", "12", "--horizon", "4", "--max-horizon", "8",
                     "--query-stride", "3", "--examples-sweep", "6", "0", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    res = json.loads((out / "results.json").read_text())
    assert summary["results"] == str(out / "results.json") and res["schema"] == "vertiadaptor.results/1"
    assert set(res["methods"]) == {"va", "va-tuned", "node", "node-tuned", "bicycle"}
    assert res["seeds"]["va"] == res["seeds"]["va-tuned"] == ["0", "1"]
    tuned = res["tuning"]["node-tuned"]["0"]  # chosen on the validation world: the best row of its table
    assert tuned["overrides"] == min(tuned["table"], key=lambda row: row["mse"])["overrides"]
    levels = {w["level"] for w in res["worlds"]}
    for label in ("va", "va-tuned", "node", "node-tuned", "bicycle"):
        for lv in levels | {"all"}:
            assert np.isfinite(res["mse"][label][lv]["mean"]) and res["mse"][label][lv]["n"] >= 1
            assert len(res["mse_per_dof_one_step"][label][lv]) == 6
            assert len(res["error_vs_step"][label][lv]["pos_err_m"]["mean"]) == 8
            if label not in ("va", "node"):  # a paper configuration is not swept when the tuned one is evaluated
                assert set(res["examples_sweep"][label][lv]) == {"6", "0"}
    assert not {"va", "node"} & set(res["examples_sweep"])
    assert all("sweep" not in r for r in res["per_world"]["node"]["0"].values())
    assert res["mse"]["va"]["all"]["n"] == 2 * len(res["worlds"])  # seeds x worlds
    assert res["adapt_steps"]["node"]["mean"] == 3 and res["adapt_steps"]["va"]["mean"] == 0
    assert set(res["paired_vs_va"]) == {"va-tuned", "node", "node-tuned", "bicycle"}
    assert set(res["ablation"]) == {"va", "va-tuned"}
    va_tuned = res["tuning"]["va-tuned"]["0"]  # VA's ridge chosen on the validation world like the baselines'
    assert va_tuned["overrides"] == min(va_tuned["table"], key=lambda row: row["mse"])["overrides"]
    assert len(va_tuned["table"]) == 4  # the ridge rule x with and without the rollout fit
    assert all(set(row) >= {"mse", "prior", "adapt_s", "sweep"} for row in res["per_world"]["va-tuned"]["0"].values())
    out12 = tmp_path / "eval12"  # the sweep at the protocol's own buffer size repeats the main number
    assert cli.main(["evaluate", "--runs", runs[0], "--data", str(recorded_dataset.path), "--out", str(out12),
                     "--embeddings", "none", "--examples", "12", "--horizon", "4", "--max-horizon", "8",
                     "--query-stride", "3", "--examples-sweep", "12", "--no-tuned", "--json"]) == 0
    same = json.loads((out12 / "results.json").read_text())["per_world"]["va"]["0"]
    assert same and all(row["sweep"]["12"] == pytest.approx(row["mse"], rel=1e-5) for row in same.values())
    held = [row["holdout"] for row in res["per_world"]["node-tuned"]["0"].values()]  # recomputed in evaluate
    assert held and all(h["adapted"] <= h["prior"] + 1e-9 for h in held)
    assert all("holdout" not in row for row in res["per_world"]["node"]["0"].values())


def test_evaluate_refuses_a_seed_given_twice(recorded_dataset, tmp_path, capsys):
    _split(recorded_dataset, capsys)
    run = tmp_path / "va"
    assert cli.main(["train", "--data", str(recorded_dataset.path), "--embeddings", "none", "--out", str(run),
                     "--preset", "tiny", "--steps", "1", "--num-trajectories", "5", "--num-examples", "2",
                     "--no-progress"]) == 0
    capsys.readouterr()
    assert cli.main(["evaluate", "--runs", str(run), str(run), "--data", str(recorded_dataset.path),
                     "--out", str(tmp_path / "e"), "--embeddings", "none", "--examples", "12",
                     "--max-horizon", "8"]) == 2
    assert "seed 0" in capsys.readouterr().err


@pytest.mark.parametrize("bad", [["--examples", "0"], ["--horizon", "9", "--max-horizon", "8"]])
def test_impossible_protocols_are_one_error_line(bad, tmp_path, capsys):
    assert cli.main(["evaluate", "--runs", "x", "--data", "y", "--out", str(tmp_path), *bad]) == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_ablations_and_pairs_use_the_seeds_both_labels_have():
    """A variant trained with the first seed only is compared with VA's first seed, never with VA's seed mean;
    the seedless bicycle is paired with VA's seed mean."""
    worlds = [types.SimpleNamespace(name=f"w{i}", level="low") for i in range(3)]
    mse = {("va", "0"): [1.0, 2.0, 3.0], ("va", "1"): [5.0, 6.0, 7.0], ("va-nosem", "0"): [1.5, 2.5, 3.5],
           ("bicycle", "0"): [4.0, 4.0, 4.0]}
    per_world = {}
    for (label, seed), values in mse.items():
        per_world.setdefault(label, {})[seed] = {
            w.name: {"mse": v, "mse_dof": [v] * 6, "prior": {"mse": v, "mse_dof": [v] * 6}, "loss": v,
                     "one_step_rmse": [0.0] * 6, "pos_err_m": [0.0],
                     "ang_err_rad": [0.0], "adapt_s": 0.0, "adapt_steps": 0, "adapt_steps_run": 0, "sweep": {}}
            for w, v in zip(worlds, values)}
    out = aggregate(per_world, worlds, ())
    assert out["ablation_seeds"] == ["0"] and set(out["ablation"]) == {"va", "va-nosem"}
    assert out["ablation"]["va"]["all"]["mean"] == pytest.approx(2.0)  # seed 0 only, not (2 + 6) / 2
    assert out["paired_vs_va"]["va-nosem"]["all"]["mean"] == pytest.approx(0.5)
    assert out["paired_vs_va"]["bicycle"]["all"]["mean"] == pytest.approx(4.0 - 4.0)  # against (2 + 6) / 2
    assert out["mse"]["va"]["all"]["n"] == 6
    assert out["mse_per_dof"]["va"]["all"] == pytest.approx([4.0] * 6)  # (1 + 2 + 3 + 5 + 6 + 7) / 6 per DoF


def _strip_timing(res: dict) -> dict:
    """results.json without what depends on the clock or on how it was computed."""
    res = {k: v for k, v in res.items() if k not in ("wall_s", "execution", "adapt_s")}
    res["per_world"] = {label: {seed: {w: {k: v for k, v in row.items() if k != "adapt_s"} for w, row in rows.items()}
                                for seed, rows in seeds.items()} for label, seeds in res["per_world"].items()}
    res["tuning"] = {label: {seed: {"overrides": t["overrides"], "table": [
        {k: v for k, v in row.items() if k != "adapt_s"} for row in t["table"]]} for seed, t in seeds.items()}
        for label, seeds in res["tuning"].items()}
    return res


def test_workers_and_saved_runs_give_the_results_of_one_process(recorded_dataset, tmp_path, capsys):
    """Two worker processes, and a rerun that reads every run's saved result back, write the numbers that one
    process computes with one torch thread, as each worker has (the same computation; another thread count may
    round differently); a run trained again (new weights) is evaluated again, the others are not."""
    _split(recorded_dataset, capsys)
    runs = []
    for method, seed in (("va", 0), ("mlp", 0)):
        run = tmp_path / f"{method}{seed}"
        assert cli.main(["train", "--method", method, "--data", str(recorded_dataset.path), "--embeddings", "none",
                         "--out", str(run), "--preset", "tiny", "--steps", "2", "--seed", str(seed),
                         "--num-trajectories", "5", "--num-examples", "2", "--no-progress"]) == 0
        runs.append(str(run))
    capsys.readouterr()
    protocol = ["--embeddings", "none", "--examples", "12", "--horizon", "4", "--max-horizon", "8",
                "--query-stride", "3", "--json"]

    def evaluate(out, *extra):
        assert cli.main(["evaluate", "--runs", *runs, "--data", str(recorded_dataset.path), "--out", str(out),
                         *protocol, *extra]) == 0
        err = capsys.readouterr().err
        assert "evaluate: " in err or "--no-resume" not in extra  # each run evaluated noted on stderr, --json or not
        return json.loads((out / "results.json").read_text())

    def in_one_thread(out, *extra):
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            return evaluate(out, *extra)
        finally:
            torch.set_num_threads(threads)

    one = in_one_thread(tmp_path / "one", "--no-resume")
    two = evaluate(tmp_path / "two", "--workers", "2")
    assert two["execution"]["workers"] == 2 and two["execution"]["runs_evaluated"] == 3  # va, mlp, bicycle
    assert _strip_timing(two) == _strip_timing(one)
    again = evaluate(tmp_path / "two")
    assert again["execution"]["runs_reused"] == 3 and _strip_timing(again) == _strip_timing(one)
    assert len(list((tmp_path / "two" / "per_run").iterdir())) == 4  # 3 runs and config.json
    assert cli.main(["evaluate", "--runs", *runs, "--data", str(recorded_dataset.path), "--out", str(tmp_path / "two"),
                     *protocol, "--horizon", "3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "protocol.horizon: 4 there, 3 here" in err[0]
    redone = in_one_thread(tmp_path / "one", "--no-resume")
    assert redone["execution"]["runs_reused"] == 0 and _strip_timing(redone) == _strip_timing(one)
    assert cli.main(["train", "--method", "va", "--data", str(recorded_dataset.path), "--embeddings", "none",
                     "--out", runs[0], "--preset", "tiny", "--steps", "3", "--seed", "0", "--num-trajectories", "5",
                     "--num-examples", "2", "--no-progress"]) == 0
    capsys.readouterr()
    retrained = evaluate(tmp_path / "two")
    assert retrained["execution"]["runs_reused"] == 2 and retrained["execution"]["runs_evaluated"] == 1
    assert retrained["per_world"]["mlp"] == again["per_world"]["mlp"]
    assert retrained["per_world"]["va"] != again["per_world"]["va"]
