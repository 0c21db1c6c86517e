"""The tuned adaptation settings of every method: the one place that defines the tuning grids.

``evaluate.tuning.tune_adaptation`` picks, per trained run, the point of
:data:`TUNED_GRIDS` with the lowest query MSE on the validation worlds; the
MLP's closed-form last layer chooses its ridge lambda among
:data:`RIDGE_LAMBDAS` by cross-validation on the buffer (``last_layer.py``).
A grid's keys are fields of the method's adaptation settings (the config's
``adaptation``, ``adaptation_config.py``); a value that another field of the
trained model's config holds (maml's ``inner_steps``, saved in ``model.json``)
is referred to with :class:`SameAs` instead of repeated.

Grids (a list is a set of candidates, anything else a fixed value, a
:class:`SameAs` a copy of another field of the trained model's config):

* ``mlp``: ``solver = "ridge"`` (closed-form last layer towards the
  trained one; lambda by 5-fold contiguous cross-validation over
  :data:`RIDGE_LAMBDAS`, inside ``Baseline.adapt``, so nothing to grid), with
  and without a 20% holdout that can reject the ridge layer for the trained
  one (``holdout`` in {0, 0.2}). Two candidates, milliseconds each.
* ``node``: 20% holdout (stop on its 8-step rollout loss, keep the best
  weights, the prior included), compressors frozen (the 2 x 64 -> 8 embedding
  MLPs are what carries across terrains; adapting them on one buffer fits
  that buffer's terrain), an L2 pull of 1e-3 towards the trained weights,
  Adam lr in {1e-4, 3e-4, 1e-3} (the paper's 5e-3 leaves the prior within
  tens of steps) and budgets {100, 500} (500 = the paper's). Six candidates.
  The pull was measured, not gridded (synthetic family, a demo-width NODE
  trained 300 steps, two unseen worlds, 281-transition buffers, the other
  settings as here, 500 steps): query MSE 1.31e-3 / 1.28e-3 / 1.35e-3 /
  2.20e-3 at pull 0 / 1e-3 / 1e-2 / 1e-1 with lr 3e-4 (prior 1.12e-2; lr 1e-3
  worse at every pull, held-out best at ~230 of 500 steps, ~490 at lr 3e-4):
  1e-3 costs nothing where adaptation helps and bounds the drift where it
  does not (the holdout is the main guard there). Cost: at most 1,800 steps
  per validation world, fewer with the held-out stop; a demo-width NODE step
  on 281 transitions takes 20-50 ms (1 torch thread, or 2 on an idle 2-core
  machine; with 2 threads on cores shared with other jobs, 1.5 s).
* ``maml``: the meta-trained inner loop as a budget (``steps =
  inner_steps``: what MAML was meta-trained to do), 20% holdout (the prior
  and the adapted weights are the two candidates), SGD lr in {2.5e-3, 5e-3,
  1e-2} (5e-3 = the meta-training inner lr). Three cheap candidates.
* ``va``, given the same care as the baselines, and chosen where they
  are, on each buffer: the ridge rule, the paper's (the trained lambda,
  1e-3, towards zero) or cross-validation on the buffer
  (``rule = "cv"``: lambda among :data:`RIDGE_LAMBDAS` and the
  centre, zero or the prior, by the contiguous 5-fold rule of the MLP's ridge
  layer; inf keeps the prior, as the baselines' holdout can), each with and
  without :data:`ROLLOUT_STEPS` Levenberg-Marquardt iterations on the
  buffer's 8-step rollout MSE (``rollout_steps``, ``rollout_fit.py``).
  Four candidates: the validation worlds choose the rule, each buffer its
  lambda. (A lambda chosen on the validation worlds of one robot did not
  carry to another: docs/results.md.) RLS (``rls.py``) starts from the
  trained lambda and centre (``VAConfig.adaptation_ridge``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any


@dataclasses.dataclass(frozen=True)
class SameAs:
    """A grid value that copies the field ``field`` of the model's config (e.g. maml's budget = ``inner_steps``)."""

    field: str


ROLLOUT_STEPS = 3
"""Levenberg-Marquardt iterations of VA's rollout-consistent candidates (``rollout_fit.py``)"""
RLS_FORGETTING = (0.95, 0.98, 0.99, 0.995, 1.0)
"""forgetting factors of VA-double-dagger's tuned configuration under the streaming protocol (memory 2 s, 5 s,
10 s, 20 s at 10 Hz, and none): the validation worlds' drives choose one (``evaluate.streaming.tune_forgetting``)"""
RIDGE_LAMBDAS = (*(10.0 ** e for e in range(-6, 4)), math.inf)
"""lambda grid of the MLP's ridge last layer: 1e-6 .. 1e3, one per decade, and inf (= the trained layer)"""

_NODE = {"holdout": 0.2, "freeze_conditioning": True, "pull": 1e-3, "lr": [1e-4, 3e-4, 1e-3], "steps": [100, 500]}
_VA = {"rule": ["fixed", "cv"], "rollout_steps": [0, ROLLOUT_STEPS]}

_MLP = {"solver": "ridge", "holdout": [0.0, 0.2]}
_MAML = {"steps": SameAs("inner_steps"), "holdout": 0.2, "lr": [2.5e-3, 5e-3, 1e-2]}

TUNED_GRIDS: dict[str, dict[str, Any]] = {
    "mlp": _MLP,
    "node": _NODE,
    "maml": _MAML,
    "va": _VA,
    **{f"{name}{variant}": grid for name, grid in (("mlp", _MLP), ("node", _NODE), ("maml", _MAML), ("va", _VA))
       for variant in ("-vel", "-hist")},
}
"""the tuned configuration of each registered method (module docstring); a method with history inputs (``-vel``,
``-hist``) is tuned on the grid of its pose-only one"""
