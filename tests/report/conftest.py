"""Results files for the report tests: one written by hand to the schema of docs/evaluation.md (fast), and one
from the real evaluate on the small recorded dataset (slow tests only)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from vertiadaptor import cli

LABELS = {"va": "va", "va-tuned": "va", "va-nosem": "va", "mlp": "mlp", "mlp-tuned": "mlp", "bicycle": "bicycle"}
LEVELS = ("low", "high", "all")
HORIZON = 64
MSE_PER_DOF = {"va": [0.014236, 0.010449, 0.0021552, 0.066281, 0.041007, 0.024449],
               "va-tuned": [0.015, 0.0112, 0.0025, 0.0649, 0.0431, 0.0251],
               "va-nosem": [0.0188, 0.0131, 0.0033, 0.0702, 0.0455, 0.0262],
               "mlp": [0.0166, 0.2014, 0.0028, 0.0683, 0.0594, 0.0251],
               "mlp-tuned": [0.0159, 0.1505, 0.0029, 0.0671, 0.0588, 0.0249],
               "bicycle": [0.0412, 0.0893, 0.0177, 0.0955, 0.0801, 0.0399]}
"""hand-written MSE per DoF (every level); the bicycle has no prior, VA-nosem's equals its adapted one"""
VA_PRIOR, MLP_PRIOR = [0.02, 0.0315, 0.0031, 0.0712, 0.05, 0.03], [0.0251, 0.2511, 0.0044, 0.0901, 0.0722, 0.0333]
MSE_PER_DOF_PRIOR = {"va": VA_PRIOR, "va-tuned": VA_PRIOR, "va-nosem": MSE_PER_DOF["va-nosem"], "mlp": MLP_PRIOR,
                     "mlp-tuned": MLP_PRIOR}


def _summary(rng, scale=0.05, n=4) -> dict:
    return {"mean": float(scale * rng.uniform(0.5, 2)), "std": float(scale * rng.uniform(0.05, 0.5)), "n": n}


