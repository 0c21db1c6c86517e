"""The method registry: the one place that lists the methods.

The CLI (``train --method``), checkpoint loading and evaluation look methods
up here. A method is a config dataclass (with a ``preset(name)`` classmethod;
its flags are the CLI's model options), a model class built as
``model(config, stats)`` (through :meth:`Method.build`, which bounds its size) that offers the shared interface
(``predictor.Adaptable``) and an ``losses.Objective`` for the training loop.
Adding a method is one file plus one line below (docs/models.md). A method's
velocity-aware variant (``-vel``: the previous step's motion as an input,
``conditioning.ConditioningConfig.motion_input``) is one more line: the same
config, model and objective with that setting; so is its history variant
(``-hist``: the motion and the n commands before the step, ``ConditioningConfig.command_history``;
``HISTORY_COMMANDS`` by its presets, any n >= 1 given, e.g. ``train --method va-hist --command-history 4``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Mapping

from torch import nn

from .. import validate
from ..errors import InputError
from .baselines.config import MAMLConfig, MLPConfig, NODEConfig
from .baselines.maml import MAMLObjective
from .baselines.networks import Baseline, RolloutObjective
from .conditioning import HISTORY_AWARE, VELOCITY_AWARE
from .losses import Objective
from .normalization import NormalizerStats
from .va.model import VA, VAConfig, VAObjective

HISTORY_LENGTH = ("command_history",)
"""the setting of the ``-hist`` methods that may take any n >= 1 (``Method.free``)"""


@dataclasses.dataclass(frozen=True)
class Method:
    config: type
    """config dataclass: ``config.preset(name)`` gives a preset's settings"""
    model: type
    """``model(config, stats)`` -> an ``nn.Module`` with ``adapt`` / ``prior`` / ``delta_scale``"""
    objective: type[Objective]
    """``objective(model, train_config)``: what the training loop minimises"""
    setting: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    """config values that make this method out of another's config (``-vel``: ``motion_input=True``; ``-hist``:
    that and ``command_history=2``)"""
    free: tuple[str, ...] = ()
    """fields of ``setting`` a config may hold at another value than the setting's, only not at the field's
    default, and still be this method: ``-hist``'s ``command_history``, any n >= 1 commands (n chosen on
    validation; the setting's 2 is its presets' value)"""

    def build(self, config: Any, stats: NormalizerStats | None, path: str | Path | None = None) -> nn.Module:
        """``model(config, stats)``, its parameter count (the model's closed form ``expected_num_parameters``)
        checked against :data:`validate.MAX_PARAMETERS` first; InputError naming ``path`` (the config's file) if
        over."""
        validate.size((self.model.expected_num_parameters(config),), "model", path,
                      at_most=validate.MAX_PARAMETERS, what="parameters")
        return self.model(config, stats)

    def preset(self, name: str) -> Any:
        """The config of preset ``name`` with this method's setting."""
        return dataclasses.replace(self.config.preset(name), **self.setting)

    def describes(self, config: Any) -> bool:
        """``config`` is this method's: its type, and every field some method of that type sets at this
        method's value (the setting's, else the field's default)."""
        if type(config) is not self.config:
            return False
        varied = {f for m in METHODS.values() if m.config is self.config for f in m.setting}
        defaults = {f.name: f.default for f in dataclasses.fields(self.config) if f.name in varied}
        return all(getattr(config, f) == self.setting.get(f, v) or (f in self.free and getattr(config, f) != v)
                   for f, v in defaults.items())


METHODS: dict[str, Method] = {
    "va": Method(VAConfig, VA, VAObjective),
    "mlp": Method(MLPConfig, Baseline, RolloutObjective),
    "node": Method(NODEConfig, Baseline, RolloutObjective),
    "maml": Method(MAMLConfig, Baseline, MAMLObjective),
    "va-vel": Method(VAConfig, VA, VAObjective, VELOCITY_AWARE),
    "mlp-vel": Method(MLPConfig, Baseline, RolloutObjective, VELOCITY_AWARE),
    "node-vel": Method(NODEConfig, Baseline, RolloutObjective, VELOCITY_AWARE),
    "maml-vel": Method(MAMLConfig, Baseline, MAMLObjective, VELOCITY_AWARE),
    "va-hist": Method(VAConfig, VA, VAObjective, HISTORY_AWARE, HISTORY_LENGTH),
    "mlp-hist": Method(MLPConfig, Baseline, RolloutObjective, HISTORY_AWARE, HISTORY_LENGTH),
    "node-hist": Method(NODEConfig, Baseline, RolloutObjective, HISTORY_AWARE, HISTORY_LENGTH),
    "maml-hist": Method(MAMLConfig, Baseline, MAMLObjective, HISTORY_AWARE, HISTORY_LENGTH),
}


def get_method(name: str) -> Method:
    if name not in METHODS:
        raise InputError(f"unknown method {name!r} (known: {', '.join(METHODS)})")
    return METHODS[name]


def method_of(config: Any) -> str:
    """The registry name of a model config (``VAConfig(motion_input=True)``: ``va-vel``)."""
    for name, method in METHODS.items():
        if method.describes(config):
            return name
    settings = "; ".join(f"{n}: {dict(m.setting)}" + "".join(f" ({f} any value but {_default(m.config, f)!r})"
                                                             for f in m.free)
                         for n, m in METHODS.items() if m.setting and m.config is type(config))
    raise InputError(f"{type(config).__name__} is not the config of a registered method (the history settings "
                     f"are those of the bare method or of {settings or 'none'})")


def _default(config: type, name: str) -> Any:
    return next(f.default for f in dataclasses.fields(config) if f.name == name)
