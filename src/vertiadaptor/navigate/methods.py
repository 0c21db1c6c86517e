"""The methods of the benchmark: a model of the shared interface plus when it adapts.

Adaptation modes (``--adapt``):

* ``once`` (VA*, MAML*): adapted once on the exploration drive before the trial;
* ``every:Ns`` (VA-dagger for N = 5): adapted once like ``once``, then re-adapted every N simulated
  seconds from its own driving of the last N seconds (``models.OnlineAdapter``, window = period);
* ``none``: the model's unadapted prior;
* ``rls`` (VA-double-dagger; adaptive va, va-vel and va-hist runs): adapted once like ``once`` (the VA* solve,
  ``models.RLSAdapter`` on the exploration drive), then updated by recursive least squares after every
  simulated step from the transition just driven (``models.RLSConfig``: forgetting, change detection).

The calibrated kinematic bicycle (``models.KinematicBicycle``, gains fitted on the exploration
drive) is the no-learning reference; it plans without terrain codes. The *privileged* method is the same
bicycle steering along the route's certified path (``guide="certificate"``: a way this robot has driven to the
goal, ``Route.certified_path``) instead of the benchmark's global path or the goal: the upper row of a
benchmark on certified routes.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Literal

from ..dataset.contract import Transitions
from ..errors import ConfigError, InputError
from ..models.adaptation.online import OnlineAdapter
from ..models.baselines.bicycle import REFERENCE, KinematicBicycle
from ..models.predictor import Adaptable, Predictor
from ..models.va.model import VA
from ..models.va.rls import RLSAdapter, RLSConfig
from .trial import ContinualAdapter

_EVERY = re.compile(r"^every:(\d+(?:\.\d+)?)s$")
PRIVILEGED = "privileged"
"""the name of the privileged method (:func:`privileged_method`)"""
GUIDES = {"global": "the goal, and the benchmark's global path when there is one",
          "certificate": "the route's certified path: the way from the start to the goal that this robot drove "
                         "from rest when the route was certified"}
"""what a method's planner steers for (``NavMethod.guide``), as its description says what it knows"""


@dataclasses.dataclass(frozen=True)
class AdaptMode:
    """When a method adapts during a trial (module docstring): ``kind``, and for ``every`` its re-adaptation
    period ``period_s`` (> 0 s; None for the others). The value of ``--adapt``, parsed once where the flag is read
    (``from_flag``; ``spec`` is its text)."""

    kind: Literal["once", "every", "none", "rls"]
    period_s: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("once", "every", "none", "rls") or (self.kind == "every") != (self.period_s is not None) \
                or (self.period_s is not None and not self.period_s > 0):
            raise ConfigError(f"adapt: kind {self.kind!r} with period {self.period_s!r} is not once, none, rls or "
                              "every with a period > 0 s", field="adapt")

    @classmethod
    def from_flag(cls, text: str) -> "AdaptMode":
        """``once``, ``none``, ``rls`` or ``every:Ns`` (N > 0 seconds); ConfigError otherwise."""
        if text in ("once", "none", "rls"):
            return cls(text)
        m = _EVERY.match(text)
        if m and float(m.group(1)) > 0:
            return cls("every", float(m.group(1)))
        raise ConfigError(f"adapt: {text!r} is not once, none, rls or every:Ns (e.g. every:5s)", field="adapt")

    @property
    def spec(self) -> str:
        """The flag's text: ``once``, ``none``, ``rls``, ``every:5s``."""
        return self.kind if self.period_s is None else f"every:{self.period_s:g}s"

    @property
    def suffix(self) -> str:
        """The table's name suffix: ``*`` (once), ``-dagger`` (every 5 s), ``-every<N>s``, ``-prior``,
        ``-ddagger`` (rls)."""
        if self.kind == "once":
            return "*"
        if self.kind == "none":
            return "-prior"
        if self.kind == "rls":
            return "-ddagger"
        return "-dagger" if self.period_s == 5.0 else f"-every{self.period_s:g}s"


