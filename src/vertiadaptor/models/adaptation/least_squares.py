"""Ridge least squares for the basis coefficients (paper Eq. 1, docs/design.md section 6).

alpha* = (<G, G> + lambda I)^-1 <G, y> with inner products as means over
samples of sums over the D outputs:

    <G_i, G_j> = 1/M sum_m sum_d G[m, i, d] G[m, j, d]
    <G_i, y>   = 1/M sum_m sum_d G[m, i, d] y[m, d]

G and y are expected already weighted per output dimension (the model divides
both by the training-set target scale, see ``normalization.py``), so the sum
over d is over dimensionless quantities. Sums are accumulated over chunks of
samples (memory independent of M); the solve is a Cholesky factorisation and
``cholesky_solve`` (no explicit inverse), differentiable in G and y.

The same solve with a matrix of right-hand sides (:func:`solve_ridge_columns`)
fits the MLP baseline's last layer in closed form (``last_layer.py``); :func:`ridge_cv` chooses a
ridge by contiguous cross-validation on a buffer (the MLP's last layer, VA's ``adaptation.rule = "cv"``); and
:func:`ridge_factor` gives recursive least squares its starting information
(``rls.py``), the ridge in sum form (:func:`sum_form_ridge`): this module is the package's only ridge solve and
the one meaning of lambda, the mean form above.

Degenerate data (no sample, or a Gram matrix that stays singular because the
ridge is 0 and the examples are too few or constant, or non-finite sums)
raises :class:`~vertiadaptor.errors.DegenerateDataError`, which names the
cause and the remedy, never a NaN.

Precision: the sums and the solve are in float64 whatever the dtype of G and y
(on their device, CPU or CUDA; autocast never lowers float64), and alpha comes
back in the dtype of the inputs. In float32, sums over hundreds of samples of
nearly collinear basis outputs lose the small eigenvalues of the Gram matrix,
and with them most digits of alpha (tested against a float64 oracle).
"""

from __future__ import annotations

import math
from typing import Sequence

import torch

from ...errors import DegenerateDataError

ACCUMULATE_DTYPE = torch.float64
"""dtype of the Gram and cross sums and of the Cholesky solve."""
RIDGE_FOLDS = 5
"""contiguous cross-validation folds of a buffer (fewer if it has fewer samples)"""


class GramAccumulator:
    """Running sums of G^T G and G^T y over samples, for any leading batch shape.

    add(G ``(..., M, k, D)``, y ``(..., M, D)``); the batch shape ``...`` must be
    the same on every call. The sums ``gram`` ``(..., k, k)`` and ``cross``
    ``(..., k)`` are float64 (differentiable: the cast is part of the graph);
    ``solve`` returns alpha ``(..., k)`` in the dtype of the inputs (the
    promotion of G's and y's dtypes).
    """

    def __init__(self) -> None:
        self.gram: torch.Tensor | None = None
        self.cross: torch.Tensor | None = None
        self.count = 0
        self.dtype: torch.dtype | None = None

    def add(self, G: torch.Tensor, y: torch.Tensor) -> None:
        if G.shape[:-2] != y.shape[:-1] or G.shape[-1] != y.shape[-1]:
            raise ValueError(f"G {tuple(G.shape)} and y {tuple(y.shape)} do not match (..., M, k, D) / (..., M, D)")
        dtype = torch.promote_types(G.dtype, y.dtype)
        self.dtype = dtype if self.dtype is None else torch.promote_types(self.dtype, dtype)
        G64, y64 = G.to(ACCUMULATE_DTYPE), y.to(ACCUMULATE_DTYPE)
        gram = torch.einsum("...mid,...mjd->...ij", G64, G64)
        cross = torch.einsum("...mid,...md->...i", G64, y64)
        self.gram = gram if self.gram is None else self.gram + gram
        self.cross = cross if self.cross is None else self.cross + cross
        self.count += G.shape[-3]

    def solve(self, ridge: float, center: torch.Tensor | None = None) -> torch.Tensor:
        """alpha = argmin mean ||G alpha - y||^2 + ridge ||alpha - center||^2 (``center`` ``(k,)`` or
        ``(..., k)``; None: zero)."""
        if self.count == 0 or self.gram is None or self.cross is None:
            raise DegenerateDataError("least squares needs at least one sample: give adaptation data (a buffer of "
                                      "at least one transition)")
        return solve_ridge(self.gram / self.count, self.cross / self.count, ridge, center).to(self.dtype)


