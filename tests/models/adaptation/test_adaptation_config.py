"""The adaptation settings as one typed field: runs saved with the flat ``adapt_*`` fields read into it."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from vertiadaptor.errors import InputError
from vertiadaptor.models import (VA, Baseline, FineTuneAdaptation, MAMLConfig, MLPAdaptation, MLPConfig, NODEConfig,
                                 VAAdaptation, VAConfig, api, load_run, save_model)
from vertiadaptor.models.checkpoint import nested_adaptation

FLAT_VA = {"k": 4, "hidden": 16, "embed_hidden": 16, "ridge": 0.002, "adapt_ridge": 0.5, "adapt_towards_prior": True,
           "adapt_ridge_rule": "cv", "adapt_rollout_steps": 2, "adapt_rollout_horizon": 5}
"""a VA config as model.json version 2 held it, every adaptation setting other than its default"""


def test_a_flat_va_config_reads_into_the_nested_one():
    nested = nested_adaptation(FLAT_VA)
    assert nested == {"k": 4, "hidden": 16, "embed_hidden": 16, "ridge": 0.002,
                      "adaptation": {"ridge": 0.5, "centre": "prior", "rule": "cv", "rollout_steps": 2,
                                     "rollout_horizon": 5, "precision": "fp32"}}
    assert VAConfig(**{**nested, "adaptation": VAAdaptation(**nested["adaptation"])}) == VAConfig(
        k=4, hidden=16, embed_hidden=16, ridge=0.002,
        adaptation=VAAdaptation(ridge=0.5, centre="prior", rule="cv", rollout_steps=2, rollout_horizon=5))
    assert nested_adaptation({**FLAT_VA, "adapt_towards_prior": False})["adaptation"]["centre"] == "zero"
    assert nested_adaptation(nested) is nested  # the new form as it is
    before_precision = {**nested, "adaptation": {k: v for k, v in nested["adaptation"].items() if k != "precision"}}
    assert nested_adaptation(before_precision) == nested  # recorded before the field: it adapted in fp32
    fine_tuning = {"hidden": 8, "adaptation": {"lr": 0.1, "steps": 3}}
    assert nested_adaptation(fine_tuning) is fine_tuning  # a baseline's settings gain nothing
    with pytest.raises(InputError, match="both adaptation and the flat adapt_ridge"):
        nested_adaptation({**nested, "adapt_ridge": 1.0})


@pytest.mark.parametrize("config,flat", [
    (VAConfig(k=4, hidden=16, embed_hidden=16, ridge=0.002,
              adaptation=VAAdaptation(ridge=0.5, centre="prior", rule="cv", rollout_steps=2, rollout_horizon=5)),
     {k: v for k, v in FLAT_VA.items()}),
    (MLPConfig(hidden=8, embed_hidden=8, adaptation=MLPAdaptation(lr=1e-3, steps=7, window=3, tol=0.0, holdout=0.2,
                                                                 holdout_horizon=4, patience=2, pull=0.1,
                                                                 freeze_conditioning=True, solver="ridge")),
     {"hidden": 8, "embed_hidden": 8, "adapt_lr": 1e-3, "adapt_steps": 7, "adapt_window": 3, "adapt_tol": 0.0,
      "adapt_holdout": 0.2, "adapt_holdout_horizon": 4, "adapt_patience": 2, "adapt_pull": 0.1,
      "adapt_freeze_conditioning": True, "adapt_solver": "ridge"}),
    (NODEConfig(hidden=8, embed_hidden=8), {"hidden": 8, "embed_hidden": 8}),  # node's budget default: 500
    (MAMLConfig(hidden=8, embed_hidden=8, inner_steps=2, adaptation=FineTuneAdaptation(steps=2, holdout=0.2)),
     {"hidden": 8, "embed_hidden": 8, "inner_steps": 2, "adapt_steps": 2, "adapt_holdout": 0.2}),
])
def test_a_run_saved_with_flat_adaptation_fields_loads_equal_to_the_nested_config(config, flat, stats, tmp_path):
    """model.json version 2 (flat ``adapt_*`` keys, as the shipped prior's) loads into the same config and
    weights as the version 3 file of the same model."""
    torch.manual_seed(0)
    model = VA(config, stats) if isinstance(config, VAConfig) else Baseline(config, stats)
    save_model(model, tmp_path)
    meta = json.loads((tmp_path / "model.json").read_text())
    assert meta["version"] == 3 and meta["model"]["adaptation"] == dataclasses.asdict(config.adaptation)
    assert not any(k.startswith("adapt_") for k in meta["model"])
    defaults = {k: v for k, v in meta["model"].items() if k != "adaptation"}
    (tmp_path / "model.json").write_text(json.dumps({**meta, "version": 2, "model": {**defaults, **flat}}))
    run = load_run(tmp_path)
    assert run.model.config == config
    assert all(torch.equal(a, b) for a, b in zip(run.model.state_dict().values(), model.state_dict().values()))


def test_the_shipped_prior_reads_into_the_paper_adaptation():
    run = api.load("pretrained")
    assert run.meta["version"] == 2 and "adapt_ridge" in run.meta["model"]  # the file as shipped: flat fields
    assert run.model.config.adaptation == VAAdaptation()
    assert run.model.config.adaptation_ridge == run.model.config.ridge == 1e-3
    assert api.adaptation_settings(run) == {"adaptation_ridge": 1e-3, "centre": "zero", "rule": "fixed",
                                            "rollout_steps": 0, "rollout_horizon": 8, "precision": "fp32"}