@dataclasses.dataclass
class NavMethod:
    """A named method: ``model`` adapting per ``mode``; ``uses_terrain`` gives its planner the codes."""

    name: str
    model: Adaptable
    mode: AdaptMode
    uses_terrain: bool = True
    run: dict | None = None
    """where the model comes from (run directory, step, weights hash); None for the reference"""
    rls: RLSConfig = dataclasses.field(default_factory=RLSConfig)
    """the recursive least squares of mode ``rls`` (unused by the other modes)"""
    guide: str = "global"
    """what the planner steers for: ``global``, the benchmark's global path (``GuidanceConfig``; the goal without
    one), or ``certificate``, the route's certified path (certified routes only)"""

    def __post_init__(self) -> None:
        if self.guide not in GUIDES:
            raise ConfigError(f"{self.name}: guide must be one of {', '.join(GUIDES)}, got {self.guide!r}")
        if self.mode.kind == "rls" and not supports_rls(self.model):
            kind = f"{self.run['method']} run" if self.run else type(self.model).__name__
            why = "its coefficients are fixed (trained with adaptive=False)" if isinstance(self.model, VA) \
                else f"it is a {kind}"
            raise InputError(f"adapt rls updates the least-squares coefficients of an adaptive VA or va-vel "
                             f"run; {self.name}: {why}", self.run["path"] if self.run else None, field="adapt")

    def start(self, examples: Transitions, control_dt_s: float) -> tuple[Predictor, ContinualAdapter | None]:
        """The predictor a trial starts with and what updates it during the trial (None: nothing). For
        ``rls`` both are the :class:`~vertiadaptor.models.RLSAdapter` started at VA* on ``examples`` (at
        the prior without examples)."""
        if self.mode.kind == "rls":
            adapter = RLSAdapter(self.model, self.rls, examples if len(examples) else None)
            return adapter.predictor, adapter
        return self.initial_predictor(examples), self.online_adapter(control_dt_s)

    def initial_predictor(self, examples: Transitions) -> Predictor:
        """The predictor the trial starts with: the prior for ``none`` or without examples, else adapted."""
        if self.mode.kind == "none" or len(examples) == 0:
            return self.model.prior()
        return self.model.adapt(examples)

    def online_adapter(self, control_dt_s: float) -> OnlineAdapter | None:
        """For ``every``: re-adapt from the last period's transitions every period (the first time one
        period into the trial)."""
        if self.mode.kind != "every":
            return None
        steps = max(1, int(round(self.mode.period_s / control_dt_s)))
        return OnlineAdapter(self.model, window=steps, period=steps, min_samples=steps)

    def describe(self) -> dict:
        """What the trial files record of the method (resume compares it); ``rls`` for mode rls only, ``guide``
        and what it knows (``knows``) for a guide other than ``global``."""
        described = {"mode": self.mode.kind, "readapt_period_s": self.mode.period_s,
                     "uses_terrain": self.uses_terrain, "run": self.run}
        if self.guide != "global":
            described = {**described, "guide": self.guide, "knows": GUIDES[self.guide]}
        return {**described, "rls": dataclasses.asdict(self.rls)} if self.mode.kind == "rls" else described


def supports_rls(model: Adaptable) -> bool:
    """Whether ``model`` has least-squares coefficients for RLS: an adaptive VA or va-vel."""
    return isinstance(model, VA) and model.fixed_alpha is None


def bicycle_method() -> NavMethod:
    """The calibrated kinematic bicycle, fitted on the exploration drive, without terrain codes."""
    return NavMethod(REFERENCE, KinematicBicycle(), AdaptMode("once"), uses_terrain=False)


def privileged_method() -> NavMethod:
    """The calibrated bicycle (as :func:`bicycle_method`) steering along the route's certified path."""
    return NavMethod(PRIVILEGED, KinematicBicycle(), AdaptMode("once"), uses_terrain=False, guide="certificate")
