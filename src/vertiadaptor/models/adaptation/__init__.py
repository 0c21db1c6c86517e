"""Adaptation machinery that no one method owns: ridge least squares and its Gram accumulation
(``least_squares``), the Gauss-Newton fit of the rollout loss (``rollout_fit``), the held-out tail that can
reject an adaptation (``holdout``), the ridge output layer and gradient fine-tuning of the baselines
(``last_layer``, ``fine_tuning``), periodic re-adaptation along a drive (``online``) and the test-time
settings of each method family (``settings``: the ``adaptation`` field of a model's config)."""

from .online import OnlineAdapter
from .settings import FineTuneAdaptation, MLPAdaptation, VAAdaptation

__all__ = ["OnlineAdapter", "FineTuneAdaptation", "MLPAdaptation", "VAAdaptation"]
