"""Test-time adaptation settings: one frozen type per method family, the ``adaptation`` field of its config.

A trained model adapts per ``config.adaptation`` and nothing else of its config
changes at test time, so one trained model is evaluated under several settings
(``model.with_adaptation(adaptation)``: the same weights, another
``adaptation``; ``predictor.adapting_view``):

* :class:`VAAdaptation` (VA and its variants, and RLS): the ridge of the least
  squares (None: the training ridge; ``VAConfig.adaptation_ridge`` resolves
  it), its centre, the rule that sets them, and the rollout-consistent
  iterations after the solve;
* :class:`FineTuneAdaptation` (the gradient baselines ``node``, ``maml``) and
  :class:`MLPAdaptation` (``mlp``: also its closed-form last layer): the
  fine-tuning's optimiser settings, early stop and holdout.

The defaults are the paper's. Errors name the field as its command-line flag
does (``adaptation.ridge``). Runs and tuned settings saved before the settings
were one field name them ``adapt_*`` flat in the model's config
(:data:`FLAT_NAMES`); :func:`from_flat_names` converts such a mapping.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Literal, Mapping

from ...devices import Precision
from ...errors import ConfigError


def _count(value: Any, name: str, at_least: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < at_least:
        raise ConfigError(f"adaptation.{name} must be an integer >= {at_least}, got {value!r}",
                          field=f"adaptation.{name}")


def _choice(value: Any, name: str, options: tuple[str, ...]) -> None:
    if value not in options:
        raise ConfigError(f"adaptation.{name} must be one of {', '.join(map(repr, options))}, got {value!r}",
                          field=f"adaptation.{name}")


def _number(value: Any, name: str, low: float, high: float = math.inf, *, open_low: bool = False,
            open_high: bool = False) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and \
        (low < value if open_low else low <= value) and (value < high if open_high else value <= high)
    if not ok:
        where = f"{'(' if open_low else '['}{low:g}, {high:g}{')' if open_high else ']'}"
        raise ConfigError(f"adaptation.{name} must be a number in {where}, got {value!r}", field=f"adaptation.{name}")


@dataclasses.dataclass(frozen=True)
class VAAdaptation:
    """How a VA adapts its coefficients to a buffer (defaults: the paper's one ridge solve towards zero)."""

    ridge: float | None = None
    """lambda of the least squares' mean form (``least_squares.py``; RLS's prior information is derived from it):
    None: the training ridge, ``VAConfig.ridge``"""
    centre: Literal["zero", "prior"] = "zero"
    """what the ridge pulls alpha towards: zero (the paper's; training always uses it) or the prior coefficients,
    alpha = (<G, G> + lambda I)^-1 (<G, y> + lambda alpha_prior), Bayesian linear regression with the pooled
    training fit as the prior mean"""
    rule: Literal["fixed", "cv"] = "fixed"
    """how the ridge and centre are set: fixed (``ridge`` and ``centre``) or cv, chosen on each buffer: lambda
    among ``tuning_grids.RIDGE_LAMBDAS`` (inf: the centre itself) and the centre with the lowest 5-fold
    contiguous cross-validated one-step loss, the rule of the MLP's ridge layer"""
    rollout_steps: int = 0
    """Levenberg-Marquardt iterations on the buffer's multi-step pose MSE after the least-squares solve
    (``rollout_fit.py``; 0: the paper's one-step solve only)"""
    rollout_horizon: int = 8
    """steps of the buffer's rollout windows those iterations fit (the evaluation's default horizon)"""
    precision: Precision = "fp32"
    """the precision of the bases' matrix products over the buffer (``devices.py``; auto: bf16 where the device
    multiplies it in hardware): the regressors come out in float32 from bf16 products, the Gram sums, the solves
    and the rollout fit's algebra stay float64; RLS's updates too. fp32 (the default) is the same computation on
    every CPU kind; the predictor that comes out evaluates in its own precision either way"""

    def __post_init__(self) -> None:
        _choice(self.precision, "precision", ("auto", "fp32", "bf16"))
        if self.ridge is not None:
            _number(self.ridge, "ridge", 0.0)
        _choice(self.centre, "centre", ("zero", "prior"))
        _choice(self.rule, "rule", ("fixed", "cv"))
        _count(self.rollout_steps, "rollout_steps", 0)
        _count(self.rollout_horizon, "rollout_horizon", 1)


@dataclasses.dataclass(frozen=True)
class FineTuneAdaptation:
    """How a baseline fine-tunes on a buffer (``fine_tuning.py``; defaults: the paper's, with the MLP's budget)."""

    lr: float = 5e-3
    """learning rate (MAML: also the inner SGD step of meta-training)"""
    steps: int = 40_000
    """step budget (the paper's: mlp 40,000, node 500, maml 20,000)"""
    window: int = 50
    """early stop: compare the mean example loss of consecutive windows of this many steps"""
    tol: float = 1e-3
    """early stop when a window's mean loss improves on the previous one's by less than this fraction"""
    holdout: float = 0.0
    """fraction of the buffer (its last, contiguous part) held out: > 0 trains on the rest, checks the held-out
    rollout loss every ``window`` steps and returns the best weights seen (the unadapted model included)"""
    holdout_horizon: int = 8
    """steps of the held-out rollouts (one from every held-out step; shorter if the held-out part is)"""
    patience: int = 3
    """with a holdout: stop after this many checks in a row without a held-out improvement"""
    pull: float = 0.0
    """L2 pull towards the trained weights: adds pull * sum ||p - p_trained||^2 over the adapted weights"""
    freeze_conditioning: bool = False
    """do not adapt the embedding compressors (conditioning.*)"""

    def __post_init__(self) -> None:
        _number(self.lr, "lr", 0.0, open_low=True)
        _count(self.steps, "steps", 0)
        _count(self.window, "window", 1)
        _number(self.tol, "tol", 0.0)
        _number(self.holdout, "holdout", 0.0, 1.0, open_high=True)
        _count(self.holdout_horizon, "holdout_horizon", 1)
        _count(self.patience, "patience", 1)
        _number(self.pull, "pull", 0.0, open_high=True)
        if not isinstance(self.freeze_conditioning, bool):
            raise ConfigError(f"adaptation.freeze_conditioning must be true or false, got "
                              f"{self.freeze_conditioning!r}", field="adaptation.freeze_conditioning")


@dataclasses.dataclass(frozen=True)
class MLPAdaptation(FineTuneAdaptation):
    """The MLP's fine-tuning of its last layer: by gradient steps or in closed form."""

    solver: Literal["adam", "ridge"] = "adam"
    """adam (gradient steps) or ridge (closed form towards the trained layer, lambda by cross-validation over
    contiguous folds of the buffer; ``last_layer.py``)"""

    def __post_init__(self) -> None:
        super().__post_init__()
        _choice(self.solver, "solver", ("adam", "ridge"))


FLAT_NAMES = {"adapt_ridge": "ridge", "adapt_towards_prior": "centre", "adapt_ridge_rule": "rule",
              "adapt_rollout_steps": "rollout_steps", "adapt_rollout_horizon": "rollout_horizon",
              "adapt_lr": "lr", "adapt_steps": "steps", "adapt_window": "window", "adapt_tol": "tol",
              "adapt_holdout": "holdout", "adapt_holdout_horizon": "holdout_horizon", "adapt_patience": "patience",
              "adapt_pull": "pull", "adapt_freeze_conditioning": "freeze_conditioning", "adapt_solver": "solver"}
"""the name of each adaptation setting as saved flat in a model config before it was one field -> its name now"""


ADDED_VA_FIELDS = {"precision": "fp32"}
"""each :class:`VAAdaptation` setting added after runs were recorded without it -> what those runs adapted with"""


def with_added_fields(values: Mapping[str, Any]) -> Mapping[str, Any]:
    """VA adaptation settings as a run recorded them (names now), with every :data:`ADDED_VA_FIELDS` setting the
    record lacks at its value from before it existed; ``values`` itself when nothing is added (a baseline's
    settings, or a record that has them all)."""
    names = {f.name for f in dataclasses.fields(VAAdaptation)}
    missing = {k: v for k, v in ADDED_VA_FIELDS.items() if k not in values}
    return {**values, **missing} if missing and set(values) <= names else values


def from_flat_names(values: Mapping[str, Any]) -> dict[str, Any]:
    """Adaptation settings under their flat names (:data:`FLAT_NAMES`; ``adapt_towards_prior`` a bool) under
    their names now (``centre``: ``"prior"`` for true, ``"zero"`` for false); other names are kept as they are,
    for the type to check."""
    out = {}
    for name, value in values.items():
        if name == "adapt_towards_prior" and isinstance(value, bool):
            value = "prior" if value else "zero"
        out[FLAT_NAMES.get(name, name)] = value
    return out
