"""A run's label is read from its config's type: the terrain flags every method's ConditioningConfig has, the rest
VA's."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import pytest

from vertiadaptor.evaluate.labels import label_of
from vertiadaptor.models import METHODS, MLPConfig, Run, TrainConfig, VAConfig
from vertiadaptor.models.baselines.config import MAMLConfig, NODEConfig
from vertiadaptor.models.conditioning import ConditioningConfig


def _run(config, method: str, training: TrainConfig | None = None) -> Run:
    return Run(SimpleNamespace(config=config), method, 0, training, {})


def test_every_methods_config_is_a_conditioning_config():
    assert all(issubclass(method.config, ConditioningConfig) for method in METHODS.values())


@pytest.mark.parametrize("config,method,label", [
    (VAConfig(), "va", "va"),
    (VAConfig(adaptive=False, use_elevation=False, ls_weighting="pose"), "va", "va-fixed-noelev-posels"),
    (VAConfig(basis_norm_reg=0.1, use_semantic=False), "va", "va-nosem-normreg"),
    (MLPConfig(use_semantic=False), "mlp", "mlp-nosem"),
    (NODEConfig(use_elevation=False, use_semantic=False), "node", "node-noelev-nosem"),
    (MAMLConfig(), "maml", "maml"),
    (VAConfig(motion_input=True, command_history=2), "va-hist", "va-hist"),
    (VAConfig(motion_input=True, command_history=4), "va-hist", "va-hist-n4"),
    (MLPConfig(motion_input=True, command_history=1, use_semantic=False), "mlp-hist", "mlp-hist-n1-nosem"),
])
def test_label_of_names_the_ablations_of_the_config(config, method, label):
    assert label_of(_run(config, method)) == label


def test_label_of_names_the_training_ablations():
    training = dataclasses.replace(TrainConfig(), loss_weighting="unweighted", example_source="same-drive")
    assert label_of(_run(MLPConfig(), "mlp", training)) == "mlp-unweighted-samedrive"
