"""Sliced-Wasserstein distance, hand-written in torch (differentiable).

    SW_p^p(mu, nu) = E_{theta ~ U(S^{d-1})} [ W_p^p(theta#mu, theta#nu) ]

estimated with L unit-norm projections. For empirical measures with uniform
weights the 1-D ``W_p^p`` is exact: for equal sample counts it is the mean of
``|sort(x theta)_i - sort(y theta)_i|^p``; for unequal counts the two quantile
functions are compared piecewise on the merged grid of their CDF levels.

Returns the **p-th power** SW_p^p (the SWAE loss, Kolouri et al. 2018).
POT's ``ot.sliced.sliced_wasserstein_distance`` returns SW_p = (SW_p^p)^(1/p)
with the same normalisation (mean over projections), so
``ours == pot ** p`` on the same projections (tested).
"""

from __future__ import annotations

import torch


def random_projections(dim: int, num: int, generator: torch.Generator | None = None,
                       device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(dim, num) projections drawn uniformly on the unit sphere S^{dim-1} (columns unit norm)."""
    gen_device = generator.device if generator is not None else device
    theta = torch.randn(dim, num, generator=generator, device=gen_device, dtype=dtype).to(device)
    return theta / theta.norm(dim=0, keepdim=True)


def wasserstein_1d(u: torch.Tensor, v: torch.Tensor, p: float = 2.0) -> torch.Tensor:
    """W_p^p between the empirical measures of the columns: u (N, L), v (M, L) -> (L,).

    Uniform weights; exact for any N, M (quantile functions on the merged CDF grid).
    """
    if u.ndim != 2 or v.ndim != 2 or u.shape[1] != v.shape[1]:
        raise ValueError(f"wasserstein_1d needs (N, L) and (M, L), got {tuple(u.shape)} and {tuple(v.shape)}")
    us, _ = torch.sort(u, dim=0)
    vs, _ = torch.sort(v, dim=0)
    n, m = us.shape[0], vs.shape[0]
    if n == m:
        return (us - vs).abs().pow(p).mean(0)
    # Merged CDF levels: quantile function of u is us[k] on ((k)/n, (k+1)/n].
    levels = torch.cat([torch.arange(1, n + 1, device=u.device, dtype=u.dtype) / n,
                        torch.arange(1, m + 1, device=u.device, dtype=u.dtype) / m]).sort().values
    widths = torch.diff(levels, prepend=levels.new_zeros(1))
    mid = levels - widths / 2  # a point inside each interval of the merged grid
    iu = torch.clamp(torch.ceil(mid * n).long() - 1, 0, n - 1)
    iv = torch.clamp(torch.ceil(mid * m).long() - 1, 0, m - 1)
    diff = (us[iu] - vs[iv]).abs().pow(p)  # (n + m, L)
    return (widths[:, None] * diff).sum(0)


def sliced_wasserstein(x: torch.Tensor, y: torch.Tensor, projections: torch.Tensor | None = None,
                       num_projections: int = 128, p: float = 2.0,
                       generator: torch.Generator | None = None) -> torch.Tensor:
    """SW_p^p between samples x (N, d) and y (M, d): a scalar tensor, differentiable in x and y.

    ``projections`` (d, L) are used as given (normalise them yourself for the
    textbook definition); otherwise ``num_projections`` fresh unit directions
    are drawn from ``generator``.
    """
    if x.ndim != 2 or y.ndim != 2 or x.shape[1] != y.shape[1]:
        raise ValueError(f"sliced_wasserstein needs (N, d) and (M, d), got {tuple(x.shape)} and {tuple(y.shape)}")
    if projections is None:
        projections = random_projections(x.shape[1], num_projections, generator, x.device, x.dtype)
    elif projections.ndim != 2 or projections.shape[0] != x.shape[1]:
        raise ValueError(f"projections must be (d={x.shape[1]}, L), got {tuple(projections.shape)}")
    projections = projections.to(x.dtype)
    return wasserstein_1d(x @ projections, y @ projections, p).mean()
