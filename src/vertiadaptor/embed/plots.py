"""Figures for ``vertiadaptor embed show``: reconstructions and a PCA of the codes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..worlds.classes import CLASSES, PALETTE

LEVEL_COLOURS = {"low": "tab:green", "medium": "tab:orange", "high": "tab:red"}


def _figure(figsize):
    from matplotlib.figure import Figure  # no pyplot: no global backend state (Agg canvas)

    return Figure(figsize=figsize, constrained_layout=True)


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path


@torch.no_grad()
def plot_reconstructions(encoder, elevation: torch.Tensor, rgb: torch.Tensor, path: str | Path,
                         title: str = "") -> Path:
    """Columns = examples; rows = elevation input, its reconstruction, RGB input, its
    reconstruction. elevation (N, S, S) float32 m, rgb (N, S, S, 3) uint8 (raw cutter output)."""
    em, sm = encoder.elevation, encoder.semantic
    xe = em.preprocess(elevation.to(encoder.device))
    xs = sm.preprocess(rgb.to(encoder.device))
    e_in, e_out = em.postprocess(xe).cpu().numpy(), em.postprocess(em(xe)[0]).cpu().numpy()
    s_in, s_out = sm.postprocess(xs).cpu().numpy(), sm.postprocess(sm(xs)[0]).cpu().numpy()
    n = len(e_in)
    fig = _figure((2.3 * n + 1.2, 9.6))
    axes = fig.subplots(4, n, squeeze=False)
    half_e = em.config.patch.extent_m / 2
    half_s = sm.config.patch.extent_m / 2
    for k in range(n):
        lo, hi = float(min(e_in[k].min(), e_out[k].min())), float(max(e_in[k].max(), e_out[k].max()))
        for row, (img, name) in enumerate(((e_in[k], "elevation"), (e_out[k], "reconstruction"))):
            im = axes[row, k].imshow(img, origin="lower", cmap="viridis", vmin=lo, vmax=hi,
                                     extent=(-half_e, half_e, -half_e, half_e))
            rmse = float(np.sqrt(np.mean((e_out[k] - e_in[k]) ** 2)))
            axes[row, k].set_title(f"{k}: {name}" + (f"\nRMSE {rmse * 100:.1f} cm" if row else ""), fontsize=9)
        fig.colorbar(im, ax=axes[:2, k], shrink=0.6, label="height - centre (m)")
        for row, (img, name) in enumerate(((s_in[k], "semantic RGB"), (s_out[k], "reconstruction")), start=2):
            axes[row, k].imshow(img, origin="lower", extent=(-half_s, half_s, -half_s, half_s))
            axes[row, k].set_title(f"{k}: {name}", fontsize=9)
        for row in range(4):
            axes[row, k].set_xlabel("forward (m)", fontsize=8)
            axes[row, k].set_ylabel("left (m)", fontsize=8)
    fig.suptitle(title or "SWAE inputs and reconstructions (heading to the right)")
    return _save(fig, path)


def pca_2d(codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, D) -> (projection (N, 2), explained variance ratio (2,))."""
    x = codes - codes.mean(0)
    _, s, vt = np.linalg.svd(x, full_matrices=False)
    var = s ** 2 / max((s ** 2).sum(), 1e-30)
    return x @ vt[:2].T, var[:2]


def plot_code_pca(codes: np.ndarray, centre_class: np.ndarray, level: list[str], slope_deg: np.ndarray,
                  path: str | Path, title: str = "") -> Path:
    """2-D PCA of the elevation codes (coloured by world level and by patch slope) and of
    the semantic codes (coloured by the class under the vehicle). codes (N, 128)."""
    e, s = codes[:, : codes.shape[1] // 2], codes[:, codes.shape[1] // 2:]
    pe, ve = pca_2d(e)
    ps, vs = pca_2d(s)
    fig = _figure((16.5, 5.2))
    a1, a2, a3 = fig.subplots(1, 3)
    level = np.asarray(level)
    for lv, colour in LEVEL_COLOURS.items():
        m = level == lv
        if m.any():
            a1.scatter(pe[m, 0], pe[m, 1], s=6, c=colour, label=f"{lv} ({int(m.sum())})", alpha=0.7)
    a1.legend(title="world level", fontsize=8)
    sc = a2.scatter(pe[:, 0], pe[:, 1], s=6, c=slope_deg, cmap="magma", alpha=0.8)
    fig.colorbar(sc, ax=a2, label="mean patch slope (deg)")
    for c in np.unique(centre_class):
        m = centre_class == c
        a3.scatter(ps[m, 0], ps[m, 1], s=6, color=PALETTE[c] / 255.0, label=f"{CLASSES[c].name} ({int(m.sum())})",
                   alpha=0.8, edgecolors="none")
    a3.legend(title="class under vehicle", fontsize=8, markerscale=2)
    for ax, v, name in ((a1, ve, "elevation codes by level"), (a2, ve, "elevation codes by slope"),
                        (a3, vs, "semantic codes by class")):
        ax.set(xlabel=f"PC 1 ({v[0] * 100:.0f}% var)", ylabel=f"PC 2 ({v[1] * 100:.0f}% var)", title=name)
    fig.suptitle(title or f"PCA of terrain codes, {len(codes)} logged poses")
    return _save(fig, path)