def sum_form_ridge(ridge: float, samples: float) -> float:
    """The information ``samples * ridge`` (times I) that the ridge adds in sum form over ``samples`` transitions.

    ``ridge`` is lambda of the mean form that every solve here uses, argmin mean_m ||G_m alpha - y_m||^2 +
    lambda ||alpha - c||^2 (VA's training ``ridge``, its adaptation's ``VAConfig.adaptation_ridge``). Times
    the sample count that objective is the sum form sum_m ||G_m alpha - y_m||^2 + samples lambda ||alpha - c||^2,
    whose information matrix is sum_m G_m G_m^T + samples lambda I: what recursive least squares (``rls.py``)
    carries, for the M transitions of a buffer it starts from and for the n_0 its prior is worth."""
    return samples * ridge


def ridge_factor(gram: torch.Tensor, ridge: float) -> torch.Tensor:
    """Lower Cholesky factor L ``(..., k, k)`` of ``gram + ridge I`` (gram ``(..., k, k)``), in float64.

    With ``ridge > 0`` the matrix is positive definite for any finite data, so even a
    buffer of one sample or of identical samples factorises. Otherwise (a
    Gram that is singular to float64 precision with ``ridge == 0``: a pivot
    below ``k eps`` of the largest diagonal entry; or non-finite sums) this
    raises :class:`DegenerateDataError` instead of returning NaN or noise.
    """
    gram = gram.to(ACCUMULATE_DTYPE)
    k = gram.shape[-1]
    a = gram + ridge * torch.eye(k, dtype=gram.dtype, device=gram.device)
    chol, info = torch.linalg.cholesky_ex(a)
    pivots = torch.diagonal(chol, dim1=-2, dim2=-1).square()
    floor = k * torch.finfo(ACCUMULATE_DTYPE).eps * torch.diagonal(a, dim1=-2, dim2=-1).amax(-1, keepdim=True)
    if bool((info != 0).any()) or not bool((pivots > floor).all()):
        cause = "non-finite" if not bool(torch.isfinite(gram).all()) else "singular"
        raise DegenerateDataError(
            f"the Gram matrix + {ridge:g} I of the adaptation data is not positive definite: the basis outputs "
            f"on the examples are {cause} (e.g. too few or constant transitions); give more (and more varied) "
            "adaptation data or a larger ridge")
    return chol


def solve_ridge_columns(gram: torch.Tensor, cross: torch.Tensor, ridge: float,
                        center: torch.Tensor | None = None) -> torch.Tensor:
    """W = (gram + ridge I)^-1 (cross + ridge center) by Cholesky: gram ``(..., k, k)``, cross and center
    ``(..., k, o)`` (center None: zero), o right-hand sides sharing one factorisation.

    Factorises and solves in float64 (:func:`ridge_factor`); W comes back in the promoted dtype of ``gram``
    and ``cross``.
    """
    out_dtype = torch.promote_types(gram.dtype, cross.dtype)
    rhs = cross.to(ACCUMULATE_DTYPE)
    if center is not None:
        rhs = rhs + ridge * center.to(rhs)
    return torch.cholesky_solve(rhs, ridge_factor(gram, ridge)).to(out_dtype)


def solve_ridge(gram: torch.Tensor, cross: torch.Tensor, ridge: float,
                center: torch.Tensor | None = None) -> torch.Tensor:
    """alpha = (gram + ridge I)^-1 (cross + ridge center): gram ``(..., k, k)``, cross and center ``(..., k)``
    (:func:`solve_ridge_columns` with one right-hand side)."""
    column = None if center is None else center.to(cross.device).expand(cross.shape).unsqueeze(-1)
    return solve_ridge_columns(gram, cross.unsqueeze(-1), ridge, column).squeeze(-1)