def make_results(seed: int = 0) -> dict:
    """A results file following docs/evaluation.md: five labels, a low and a high world, 2 seeds of va."""
    rng = np.random.default_rng(seed)
    per_label = {key: {lb: {lv: _summary(rng) for lv in LEVELS} for lb in LABELS} for key in ("mse", "mse_prior", "loss")}
    step = np.arange(1, HORIZON + 1)
    truth = np.zeros((HORIZON + 1, 6))
    truth[:, 0], truth[:, 1] = np.linspace(-3, 4, HORIZON + 1), np.sin(np.linspace(0, 3, HORIZON + 1))
    x, y = np.meshgrid(np.linspace(-6, 6, 61), np.linspace(-5, 5, 51))
    return {
        "schema": "vertiadaptor.results/1",
        "protocol": {"examples": 281, "horizon": 8, "max_horizon": HORIZON, "query_stride": 10, "max_queries": 64},
        "versions": {"vertiadaptor": "0.1.0", "torch": "2.13.0+cpu", "numpy": "2.4.6", "mujoco": "4.0.1"},
        "data": "data.zarr", "split": "test", "embeddings": "abc123",
        "worlds": [{"name": "high-mixed-0002", "level": "high", "kind": "mixed", "buffer_episode": 0, "episodes": 4,
                    "queries": 64},
                   {"name": "low-mixed-0000", "level": "low", "kind": "mixed", "buffer_episode": 1, "episodes": 4,
                    "queries": 60}],
        "skipped_worlds": {"medium-mixed-0001": "no episode with 281 usable transitions"},
        "methods": {lb: {"method": m, "runs": [] if lb == "bicycle" else [f"runs/{lb}0", f"runs/{lb}1"],
                         "seeds": ["0"] if lb == "bicycle" else ["0", "1"]} for lb, m in LABELS.items()},
        "seeds": {lb: ["0"] if lb == "bicycle" else ["0", "1"] for lb in LABELS},
        **per_label,
        "mse_per_dof_one_step": {lb: {lv: rng.uniform(0.01, 0.1, 6).tolist() for lv in LEVELS} for lb in LABELS},
        "error_vs_step": {lb: {lv: {q: {"mean": (0.07 * step * rng.uniform(0.8, 1.2)).tolist(),
                                        "std": (0.01 * step).tolist()} for q in ("pos_err_m", "ang_err_rad")}
                               for lv in LEVELS} for lb in LABELS},
        "adapt_s": {lb: _summary(rng, 0.1, 4) for lb in LABELS},
        "adapt_steps": {lb: {"mean": 0.0 if lb != "mlp" else 2130.0, "std": 0.0, "n": 4} for lb in LABELS},
        "adapt_steps_run": {lb: {"mean": 0.0 if lb != "mlp" else 2130.5, "std": 0.0, "n": 4} for lb in LABELS},
        "tuning": {"va-tuned": {seed: {"overrides": {"centre": chosen, "ridge": ridge},
                                       "table": [{"overrides": {"centre": "zero", "ridge": 0.001}, "mse": mse[0]},
                                                 {"overrides": {"centre": "prior", "ridge": 100.0}, "mse": mse[1]}]}
                                for seed, chosen, ridge, mse in (("0", "prior", 100.0, (0.0215, 0.0188)),
                                                                 ("1", "zero", 0.001, (0.0171, 0.0192)))},
                   "mlp-tuned": {"0": {"overrides": {"solver": "ridge", "holdout": 0.2},
                                       "table": [{"overrides": {"solver": "adam", "holdout": 0.2}, "mse": 0.031},
                                                 {"overrides": {"solver": "ridge", "holdout": 0.2}, "mse": 0.024}]}}},
        "paired_vs_va": {lb: {lv: {"mean": float(m), "ci95": [float(m) - 0.01, float(m) + 0.02], "n": 2}
                              for lv, m in zip(LEVELS, rng.normal(0, 0.01, 3))} for lb in LABELS if lb != "va"},
        "ablation": {lb: per_label["mse"][lb] for lb in ("va", "va-nosem")},
        "examples_sweep": {lb: {lv: {"16": 0.12, "281": float(rng.uniform(0.02, 0.05)), "0": 0.0412}
                                for lv in LEVELS} for lb in LABELS},
        "per_world": {},
        "trajectories": {"world": "high-mixed-0002", "world_key": "k", "level": "high", "kind": "mixed", "episode": 1,
                         "start": 30, "dt_s": 0.1, "ground_truth": truth.tolist(),
                         "predicted": {lb: (truth + rng.normal(0, 0.02, truth.shape).cumsum(0)).tolist()
                                       for lb in LABELS},
                         "seed": {lb: "0" for lb in LABELS},
                         "terrain": {"x_min": -6.0, "y_min": -5.0, "cell_m": 0.2,
                                     "heights": (0.3 * np.sin(x) * np.cos(y)).round(3).tolist()}},
        "mse_per_dof": {lb: {lv: list(v) for lv in LEVELS} for lb, v in MSE_PER_DOF.items()},
        "mse_per_dof_prior": {lb: {lv: list(v) for lv in LEVELS} for lb, v in MSE_PER_DOF_PRIOR.items()},
        "wall_s": 123.4,
        "execution": {"workers": 2, "torch_threads": 1, "runs_reused": 1, "runs_evaluated": 3, "run_wall_s": {}},
    }


@pytest.fixture(scope="session")
def results_factory():
    """``make_results`` (for module-scoped fixtures)."""
    return make_results


@pytest.fixture
def results() -> dict:
    return make_results()


@pytest.fixture
def results_dir(results, tmp_path) -> Path:
    """A directory holding ``make_results()`` as results.json."""
    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "results.json").write_text(json.dumps(results))
    return tmp_path / "eval"


@pytest.fixture(scope="session")
def evaluated_dir(_recorded_dataset_dir, tmp_path_factory) -> Path:
    """A results.json of the real evaluate: va and node (with node-tuned) and the bicycle on a low and a high world
    of the recorded dataset, queries of 20 steps (slow: trains and tunes)."""
    root = tmp_path_factory.mktemp("report")
    data = shutil.copytree(_recorded_dataset_dir, root / "data.zarr")
    assert cli.main(["dataset", "split", str(data), "--test-worlds", "low-mixed-0000,high-mixed-0002",
                     "--val-worlds", "medium-mixed-0001", "--allow-missing-classes", "--json"]) == 0
    runs = []
    for method, extra in (("va", []), ("node", ["--adaptation.steps", "3"])):
        runs.append(str(root / method))
        assert cli.main(["train", "--method", method, "--data", str(data), "--embeddings", "none", "--out", runs[-1],
                         "--preset", "tiny", "--steps", "1", "--num-trajectories", "4", "--num-examples", "2",
                         "--no-progress", "--json", *extra]) == 0
    assert cli.main(["evaluate", "--runs", *runs, "--data", str(data), "--out", str(root / "eval"), "--embeddings",
                     "none", "--examples", "8", "--horizon", "4", "--max-horizon", "20", "--query-stride", "3",
                     "--examples-sweep", "4", "0", "--json"]) == 0
    return root / "eval"
