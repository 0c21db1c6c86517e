"""Configs of the paper's baselines (defaults: the paper's settings; ``baseline.py`` for the model).

:class:`BaselineConfig` holds what the three share: the network ``[24, h, h,
h, h, 6]`` and the fine-tuning settings (``fine_tuning.py``). The paper's
configuration is the defaults; the *tuned* one (``tuning_grids.py``) turns on
options that are off by default:

* ``adapt_holdout > 0``: the last, contiguous part of the buffer is held out
  (``holdout.py``); adaptation trains on the rest and stops on the held-out
  rollout loss, returning the best weights seen, the unadapted ones included;
* ``adapt_solver = "ridge"`` (:class:`MLPConfig`): the last layer in closed
  form (``last_layer.py``);
* ``adapt_pull``, ``adapt_freeze_conditioning`` (the embedding compressors
  are not adapted);
* ``maml``: a budget of ``inner_steps``, the step count it was meta-trained for.
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar, Literal

import torch

from ..errors import ConfigError
from .conditioning import STATE_DIM, ConditioningConfig
from .va import VAConfig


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
    adapt_lr: float = 5e-3
    """adaptation learning rate"""
    adapt_steps: int = 40_000
    """adaptation step budget (the paper's: mlp 40,000, node 500, maml 20,000)"""
    adapt_window: int = 50
    """early stop: compare the mean example loss of consecutive windows of this many steps"""
    adapt_tol: float = 1e-3
    """early stop when a window's mean loss improves on the previous one's by less than this fraction"""
    adapt_holdout: float = 0.0
    """fraction of the buffer (its last, contiguous part) held out: > 0 trains on the rest, checks the held-out
    rollout loss every adapt_window steps and returns the best weights seen (the unadapted model included)"""
    adapt_holdout_horizon: int = 8
    """steps of the held-out rollouts (one from every held-out step; shorter if the held-out part is)"""
    adapt_patience: int = 3
    """with a holdout: stop after this many checks in a row without a held-out improvement"""
    adapt_pull: float = 0.0
    """L2 pull towards the trained weights: adds adapt_pull * sum ||p - p_trained||^2 over the adapted weights"""
    adapt_freeze_conditioning: bool = False
    """do not adapt the embedding compressors (conditioning.*)"""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.hidden < 1 or self.hidden_layers < 1 or self.adapt_lr <= 0 or self.adapt_window < 1 \
                or self.adapt_tol < 0 or self.adapt_steps < 0:
            raise ConfigError(f"invalid {type(self).__name__}: need hidden, hidden_layers, adapt_window >= 1, "
                              f"adapt_lr > 0, adapt_tol, adapt_steps >= 0; got {self}")
        if not 0.0 <= self.adapt_holdout < 1.0 or self.adapt_holdout_horizon < 1 or self.adapt_patience < 1 \
                or not 0.0 <= self.adapt_pull < math.inf:
            raise ConfigError(f"invalid {type(self).__name__}: need 0 <= adapt_holdout < 1, adapt_holdout_horizon, "
                              f"adapt_patience >= 1 and a finite adapt_pull >= 0; got adapt_holdout="
                              f"{self.adapt_holdout}, adapt_holdout_horizon={self.adapt_holdout_horizon}, "
                              f"adapt_patience={self.adapt_patience}, adapt_pull={self.adapt_pull}")

    @property
    def layer_sizes(self) -> list[int]:
        return [self.input_dim] + [self.hidden] * self.hidden_layers + [STATE_DIM]

    @classmethod
    def preset(cls, name: str) -> "BaselineConfig":
        """The width of one VA basis of the same preset; adaptation budgets: the paper's for ``paper``,
        /10 (at least 500) for ``demo``, /100 (at least 50) for ``tiny``."""
        va = VAConfig.preset(name)
        paper = cls().adapt_steps
        budget = {"paper": paper, "demo": max(paper // 10, 500), "tiny": max(paper // 100, 50)}[name]
        return cls(hidden=va.hidden_dim, hidden_layers=va.hidden_layers, embed_hidden=va.embed_hidden,
                   dt_s=va.dt_s, adapt_steps=budget, adapt_window=50 if name == "paper" else 20,
                   **cls._preset_extra(name))

    @classmethod
    def _preset_extra(cls, name: str) -> dict:
        return {}


@dataclasses.dataclass
class MLPConfig(BaselineConfig):
    """MLP: one step maps to the delta; adaptation fine-tunes the last layer."""

    method: ClassVar[str] = "mlp"

    adapt_solver: Literal["adam", "ridge"] = "adam"
    """last-layer adaptation: adam (gradient steps) or ridge (closed form towards the trained layer, lambda by
    cross-validation over contiguous folds of the buffer)"""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.adapt_solver not in ("adam", "ridge"):
            raise ConfigError(f"adapt_solver must be adam or ridge, got {self.adapt_solver!r}")


@dataclasses.dataclass
class NODEConfig(BaselineConfig):
    """Neural ODE: one network integrated by RK4; adaptation fine-tunes all weights."""

    method: ClassVar[str] = "node"

    adapt_steps: int = 500
    """adaptation step budget (the paper's: 500)"""


@dataclasses.dataclass
class MAMLConfig(BaselineConfig):
    """First-order MAML over the MLP network; adaptation runs the inner SGD on all weights."""

    method: ClassVar[str] = "maml"
    adapt_optimizer: ClassVar[type[torch.optim.Optimizer]] = torch.optim.SGD

    adapt_steps: int = 20_000
    """adaptation step budget (the paper's: 20,000)"""
    inner_steps: int = 5
    """inner SGD steps per world during meta-training"""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.inner_steps < 1:
            raise ConfigError(f"inner_steps must be >= 1, got {self.inner_steps}")

    @classmethod
    def _preset_extra(cls, name: str) -> dict:
        return {"inner_steps": 2 if name == "tiny" else 5}
