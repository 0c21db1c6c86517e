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
"""

from __future__ import annotations

import torch



class GramAccumulator:
    """Running sums of G^T G and G^T y over samples, for any leading batch shape.

    add(G ``(..., M, k, D)``, y ``(..., M, D)``); the batch shape ``...`` must be
    the same on every call. ``solve`` returns alpha ``(..., k)``.
    """

    def __init__(self) -> None:
        self.gram: torch.Tensor | None = None
        self.cross: torch.Tensor | None = None
        self.count = 0

    def add(self, G: torch.Tensor, y: torch.Tensor) -> None:
        if G.shape[:-2] != y.shape[:-1] or G.shape[-1] != y.shape[-1]:
            raise ValueError(f"G {tuple(G.shape)} and y {tuple(y.shape)} do not match (..., M, k, D) / (..., M, D)")
        gram = torch.einsum("...mid,...mjd->...ij", G, G)
        cross = torch.einsum("...mid,...md->...i", G, y)
        self.gram = gram if self.gram is None else self.gram + gram
        self.cross = cross if self.cross is None else self.cross + cross
        self.count += G.shape[-3]

    def solve(self, ridge: float) -> torch.Tensor:
        if self.count == 0 or self.gram is None or self.cross is None:
            raise ValueError("least squares needs at least one sample")
        return solve_ridge(self.gram / self.count, self.cross / self.count, ridge)


def solve_ridge(gram: torch.Tensor, cross: torch.Tensor, ridge: float) -> torch.Tensor:
    """alpha = (gram + ridge I)^-1 cross by Cholesky. gram ``(..., k, k)``, cross ``(..., k)``.

    With ``ridge > 0`` the matrix is positive definite for any data, so even a
    buffer of one sample or of identical samples gives a finite answer (the
    minimum-norm-like ridge solution). If the factorisation still fails
    (non-finite G, or ``ridge == 0`` with a singular Gram) this raises
    ``ValueError`` instead of returning NaN.
    """
    k = gram.shape[-1]
    eye = torch.eye(k, dtype=gram.dtype, device=gram.device)
    a = gram + ridge * eye
    chol, info = torch.linalg.cholesky_ex(a)
    if bool((info != 0).any()):
        raise ValueError(
            f"Gram matrix + {ridge:g} I is not positive definite (Cholesky failed at column "
            f"{int(info.max())}); the basis outputs on these examples are degenerate or non-finite")
    return torch.cholesky_solve(cross.unsqueeze(-1), chol).squeeze(-1)


def ridge_coefficients(G: torch.Tensor, y: torch.Tensor, ridge: float = 1e-3,
                       batch_size: int | None = 256) -> torch.Tensor:
    """alpha for precomputed G ``(..., M, k, D)`` and y ``(..., M, D)``, summed in chunks of ``batch_size``."""
    acc = GramAccumulator()
    M = G.shape[-3]
    step = M if not batch_size else batch_size
    for s in range(0, M, step):
        acc.add(G[..., s:s + step, :, :], y[..., s:s + step, :])
    return acc.solve(ridge)
