"""The compiled recursive-least-squares update (numba): one call absorbs one transition per problem.

``update_problems`` is the whole update of ``rls.RecursiveLeastSquares.update``
(its module docstring has the algebra): forgetting and the transition into the
information, the Cholesky solve for alpha, the trace cap, the innovation
statistic, the change test and the covariance reset, over float64 buffers the
caller allocated once. Single problems cost the call's overhead (~1-2 us), not
the O(k^3) arithmetic.

Compiled on first use and cached on disk where numba finds a writable place
(``NUMBA_CACHE_DIR``, else this package's ``__pycache__``, else the user's
cache directory); where none is writable (a read-only install and home) it is
compiled in memory in every process instead.
"""

from __future__ import annotations

import math

import numba
import numpy as np


def _compiled(function):
    """``numba.njit`` with the on-disk cache, or without it where numba finds no writable cache directory."""
    try:
        return numba.njit(cache=True)(function)
    except RuntimeError:  # numba: "cannot cache function ...: no locator available"
        return numba.njit(function)


@_compiled
def _cholesky(matrix: np.ndarray, factor: np.ndarray, reciprocal: np.ndarray) -> bool:
    """``factor`` ``(k, k)`` <- the lower Cholesky factor L of the SPD ``matrix`` (lower triangles read and
    written) and ``reciprocal`` ``(k,)`` <- 1 / diag(L); False where a pivot is not positive (or NaN)."""
    k = matrix.shape[0]
    for j in range(k):
        pivot = matrix[j, j]
        for m in range(j):
            pivot -= factor[j, m] * factor[j, m]
        if not pivot > 0.0:
            return False
        factor[j, j] = math.sqrt(pivot)
        reciprocal[j] = 1.0 / factor[j, j]
        for i in range(j + 1, k):
            value = matrix[i, j]
            for m in range(j):
                value -= factor[i, m] * factor[j, m]
            factor[i, j] = value * reciprocal[j]
    return True


@_compiled
def _cholesky_solve(factor: np.ndarray, reciprocal: np.ndarray, rhs: np.ndarray, out: np.ndarray) -> None:
    """``out`` ``(k,)`` <- (L L^T)^-1 ``rhs`` for the lower factor L (forward, then back substitution)."""
    k = factor.shape[0]
    for i in range(k):
        value = rhs[i]
        for m in range(i):
            value -= factor[i, m] * out[m]
        out[i] = value * reciprocal[i]
    for i in range(k - 1, -1, -1):
        value = out[i]
        for m in range(i + 1, k):
            value -= factor[m, i] * out[m]
        out[i] = value * reciprocal[i]


@_compiled
def _inverse_trace(factor: np.ndarray, reciprocal: np.ndarray, inverse: np.ndarray) -> float:
    """trace((L L^T)^-1) = ||L^-1||_F^2 for the lower factor L; ``inverse`` ``(k, k)`` is scratch (L^-1,
    lower triangle, row by row)."""
    k = factor.shape[0]
    total = 0.0
    for i in range(k):  # (L^-1)[i, j] = -sum_{m = j}^{i - 1} L[i, m] (L^-1)[m, j] / L[i, i] for j < i
        for j in range(i):
            value = 0.0
            for m in range(j, i):
                value -= factor[i, m] * inverse[m, j]
            inverse[i, j] = value * reciprocal[i]
            total += inverse[i, j] * inverse[i, j]
        inverse[i, i] = reciprocal[i]
        total += reciprocal[i] * reciprocal[i]
    return total


@_compiled
def update_problems(information: np.ndarray, eta: np.ndarray, alpha: np.ndarray, G: np.ndarray, y: np.ndarray,
                    valid: np.ndarray, forgetting: float, capped: bool, max_trace: float, detect: bool,
                    threshold: float, testing: bool, noise_weight: float, change_count: int,
                    noise_variance: np.ndarray, alarms: np.ndarray, changes: np.ndarray, changed: np.ndarray,
                    factor: np.ndarray, inverse: np.ndarray, work: np.ndarray) -> int:
    """Absorb transition b into problem b wherever ``valid[b]``; returns -1, or the first problem whose
    information is not positive definite (its update stopped there: the caller raises).

    State, updated in place (B problems): ``information`` ``(B, k, k)`` (Lambda, lower triangle), ``eta``
    ``(B, k)``, ``alpha`` ``(B, k)``; with ``detect``, the change test's ``noise_variance`` ``(B,)``,
    ``alarms`` ``(B,)`` (consecutive) and ``changes`` ``(B,)`` (detected so far), and ``changed`` ``(B,)``
    (out: a change detected now). Transition: ``G`` ``(B, k, D)``, ``y`` ``(B, D)``. ``capped``: the trace
    of P is capped at ``max_trace`` (and a reset goes back to ``P = max_trace / k I``). ``threshold``: the
    chi^2_D quantile; ``testing``: past the warm-up; ``noise_weight``: the noise estimate's step. Scratch:
    ``factor``, ``inverse`` ``(k, k)``, ``work`` ``(2, k)``.
    """
    B, k, D = G.shape
    for b in range(B):
        if not valid[b]:
            continue
        Lam, vec, a, g, target = information[b], eta[b], alpha[b], G[b], y[b]
        previous_alpha, reciprocal = work[0], work[1]
        for i in range(k):  # a loop, not a slice assignment: the slice takes numba seconds more to compile
            previous_alpha[i] = a[i]
        for i in range(k):  # Lambda <- f Lambda + G G^T (lower triangle), eta <- f eta + G y
            for j in range(i + 1):
                value = 0.0
                for d in range(D):
                    value += g[i, d] * g[j, d]
                Lam[i, j] = forgetting * Lam[i, j] + value
            value = 0.0
            for d in range(D):
                value += g[i, d] * target[d]
            vec[i] = forgetting * vec[i] + value
        if not _cholesky(Lam, factor, reciprocal):
            return b
        _cholesky_solve(factor, reciprocal, vec, a)  # alpha = Lambda^-1 eta
        if capped:
            trace = _inverse_trace(factor, reciprocal, inverse)
            if trace > max_trace:  # wind-up: Lambda and eta scaled up, P's trace down to the cap
                scale = trace / max_trace
                for i in range(k):
                    for j in range(i + 1):
                        Lam[i, j] *= scale
                    vec[i] *= scale
        if not detect:
            continue
        q = 0.0  # e . e' = e^T W^-1 e, the residuals before and after the update
        for d in range(D):
            before, after = target[d], target[d]
            for i in range(k):
                before -= g[i, d] * previous_alpha[i]
                after -= g[i, d] * a[i]
            q += before * after
        alarm = testing and q > threshold * noise_variance[b]
        count = alarms[b] + 1 if alarm else 0  # consecutive alarms; a passed test resets the count
        if count >= change_count:
            changed[b], count = True, 0
            changes[b] += 1
        alarms[b] = count
        if not alarm:  # alarms do not enter the noise estimate
            noise_variance[b] += noise_weight * (q / D - noise_variance[b])
        if changed[b]:  # covariance resetting: P = (max_trace / k) I, alpha kept
            prior = k / max_trace
            for i in range(k):
                for j in range(i + 1):
                    Lam[i, j] = prior if i == j else 0.0
                vec[i] = a[i] * prior
    return -1
