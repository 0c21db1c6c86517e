"""Summaries over seeds x worlds and paired differences with a 95% t interval."""

from __future__ import annotations

import math

import numpy as np
import scipy.stats


def summary(values: list[float]) -> dict:
    """Mean, sample standard deviation (0 for one value) and count of ``values``."""
    a = np.asarray(values, float)
    return {"mean": float(a.mean()), "std": float(a.std(ddof=1)) if len(a) > 1 else 0.0, "n": len(a)}


def paired(diffs: list[float]) -> dict:
    """Mean of per-world differences with a 95% t interval."""
    d = np.asarray(diffs, float)
    half = float(scipy.stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / math.sqrt(len(d))) if len(d) > 1 else math.nan
    return {"mean": float(d.mean()), "ci95": [float(d.mean()) - half, float(d.mean()) + half], "n": len(d)}
