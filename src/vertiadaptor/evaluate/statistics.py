"""Summaries over seeds x worlds, paired differences with a 95% t interval, Holm's correction over a table, the
Wilson interval of a success rate and the exact McNemar test of paired successes."""

from __future__ import annotations

import math
from typing import Iterable

import numpy as np
import scipy.stats

ALPHA = 0.05
"""family-wise error rate of :func:`holm`, and 1 - the intervals' coverage"""
Z95 = 1.959964
"""the standard normal's 97.5 % quantile: a two-sided 95 % interval"""


def summary(values: list[float]) -> dict:
    """Mean, sample standard deviation (0 for one value) and count of ``values``."""
    a = np.asarray(values, float)
    return {"mean": float(a.mean()), "std": float(a.std(ddof=1)) if len(a) > 1 else 0.0, "n": len(a)}


def paired(diffs: list[float]) -> dict:
    """Mean of per-world differences with a 95% t interval and the two-sided p of the paired t test (NaN for
    fewer than two differences; 0 where every difference is the same non-zero value, 1 where all are zero)."""
    d = np.asarray(diffs, float)
    n, mean = len(d), float(d.mean())
    if n < 2:
        return {"mean": mean, "ci95": [math.nan, math.nan], "n": n, "p": math.nan}
    se = float(d.std(ddof=1) / math.sqrt(n))
    half = float(scipy.stats.t.ppf(1 - ALPHA / 2, n - 1) * se)
    p = float(2 * scipy.stats.t.sf(abs(mean) / se, n - 1)) if se > 0 else float(mean == 0.0)
    return {"mean": mean, "ci95": [mean - half, mean + half], "n": n, "p": p}


def holm(intervals: Iterable[dict], alpha: float = ALPHA) -> int:
    """Holm's step-down correction over one table's :func:`paired` entries: sets each entry's ``holm`` to whether
    its difference survives at family-wise error ``alpha`` and returns how many intervals the family holds: those
    with a p value (an entry of one world has neither interval nor p, is no test and never survives)."""
    entries = list(intervals)
    ranked = sorted((e for e in entries if not math.isnan(e["p"])), key=lambda e: e["p"])
    for e in entries:
        e["holm"] = False
    for i, e in enumerate(ranked):
        if e["p"] > alpha / (len(ranked) - i):
            break
        e["holm"] = True
    return len(ranked)


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a success rate k/n: centre (k + z²/2) / (n + z²), half-width
    z sqrt(k (n - k) / n + z²/4) / (n + z²), clipped to [0, 1]."""
    if n < 1 or not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n and n >= 1, got k = {k}, n = {n}")
    centre = (k + z * z / 2) / (n + z * z)
    half = z * math.sqrt(k * (n - k) / n + z * z / 4) / (n + z * z)
    return max(0.0, centre - half), min(1.0, centre + half)


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p of paired binary outcomes from the discordant counts: ``b`` pairs where only
    the first succeeded, ``c`` where only the second did. Under equal success chances b ~ Binomial(b + c, 1/2),
    so p = min(1, 2 sum_{i <= min(b, c)} C(b + c, i) / 2^(b + c)) (1 without a discordant pair); exact
    integers up to the one division."""
    if b < 0 or c < 0 or int(b) != b or int(c) != c:
        raise ValueError(f"need whole counts b, c >= 0, got b = {b}, c = {c}")
    n = int(b) + int(c)
    tail = sum(math.comb(n, i) for i in range(min(int(b), int(c)) + 1))
    return min(1.0, 2 * tail / 2 ** n)
