"""The method registry: the one place that lists the methods.

The CLI (``train --method``), checkpoint loading and evaluation look methods
up here. A method is a config dataclass (with a ``preset(name)`` classmethod;
its flags are the CLI's model options), a model class built as
``model(config, stats)`` that offers the shared interface
(``predictor.Adaptable``) and an ``losses.Objective`` for the training loop.
Adding a method is one file plus one line below (docs/models.md).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from ..errors import InputError
from .baseline import Baseline, RolloutObjective
from .baseline_config import MAMLConfig, MLPConfig, NODEConfig
from .losses import Objective
from .maml import MAMLObjective
from .node_vel import NODEVel, NODEVelConfig
from .va import VA, VAConfig, VAObjective
from .va_vel import VAVel, VAVelConfig


@dataclasses.dataclass(frozen=True)
class Method:
    config: type
    """config dataclass: ``config.preset(name)`` gives a preset's settings"""
    model: type
    """``model(config, stats)`` -> an ``nn.Module`` with ``adapt`` / ``prior`` / ``delta_scale``"""
    objective: type[Objective]
    """``objective(model, train_config)``: what the training loop minimises"""


METHODS: dict[str, Method] = {
    "va": Method(VAConfig, VA, VAObjective),
    "mlp": Method(MLPConfig, Baseline, RolloutObjective),
    "node": Method(NODEConfig, Baseline, RolloutObjective),
    "maml": Method(MAMLConfig, Baseline, MAMLObjective),
    "va-vel": Method(VAVelConfig, VAVel, VAObjective),
    "node-vel": Method(NODEVelConfig, NODEVel, RolloutObjective),
}


def get_method(name: str) -> Method:
    if name not in METHODS:
        raise InputError(f"unknown method {name!r} (known: {', '.join(METHODS)})")
    return METHODS[name]


def method_of(config: Any) -> str:
    """The registry name of a model config."""
    for name, method in METHODS.items():
        if type(config) is method.config:
            return name
    raise InputError(f"{type(config).__name__} is not the config of a registered method")
