"""Configs of the paper's baselines (defaults: the paper's settings; ``baseline.py`` for the model).

:class:`BaselineConfig` holds what the three share: the network ``[24, h, h,
h, h, 6]`` and the fine-tuning settings, its ``adaptation``
(``adaptation_config.FineTuneAdaptation``; the MLP's ``MLPAdaptation``;
``fine_tuning.py``). The paper's configuration is the defaults; the *tuned*
one (``tuning_grids.py``) turns on options that are off by default:

* ``adaptation.holdout > 0``: the last, contiguous part of the buffer is held out
  (``holdout.py``); adaptation trains on the rest and stops on the held-out
  rollout loss, returning the best weights seen, the unadapted ones included;
* ``adaptation.solver = "ridge"`` (:class:`MLPConfig`): the last layer in closed
  form (``last_layer.py``);
* ``adaptation.pull``, ``adaptation.freeze_conditioning`` (the embedding
  compressors are not adapted);
* ``maml``: a budget of ``inner_steps``, the step count it was meta-trained for.
"""

from __future__ import annotations

import dataclasses
import functools
import typing
from typing import ClassVar

import torch

from ...errors import ConfigError
from ..adaptation.settings import FineTuneAdaptation, MLPAdaptation
from ..conditioning import STATE_DIM, ConditioningConfig
from ..va.model import VAConfig


@dataclasses.dataclass
class BaselineConfig(ConditioningConfig):
    """Architecture and adaptation settings shared by the baselines (defaults: the paper's); the inputs are
    VA's (:class:`~.conditioning.ConditioningConfig`, ``motion_input``: the ``-vel`` baselines)."""

    method: ClassVar[str]
    adapt_optimizer: ClassVar[type[torch.optim.Optimizer]] = torch.optim.Adam

    hidden: int = 313
    """hidden width; 313 = floor(64 sqrt 24), the width of one VA basis at k = 24"""
    hidden_layers: int = 4
    """hidden layers of the network"""
    adaptation: FineTuneAdaptation = dataclasses.field(default_factory=FineTuneAdaptation)
    """test-time fine-tuning settings (``adaptation_config.py``): optimiser, budget, early stop, holdout"""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.hidden < 1 or self.hidden_layers < 1:
            raise ConfigError(f"invalid {type(self).__name__}: need hidden, hidden_layers >= 1; got {self}")
        wants = typing.get_type_hints(type(self))["adaptation"]
        if type(self.adaptation) is not wants:
            raise ConfigError(f"adaptation of a {type(self).__name__} must be a {wants.__name__}, got "
                              f"{type(self.adaptation).__name__}", field="adaptation")

    @property
    def layer_sizes(self) -> list[int]:
        return [self.input_dim] + [self.hidden] * self.hidden_layers + [STATE_DIM]

    @classmethod
    def preset(cls, name: str) -> "BaselineConfig":
        """The width of one VA basis of the same preset; adaptation budgets: the paper's for ``paper``,
        /10 (at least 500) for ``demo``, /100 (at least 50) for ``tiny``."""
        va, paper = VAConfig.preset(name), cls().adaptation
        budget = {"paper": paper.steps, "demo": max(paper.steps // 10, 500),
                  "tiny": max(paper.steps // 100, 50)}[name]
        adaptation = dataclasses.replace(paper, steps=budget, window=50 if name == "paper" else 20)
        return cls(hidden=va.hidden_dim, hidden_layers=va.hidden_layers, embed_hidden=va.embed_hidden,
                   dt_s=va.dt_s, adaptation=adaptation, **cls._preset_extra(name))

    @classmethod
    def _preset_extra(cls, name: str) -> dict:
        return {}


@dataclasses.dataclass
class MLPConfig(BaselineConfig):
    """MLP: one step maps to the delta; adaptation fine-tunes the last layer."""

    method: ClassVar[str] = "mlp"

    adaptation: MLPAdaptation = dataclasses.field(default_factory=MLPAdaptation)
    """test-time fine-tuning of the last layer (``adaptation_config.py``): also its closed form, ``solver``"""


@dataclasses.dataclass
class NODEConfig(BaselineConfig):
    """Neural ODE: one network integrated by RK4; adaptation fine-tunes all weights."""

    method: ClassVar[str] = "node"

    adaptation: FineTuneAdaptation = dataclasses.field(default_factory=functools.partial(FineTuneAdaptation,
                                                                                         steps=500))
    """test-time fine-tuning settings (``adaptation_config.py``; the paper's budget: 500 steps)"""


@dataclasses.dataclass
class MAMLConfig(BaselineConfig):
    """First-order MAML over the MLP network; adaptation runs the inner SGD on all weights."""

    method: ClassVar[str] = "maml"
    adapt_optimizer: ClassVar[type[torch.optim.Optimizer]] = torch.optim.SGD

    adaptation: FineTuneAdaptation = dataclasses.field(default_factory=functools.partial(FineTuneAdaptation,
                                                                                         steps=20_000))
    """test-time fine-tuning settings (``adaptation_config.py``; the paper's budget: 20,000 steps; ``lr`` is also
    the inner SGD step of meta-training)"""
    inner_steps: int = 5
    """inner SGD steps per world during meta-training"""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.inner_steps < 1:
            raise ConfigError(f"inner_steps must be >= 1, got {self.inner_steps}")

    @classmethod
    def _preset_extra(cls, name: str) -> dict:
        return {"inner_steps": 2 if name == "tiny" else 5}
