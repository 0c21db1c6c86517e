"""Choosing the baselines' adaptation settings on validation worlds (evaluate/tuning.py)."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from vertiadaptor.dataset import SyntheticFamily, Transitions
from vertiadaptor.errors import InputError
from vertiadaptor.evaluate import EvalProtocol, load_eval_worlds
from vertiadaptor.models.metrics import accuracy
from vertiadaptor.evaluate.protocol import QueryWindows
from vertiadaptor.evaluate.tuning import grid_points, tune_adaptation, tuned_adaptation
from vertiadaptor.models import METHODS, Baseline, FineTuneAdaptation, MAMLConfig, MLPConfig, NODEConfig
from vertiadaptor.models.normalization import estimate_stats
from vertiadaptor.models.tuning_grids import TUNED_GRIDS, SameAs

PROTOCOL = EvalProtocol(examples=30, horizon=4, max_horizon=8)


@dataclasses.dataclass
class _World:
    """An ``EvalWorld``-like synthetic world: one contiguous buffer trajectory, queries from other ones."""

    name: str
    trajectory: Transitions
    queries: QueryWindows

    def buffer(self, examples):
        return self.trajectory if examples is None else self.trajectory.slice(slice(0, examples))


def _synthetic_world(family, world_id):
    g = torch.Generator().manual_seed(world_id)
    sampler = family.sampler([world_id])
    t = sampler.sample(1, 1, 40, g).transitions()
    q = sampler.sample(1, 6, PROTOCOL.max_horizon, g)
    return _World(f"w{world_id}", Transitions(t.pose[0], t.control[0], t.embedding[0], t.next_pose[0]),
                  QueryWindows(q.pose[0], q.control[0], q.embedding[0], np.zeros((6, 2), int)))


@pytest.fixture(scope="module")
def family():
    return SyntheticFamily(seed=0)


@pytest.fixture(scope="module")
def stats(family):
    return estimate_stats(family.sampler(range(8)), torch.Generator().manual_seed(0), num_batches=1)


@pytest.fixture(scope="module")
def worlds(family):
    return [_synthetic_world(family, w) for w in (40, 41)]


def _model(stats, config):
    torch.manual_seed(0)
    return Baseline(config, stats)


def test_tune_adaptation_picks_the_lowest_mean_query_mse(stats, worlds):
    model = _model(stats, NODEConfig(hidden=16, embed_hidden=8, adaptation=FineTuneAdaptation(steps=500, window=5)))
    grid = {"lr": [1e-4, 3e-3], "steps": [0, 15], "tol": 0.0}
    best, table = tune_adaptation(model, worlds, PROTOCOL, grid)
    brute = []  # a fresh model per point, built with the overridden config and the same weights
    for lr in (1e-4, 3e-3):
        for steps in (0, 15):
            settings = dataclasses.replace(model.config.adaptation, lr=lr, steps=steps, tol=0.0)
            m = Baseline(dataclasses.replace(model.config, adaptation=settings), stats)
            m.load_state_dict(model.state_dict())
            mse = [accuracy(m.adapt(w.buffer(PROTOCOL.examples)), w.queries, PROTOCOL.horizon,
                            m.delta_scale)["mse"] for w in worlds]
            brute.append(({"lr": lr, "steps": steps, "tol": 0.0}, float(np.mean(mse))))
    assert [r["overrides"] for r in table] == [p for p, _ in brute]
    assert [r["mse"] for r in table] == pytest.approx([v for _, v in brute], rel=1e-6)
    assert len({round(v, 12) for _, v in brute}) > 2  # the points differ: the choice means something
    assert best == min(brute, key=lambda pv: pv[1])[0]
    assert [r["adapt_steps"] for r in table] == [0, 15, 0, 15]
    assert set(table[0]["mse_worlds"]) == {"w40", "w41"}
    assert tune_adaptation(model, worlds, PROTOCOL, {})[0] == {}  # no grid: the config as it is


def test_a_diverging_point_scores_inf_and_is_not_chosen(stats, worlds):
    model = _model(stats, MAMLConfig(hidden=16, embed_hidden=8, inner_steps=2))
    best, table = tune_adaptation(model, worlds, PROTOCOL, {"lr": [1e4, 1e-3], "steps": 20})
    assert math.isinf(table[0]["mse"]) and math.isfinite(table[1]["mse"]) and best["lr"] == 1e-3


def test_the_tuned_maml_budget_is_its_inner_step_count(stats, worlds):
    model = _model(stats, MAMLConfig(hidden=16, embed_hidden=8, inner_steps=3))
    best, table = tune_adaptation(model, worlds, PROTOCOL, TUNED_GRIDS["maml"])
    assert best["steps"] == 3 and all(r["overrides"]["steps"] == 3 for r in table)
    assert all(r["steps_run"] == 3 for r in table) and len(table) == 3


def test_tuned_grids_are_valid_small_configs():
    assert set(TUNED_GRIDS) == set(METHODS)
    for method, grid in TUNED_GRIDS.items():
        for preset in ("tiny", "demo", "paper"):
            config = METHODS[method].config.preset(preset)
            points = grid_points(grid, config)
            assert 1 <= len(points) <= 12
            for point in points:
                tuned = tuned_adaptation(config, point)  # validated by __post_init__
                assert type(tuned) is type(config.adaptation)
    assert tuned_adaptation(MLPConfig(), grid_points(TUNED_GRIDS["mlp"], MLPConfig())[0]).solver == "ridge"
    assert grid_points({"a": [1, 2], "b": "x", "c": SameAs("inner_steps")}, MAMLConfig(inner_steps=4)) == [
        {"a": 1, "b": "x", "c": 4}, {"a": 2, "b": "x", "c": 4}]


def test_tuned_adaptation_rejects_unknown_fields_and_bad_values():
    with pytest.raises(InputError, match=r"overrides has unknown field\(s\) solver \(not a FineTuneAdaptation\)"):
        tuned_adaptation(NODEConfig(), {"solver": "ridge"})  # the MLP's option only
    with pytest.raises(InputError, match="overrides: adaptation.holdout must be"):
        tuned_adaptation(NODEConfig(), {"holdout": 1.5})
    with pytest.raises(InputError, match="overrides.steps must be an integer, got 1.5"):
        tuned_adaptation(NODEConfig(), {"steps": 1.5})
    assert tuned_adaptation(NODEConfig(), {"lr": 1e-4}) == FineTuneAdaptation(lr=1e-4, steps=500)


def test_tune_on_recorded_eval_worlds(recorded_dataset):
    protocol = EvalProtocol(examples=12, horizon=4, max_horizon=8, query_stride=3, max_queries=8)
    worlds, _ = load_eval_worlds(recorded_dataset, recorded_dataset.world_hashes()[:2], None, protocol)
    assert worlds
    torch.manual_seed(0)
    model = Baseline(MLPConfig(hidden=16, embed_hidden=8))
    best, table = tune_adaptation(model, worlds, protocol, TUNED_GRIDS["mlp"])
    assert best in [r["overrides"] for r in table] and len(table) == 2
    assert all(np.isfinite(r["mse"]) and r["adapt_steps"] == 0 for r in table)
    assert best == min(table, key=lambda r: r["mse"])["overrides"]