def windowed_solutions(G: torch.Tensor, y: torch.Tensor, windows: torch.Tensor, ridge: float,
                       center: torch.Tensor | None = None) -> torch.Tensor:
    """The ridge solution (:meth:`GramAccumulator.solve`) of every window ``[lo, hi)`` of the samples G ``(M, k, D)``,
    y ``(M, D)``: windows ``(Q, 2)`` (0 <= lo < hi <= M) -> alpha ``(Q, k)``. The per-sample products are
    formed once and summed in float64 running sums, so each window's sums are one difference: a pass over the
    samples for every window, however many overlap (the recent-N fits along a drive)."""
    lo, hi = windows[:, 0].long(), windows[:, 1].long()
    if len(windows) and not (bool((lo >= 0).all()) and bool((lo < hi).all()) and bool((hi <= G.shape[0]).all())):
        raise ValueError(f"windows must satisfy 0 <= lo < hi <= {G.shape[0]}, got {windows.tolist()}")
    G64, y64 = G.to(ACCUMULATE_DTYPE), y.to(ACCUMULATE_DTYPE)
    zero = lambda x: torch.zeros_like(x[:1])  # noqa: E731 -- the running sums start at nothing
    gram = torch.einsum("mid,mjd->mij", G64, G64).cumsum(0)
    cross = torch.einsum("mid,md->mi", G64, y64).cumsum(0)
    gram, cross = torch.cat([zero(gram), gram]), torch.cat([zero(cross), cross])
    count = (hi - lo).to(ACCUMULATE_DTYPE)
    alpha = solve_ridge((gram[hi] - gram[lo]) / count[:, None, None], (cross[hi] - cross[lo]) / count[:, None],
                        ridge, center)
    return alpha.to(torch.promote_types(G.dtype, y.dtype))


def ridge_coefficients(G: torch.Tensor, y: torch.Tensor, ridge: float,
                       batch_size: int | None = 256) -> torch.Tensor:
    """alpha for precomputed G ``(..., M, k, D)`` and y ``(..., M, D)``, summed in chunks of ``batch_size``."""
    acc = GramAccumulator()
    M = G.shape[-3]
    step = M if not batch_size else batch_size
    for s in range(0, M, step):
        acc.add(G[..., s:s + step, :, :], y[..., s:s + step, :])
    return acc.solve(ridge)


def ridge_solve(feats: torch.Tensor, y: torch.Tensor, w0: torch.Tensor, lam: float) -> torch.Tensor:
    """``argmin_W sum ||feats W - y||^2 / M + lam ||W - w0||^2`` over M samples: feats ``(M, d)`` or ``(M, r, d)``
    (r rows a sample, e.g. VA's six DoFs), y ``(M, o)`` or ``(M, r, o)``, w0 ``(d, o)``; ``lam = inf`` gives
    ``w0``."""
    gram, cross = _sums(feats, y)
    return _ridge_from_sums(gram, cross, feats.shape[0], w0, lam)


def _sums(feats: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``F^T F`` ``(d, d)`` and ``F^T y`` ``(d, o)`` summed over samples and rows."""
    f, t = (feats[:, None], y[:, None]) if feats.dim() == 2 else (feats, y)
    return torch.einsum("mrd,mre->de", f, f), torch.einsum("mrd,mro->do", f, t)


def _ridge_from_sums(gram: torch.Tensor, cross: torch.Tensor, m: int, w0: torch.Tensor, lam: float) -> torch.Tensor:
    """:func:`ridge_solve` from the sums of :func:`_sums` over ``m`` samples."""
    if math.isinf(lam):
        return w0.clone()
    return solve_ridge_columns(gram / m, cross / m, lam, w0)


def ridge_cv(feats: torch.Tensor, y: torch.Tensor, w0: torch.Tensor, lambdas: Sequence[float],
             folds: int = RIDGE_FOLDS) -> tuple[float, list[float]]:
    """The lambda of ``lambdas`` with the lowest K-fold cross-validated loss of :func:`ridge_solve` (mean over
    held-out samples of the squared error summed over rows and outputs; folds contiguous in the sample order,
    ``K = min(folds, M)``), and every lambda's CV loss (ties: the larger lambda, the one closer to ``w0``).
    With one sample: the largest finite lambda, and no losses."""
    m = feats.shape[0]
    k = min(folds, m)
    if k < 2:
        finite = [lam for lam in lambdas if math.isfinite(lam)]
        return max(finite) if finite else math.inf, []
    parts = [(feats[idx], y[idx]) for idx in torch.arange(m, device=feats.device).tensor_split(k)]
    sums = [_sums(f, t) for f, t in parts]  # per fold, so each complement is total - fold
    gram, cross = sum(g for g, _ in sums), sum(c for _, c in sums)
    cv = []
    for lam in lambdas:
        err = 0.0
        for (f, t), (g, c) in zip(parts, sums):
            w = _ridge_from_sums(gram - g, cross - c, m - f.shape[0], w0, lam)
            err += float((f @ w - t).pow(2).sum())
        cv.append(err / m)
    best = min(range(len(cv)), key=lambda i: (cv[i], -lambdas[i]))
    return lambdas[best], cv
