"""Ridge least squares for the basis coefficients (paper Eq. 1, DESIGN.md section 6).

alpha* = (<G, G> + lambda I)^-1 <G, y> with inner products as means over
samples of sums over the D outputs:

    <G_i, G_j> = 1/M sum_m sum_d G[m, i, d] G[m, j, d]
    <G_i, y>   = 1/M sum_m sum_d G[m, i, d] y[m, d]

G and y are expected already weighted per output dimension (the model divides
both by the training-set target scale, see ``normalization.py``), so the sum
over d is over dimensionless quantities. Sums are accumulated over chunks of
samples (memory independent of M); the solve is a Cholesky factorisation and
``cholesky_solve`` (no explicit inverse), differentiable in G and y.

Precision: the sums and the solve are in float64 whatever the dtype of G and y
(on their device, CPU or CUDA; autocast never lowers float64), and alpha comes
back in the dtype of the inputs. In float32, sums over hundreds of samples of
nearly collinear basis outputs lose the small eigenvalues of the Gram matrix,
and with them most digits of alpha (tested against a float64 oracle).
"""

from __future__ import annotations

import torch

ACCUMULATE_DTYPE = torch.float64
"""dtype of the Gram and cross sums and of the Cholesky solve."""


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
            raise ValueError("least squares needs at least one sample")
        cross = self.cross / self.count
        if center is not None:
            cross = cross + ridge * center.to(cross)
        return solve_ridge(self.gram / self.count, cross, ridge).to(self.dtype)


def solve_ridge(gram: torch.Tensor, cross: torch.Tensor, ridge: float) -> torch.Tensor:
    """alpha = (gram + ridge I)^-1 cross by Cholesky. gram ``(..., k, k)``, cross ``(..., k)``.

    Factorises and solves in float64; alpha comes back in the promoted dtype of
    ``gram`` and ``cross``.

    With ``ridge > 0`` the matrix is positive definite for any data, so even a
    buffer of one sample or of identical samples gives a finite answer (the
    minimum-norm-like ridge solution). If the factorisation still fails
    (non-finite G, or ``ridge == 0`` with a singular Gram) this raises
    ``ValueError`` instead of returning NaN.
    """
    out_dtype = torch.promote_types(gram.dtype, cross.dtype)
    gram, cross = gram.to(ACCUMULATE_DTYPE), cross.to(ACCUMULATE_DTYPE)
    k = gram.shape[-1]
    eye = torch.eye(k, dtype=gram.dtype, device=gram.device)
    a = gram + ridge * eye
    chol, info = torch.linalg.cholesky_ex(a)
    if bool((info != 0).any()):
        raise ValueError(
            f"Gram matrix + {ridge:g} I is not positive definite (Cholesky failed at column "
            f"{int(info.max())}); the basis outputs on these examples are degenerate or non-finite")
    return torch.cholesky_solve(cross.unsqueeze(-1), chol).squeeze(-1).to(out_dtype)


def ridge_coefficients(G: torch.Tensor, y: torch.Tensor, ridge: float = 1e-3,
                       batch_size: int | None = 256) -> torch.Tensor:
    """alpha for precomputed G ``(..., M, k, D)`` and y ``(..., M, D)``, summed in chunks of ``batch_size``."""
    acc = GramAccumulator()
    M = G.shape[-3]
    step = M if not batch_size else batch_size
    for s in range(0, M, step):
        acc.add(G[..., s:s + step, :, :], y[..., s:s + step, :])
    return acc.solve(ridge)
