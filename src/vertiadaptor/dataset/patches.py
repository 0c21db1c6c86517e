"""Heading-aligned terrain patches cut on demand from a World's maps.

The dataset stores poses, not patches (docs/design.md section 5); this module
turns a batch of poses ``(B, 6)`` ``[x, y, z, roll, pitch, yaw]`` into

- an elevation patch ``(B, S, S)`` float32, metres: terrain height minus the
  vehicle's z, bilinear in ``World.heights``;
- an RGB semantic patch ``(B, S, S, 3)`` uint8: the class at each sample point
  through ``PALETTE``, times a fixed per-class texture (world-anchored), times
  a hardness shade on deformable patches (soft darker).

Patch frame (gravity-aligned, yaw only; roll and pitch are ignored)::

    patch[..., r, c]  sits at body offset  forward = u_c, left = v_r
    u_c = (c - (S - 1) / 2) * cell_m,   v_r = (r - (S - 1) / 2) * cell_m
    world xy = pose xy + R(yaw) @ (u_c, v_r)

So the LAST array axis (columns, ``c``) runs forward along the heading
(+x of the patch) and the SECOND-TO-LAST axis (rows, ``r``) runs to the
vehicle's left (+y of the patch) — the same layout as ``World.heights[i, j]``
(columns east, rows north), so at yaw = 0 a patch is a window of the height
map. The vehicle sits at the patch centre ``((S-1)/2, (S-1)/2)``: a sample for
odd S, the corner shared by the four middle cells for even S. Shown with
``imshow(patch, origin="lower")`` the heading points right and left points up.

Outside the map both modalities clamp to the edge: heights take the value at
the nearest edge point (as ``World.height_at``), classes the nearest edge
patch (as ``World.patch_index``) and its texture the nearest edge texel.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F

from ..errors import ConfigError
from ..worlds.classes import NUM_CLASSES, PALETTE, Hardness
from ..worlds.world import World

if TYPE_CHECKING:
    from .store import Episode

TEXTURE_TEXEL_M = 0.05  # texture resolution in world metres (fixed: textures are world-anchored)
TEXTURE_TILE = 64  # texels per tile side: tiles repeat every 3.2 m in x and y
# Multiplicative shade per Hardness (RIGID, HARD, MEDIUM, SOFT): soft patches darker.
# Chosen so that no shaded colour comes nearer another class's colour than the
# palette's own closest pair (dirt / wood, 40.9 RGB units); 0.7 for soft made
# soft snow (167, 169, 175) the colour of concrete (168, 168, 168).
HARDNESS_SHADE = {Hardness.RIGID: 1.0, Hardness.HARD: 1.0, Hardness.MEDIUM: 0.9, Hardness.SOFT: 0.8}
_NUM_SHADES = 4  # table row = class * 4 + (hardness + 1)
VIEW_MARGIN = 0.75
"""the figures' map shows the path with this many patch extents around it: a footprint turned 45 deg reaches
0.71 extents from its pose"""

# Per-class texture recipe: (noise blur sd in texels, noise amplitude, stripe wave
# vector in cycles per tile (kx, ky), stripe amplitude). Similar palette colours
# (clay / dirt / wood / mud, rock / gravel / concrete) get different patterns.
_TEXTURE_RECIPES: tuple[tuple[float, float, tuple[int, int], float], ...] = (
    (6.0, 0.10, (0, 0), 0.00),  # 0 clay: large soft blotches
    (0.7, 0.05, (0, 0), 0.00),  # 1 concrete: faint fine grain
    (2.0, 0.15, (0, 0), 0.00),  # 2 dirt: medium mottling
    (1.0, 0.20, (0, 0), 0.00),  # 3 grass: fine strong noise
    (0.5, 0.28, (0, 0), 0.00),  # 4 gravel: speckle
    (8.0, 0.20, (0, 0), 0.00),  # 5 rock: large dark/light slabs
    (1.0, 0.05, (0, 4), 0.15),  # 6 wood: planks along x (0.8 m period)
    (4.0, 0.12, (0, 0), 0.00),  # 7 mud: blotches
    (1.0, 0.03, (8, 8), 0.08),  # 8 sand: diagonal ripples (0.28 m)
    (3.0, 0.03, (0, 0), 0.00),  # 9 snow: nearly uniform
)


@dataclass(frozen=True)
class PatchConfig:
    """Patch geometry and semantic rendering (serialise with ``asdict``)."""

    size: int = 128
    """S, cells per side"""
    cell_m: float = 0.1
    """sample spacing in metres (independent of the world's cell size; heights are interpolated)"""
    texture: bool = True
    """per-class texture on the RGB patch"""
    hardness_shading: bool = True
    """darken medium (x0.9) and soft (x0.8) deformable patches"""

    def __post_init__(self):
        if not (isinstance(self.size, int) and self.size >= 1):
            raise ConfigError(f"patch size must be a positive integer, got {self.size!r}")
        if not (self.cell_m > 0 and math.isfinite(self.cell_m)):
            raise ConfigError(f"patch cell_m must be positive, got {self.cell_m!r}")

    @property
    def extent_m(self) -> float:
        """Distance between the first and last sample along one axis."""
        return (self.size - 1) * self.cell_m

    def offsets_m(self) -> np.ndarray:
        """(S,) sample offsets ``(k - (S-1)/2) * cell_m`` along either patch axis."""
        return (np.arange(self.size) - (self.size - 1) / 2) * self.cell_m

    def to_dict(self) -> dict:
        return asdict(self)


def sample_points(poses: np.ndarray, config: PatchConfig | None = None) -> np.ndarray:
    """World xy (m) of every patch sample: poses (B, 6) -> (B, S, S, 2) float64.

    Reference implementation of the patch frame (module docstring); the
    cutter computes the same points in float32 on its device.
    """
    config = config or PatchConfig()
    poses = _check_poses(np.asarray(poses, dtype=np.float64))
    off = config.offsets_m()
    u, v = off[None, None, :], off[None, :, None]  # forward along columns, left along rows
    c, s = np.cos(poses[:, 5])[:, None, None], np.sin(poses[:, 5])[:, None, None]
    x = poses[:, 0, None, None] + c * u - s * v
    y = poses[:, 1, None, None] + s * u + c * v
    return np.stack([x, y], -1)


def class_textures() -> np.ndarray:
    """(NUM_CLASSES, TILE, TILE) float64 multiplicative texture, zero mean,
    periodic (tileable), deterministic (fixed seeds per class)."""
    k = TEXTURE_TILE
    from scipy.ndimage import gaussian_filter

    jj, ii = np.meshgrid(np.arange(k), np.arange(k))  # ii rows (y), jj columns (x)
    out = np.zeros((NUM_CLASSES, k, k))
    for cid, (sigma, amp, (kx, ky), stripe_amp) in enumerate(_TEXTURE_RECIPES):
        rng = np.random.default_rng(7919 + cid)
        noise = gaussian_filter(rng.standard_normal((k, k)), sigma, mode="wrap")
        noise = (noise - noise.mean()) / noise.std()
        tex = amp * noise
        if stripe_amp:
            tex = tex + stripe_amp * np.sin(2 * np.pi * (kx * jj + ky * ii) / k)
        out[cid] = tex - tex.mean()
    return out


def colour_table(config: PatchConfig | None = None) -> np.ndarray:
    """(NUM_CLASSES * 4, TILE, TILE, 3) uint8: textured colour per (class, shade);
    row ``class * 4 + hardness + 1`` (hardness -1 rigid, 0 hard, 1 medium, 2 soft)."""
    config = config or PatchConfig()
    tex = class_textures() if config.texture else np.zeros((NUM_CLASSES, TEXTURE_TILE, TEXTURE_TILE))
    shades = np.array([HARDNESS_SHADE[h] if config.hardness_shading else 1.0 for h in Hardness])
    base = PALETTE.astype(np.float64)[:, None, None, None, :] * shades[None, :, None, None, None]
    rgb = base * (1.0 + tex[:, None, :, :, None])  # (C, 4, K, K, 3)
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8).reshape(-1, TEXTURE_TILE, TEXTURE_TILE, 3)


def _check_poses(poses):
    if poses.ndim != 2 or poses.shape[-1] != 6:
        raise ValueError(f"poses must be (B, 6) [x, y, z, roll, pitch, yaw], got shape {tuple(poses.shape)}")
    return poses


class PatchCutter:
    """Cuts patches from one world; holds its maps as tensors on ``device``.

    Build once per world and call with batches of poses (a whole trajectory
    is split into chunks of ``max_batch`` poses to bound memory). Poses may be
    numpy or torch, (B, 6) or (6,); outputs are torch tensors on ``device``:

    - ``elevation(poses)`` -> (B, S, S) float32, metres, height minus pose z
    - ``semantic(poses)``  -> (B, S, S, 3) uint8 RGB
    - ``classes(poses)``   -> (B, S, S) uint8 class ids (untextured labels)
    - ``both(poses)``      -> (elevation, semantic), sharing the sample grid
    """

    def __init__(self, world: World, config: PatchConfig | None = None,
                 device: str | torch.device = "cpu", max_batch: int = 512):
        self.world = world
        self.config = config or PatchConfig()
        self.device = torch.device(device)
        self.max_batch = int(max_batch)
        dev = self.device
        n = world.n
        self._n = n
        self._heights = torch.from_numpy(world.heights).to(dev).view(1, 1, n, n)
        off = torch.from_numpy(self.config.offsets_m() / world.cell_m).to(dev, torch.float32)
        self._u = off.view(1, 1, -1)  # forward offsets in world cells, along columns
        self._v = off.view(1, -1, 1)  # left offsets in world cells, along rows
        # Semantics are pre-rendered once per world on a texel grid (TEXTURE_TEXEL_M):
        # a patch is then one nearest-texel gather of packed RGBA (int32) texels.
        rgb, cls = render_semantic_map(world, self.config)
        self._tex_w = rgb.shape[1]
        self._cells_to_texels = world.cell_m / TEXTURE_TEXEL_M
        rgba = np.concatenate([rgb, np.zeros(rgb.shape[:2] + (1,), np.uint8)], -1)
        self._rgba = torch.from_numpy(rgba.reshape(-1).view(np.int32)).to(dev)
        self._class_map = torch.from_numpy(cls.reshape(-1)).to(dev)

    # ---- public API -----------------------------------------------------
    def elevation(self, poses) -> torch.Tensor:
        """(B, 6) poses -> (B, S, S) float32 elevation patches (m, minus pose z)."""
        return self._chunked(poses, lambda p, g: self._elev(p, g))

    def semantic(self, poses) -> torch.Tensor:
        """(B, 6) poses -> (B, S, S, 3) uint8 RGB semantic patches."""
        return self._chunked(poses, lambda p, g: self._rgb(g))

    def classes(self, poses) -> torch.Tensor:
        """(B, 6) poses -> (B, S, S) uint8 class id at each sample (edge-clamped)."""
        return self._chunked(poses, lambda p, g: self._cls(g))

    def both(self, poses) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 6) poses -> ((B, S, S) float32 elevation, (B, S, S, 3) uint8 RGB)."""
        return self._chunked(poses, lambda p, g: (self._elev(p, g), self._rgb(g)))

    # ---- implementation -------------------------------------------------
    def _as_poses(self, poses) -> torch.Tensor:
        t = torch.as_tensor(poses)
        if t.ndim == 1:
            t = t.unsqueeze(0)
        return _check_poses(t).to(self.device, torch.float64)

    def _chunked(self, poses, fn):
        poses = self._as_poses(poses)
        outs = [fn(p, self._grid(p)) for p in torch.split(poses, self.max_batch)] if len(poses) else []
        if not outs:  # empty batch: run on a dummy pose for shapes/dtypes
            dummy = fn(torch.zeros(1, 6, dtype=torch.float64, device=self.device),
                       self._grid(torch.zeros(1, 6, dtype=torch.float64, device=self.device)))
            return tuple(d[:0] for d in dummy) if isinstance(dummy, tuple) else dummy[:0]
        if isinstance(outs[0], tuple):
            return tuple(torch.cat(parts) for parts in zip(*outs))
        return torch.cat(outs)

    def _grid(self, poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pixel (column, row) coordinates in the height map, each (B, S, S) float32."""
        half, cell = self.world.half_m, self.world.cell_m
        cx = ((poses[:, 0] + half) / cell).to(torch.float32).view(-1, 1, 1)
        cy = ((poses[:, 1] + half) / cell).to(torch.float32).view(-1, 1, 1)
        c = torch.cos(poses[:, 5]).to(torch.float32).view(-1, 1, 1)
        s = torch.sin(poses[:, 5]).to(torch.float32).view(-1, 1, 1)
        gx = cx + c * self._u - s * self._v
        gy = cy + s * self._u + c * self._v
        return gx, gy

    def _elev(self, poses: torch.Tensor, g) -> torch.Tensor:
        gx, gy = g
        b, sz, _ = gx.shape
        scale = 2.0 / (self._n - 1)  # align_corners=True: pixel 0 -> -1, pixel n-1 -> +1
        grid = torch.stack([gx, gy], -1).mul_(scale).sub_(1.0).view(1, b * sz, sz, 2)
        h = F.grid_sample(self._heights, grid, mode="bilinear", padding_mode="border", align_corners=True)
        return h.view(b, sz, sz) - poses[:, 2].to(torch.float32).view(-1, 1, 1)

    def _texel_index(self, g) -> torch.Tensor:
        """Flat index into the texel maps, edge-clamped: (B, S, S) int32/int64."""
        gx, gy = g
        w, f = self._tex_w, self._cells_to_texels
        ix = (gx * f).clamp_(0, w - 1).floor_()
        iy = (gy * f).clamp_(0, w - 1).floor_()
        if w * w <= 2 ** 24:  # flat index exact in float32
            return iy.mul_(w).add_(ix).to(torch.int32)
        return iy.to(torch.int64).mul_(w).add_(ix.to(torch.int64))

    def _rgb(self, g) -> torch.Tensor:
        idx = self._texel_index(g)
        packed = self._rgba.index_select(0, idx.view(-1))
        return packed.view(torch.uint8).view(*idx.shape, 4)[..., :3].contiguous()

    def _cls(self, g) -> torch.Tensor:
        idx = self._texel_index(g)
        return self._class_map.index_select(0, idx.view(-1)).view(idx.shape)


def render_semantic_map(world: World, config: PatchConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The world's semantic image on the texel grid: (W, W, 3) uint8 RGB and
    (W, W) uint8 class ids, W = ceil(size_m / TEXTURE_TEXEL_M) + 1.

    Texel ``[a, b]`` covers ``x in [x_min + b t, x_min + (b + 1) t)``, ``y`` likewise
    with ``a`` (t = TEXTURE_TEXEL_M, x_min = -half_m); its class is that of the patch
    holding its centre, by ``World.patch_index`` (the simulator's own lookup, so the
    image and the physics agree), its colour ``PALETTE[class] * shade(hardness)
    * (1 + texture[class, a mod TILE, b mod TILE])``, clipped and rounded.
    """
    config = config or PatchConfig()
    t, k = TEXTURE_TEXEL_M, TEXTURE_TILE
    w = int(math.ceil(world.size_m / t - 1e-9)) + 1
    centres = -world.half_m + (np.arange(w) + 0.5) * t
    pk = world.patch_index(np.stack([centres, centres], -1))[1]  # the grid is the same along x and y
    key = world.patch_class.astype(np.int64) * _NUM_SHADES + (world.patch_hardness.astype(np.int64) + 1)
    tk = np.arange(w) % k
    idx = (key[np.ix_(pk, pk)] * k + tk[:, None]) * k + tk[None, :]
    rgb = colour_table(config).reshape(-1, 3)[idx]
    cls = world.patch_class[np.ix_(pk, pk)]
    return rgb, cls


def cut_patches(world: World, poses, config: PatchConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One-off convenience: poses (B, 6) -> (elevation (B, S, S) float32,
    rgb (B, S, S, 3) uint8) as numpy. Build a :class:`PatchCutter` for repeated use."""
    elev, rgb = PatchCutter(world, config).both(poses)
    return elev.numpy(), rgb.numpy()


def path_view(world: World, poses: np.ndarray, margin_m: float) -> tuple[float, float, float, float]:
    """``(x0, x1, y0, y1)``: the square around the xy of ``poses`` (T, 6) with ``margin_m`` on every side,
    shifted (and at most as large as the world) to lie on it."""
    lo, hi = poses[:, :2].min(0), poses[:, :2].max(0)
    half = min(float((hi - lo).max()) / 2 + margin_m, world.half_m)
    centre = np.clip((lo + hi) / 2, -world.half_m + half, world.half_m - half)
    return centre[0] - half, centre[0] + half, centre[1] - half, centre[1] + half


def _draw_series(fig, cells, time_s: np.ndarray, control: np.ndarray, speed_mps: np.ndarray,
                 poses: np.ndarray) -> None:
    """Three stacked panels in ``cells`` (a GridSpec slot): the steering command, the commanded and measured
    speeds, roll and pitch, over ``time_s`` (T+1,) (``control`` (T, 2), ``speed_mps`` (T+1,), ``poses`` (T+1, 6))."""
    grid = cells.subgridspec(3, 1)
    steer, speed, tilt = (fig.add_subplot(grid[i]) for i in range(3))
    held = np.concatenate([control, control[-1:]]) if len(control) else np.zeros((len(time_s), 2))
    steer.step(time_s, held[:, 0], where="post", color="C0")  # each command held over its step
    steer.set(ylabel="steer (-1 .. 1)", ylim=(-1.05, 1.05), title="commands and response")
    speed.step(time_s, held[:, 1], where="post", color="C0", label="commanded")
    speed.plot(time_s, speed_mps, color="C1", label="measured")
    speed.set(ylabel="speed (m/s)")
    speed.legend(loc="upper right", fontsize=8)
    tilt.plot(time_s, np.degrees(poses[:, 3]), color="C2", label="roll")
    tilt.plot(time_s, np.degrees(poses[:, 4]), color="C3", label="pitch")
    tilt.set(xlabel="time (s)", ylabel="angle (deg)")
    tilt.legend(loc="upper right", fontsize=8)
    for ax in (steer, speed):
        ax.sharex(tilt)
        ax.tick_params(labelbottom=False)


def _patches_figure(world: World, poses, config: PatchConfig | None, num_show: int, title: str | None,
                    episode: Episode | None = None):
    """The figure of :func:`plot_patches` (with ``episode``: of :func:`episode_figure`)."""
    from matplotlib.figure import Figure  # no pyplot: no global backend state
    from matplotlib.gridspec import GridSpec

    config = config or PatchConfig()
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
    if len(poses) == 0:
        raise ValueError("plot_patches needs at least one pose")
    num_show = max(1, min(num_show, len(poses)))
    pick = np.unique(np.linspace(0, len(poses) - 1, num_show).round().astype(int))
    cutter = PatchCutter(world, config)
    elev, rgb = (t.numpy() for t in cutter.both(poses[pick]))

    series = episode is not None
    fig = Figure(figsize=(5.5 + 4.0 * series + 2.6 * len(pick), 6.0), constrained_layout=True)
    gs = GridSpec(2, 1 + series + len(pick), figure=fig, width_ratios=[2.2] + [1.6] * series + [1] * len(pick))
    ax = fig.add_subplot(gs[:, 0])
    h = world.half_m
    ext = (-h, h, -h, h)
    im = ax.imshow(world.heights, origin="lower", extent=ext, cmap="terrain")
    ax.imshow(PALETTE[world.class_map], origin="lower", extent=ext, alpha=0.35)
    fig.colorbar(im, ax=ax, shrink=0.6, label="terrain height (m)")
    ax.plot(poses[:, 0], poses[:, 1], "k-", lw=1.2, label="trajectory")
    half = config.extent_m / 2
    corners = np.array([[-half, -half], [half, -half], [half, half], [-half, half], [-half, -half]])
    for n, t in enumerate(pick):
        x, y, yaw = poses[t, 0], poses[t, 1], poses[t, 5]
        c, s = math.cos(yaw), math.sin(yaw)
        fp = corners @ np.array([[c, s], [-s, c]]) + [x, y]
        ax.plot(fp[:, 0], fp[:, 1], "r-", lw=0.8)
        ax.annotate("", (x + half * c, y + half * s), (x, y), arrowprops={"arrowstyle": "->", "color": "r"})
        ax.text(x, y, f" {n}", color="r", fontsize=9)
    x0, x1, y0, y1 = path_view(world, poses, VIEW_MARGIN * config.extent_m)
    ax.set(xlabel="x east (m)", ylabel="y north (m)", title="trajectory, patch footprints (red)",
           xlim=(x0, x1), ylim=(y0, y1))
    ax.legend(loc="upper right", fontsize=8)
    if series:
        _draw_series(fig, gs[:, 1], episode.time_s, episode.control, episode.speed_mps, poses)
    pext = (-half, half, -half, half)
    for n in range(len(pick)):
        a = fig.add_subplot(gs[0, 1 + series + n])
        e = a.imshow(elev[n], origin="lower", extent=pext, cmap="viridis")
        fig.colorbar(e, ax=a, shrink=0.7, label="height - z (m)")
        a.set(title=f"{n}: elevation (t={pick[n]})", xlabel="forward (m)", ylabel="left (m)")
        a = fig.add_subplot(gs[1, 1 + series + n])
        a.imshow(rgb[n], origin="lower", extent=pext)
        a.set(title=f"{n}: semantic RGB", xlabel="forward (m)", ylabel="left (m)")
    fig.suptitle(title or f"patches on world {world.name!r}: {config.size}x{config.size} at "
                 f"{config.cell_m:g} m, heading to the right")
    return fig


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path


def plot_patches(world: World, poses, path: str | Path, config: PatchConfig | None = None,
                 num_show: int = 3, title: str | None = None) -> Path:
    """Figure: trajectory ``poses`` (T, 6) on the height map with a class overlay, zoomed to the path
    (:func:`path_view`), footprints of the patches at ``num_show`` evenly spaced poses, and those elevation and
    RGB patches beside it. Saved at ``path`` (PNG, PDF or SVG by its suffix)."""
    return _save(_patches_figure(world, poses, config, num_show, title), path)


def episode_figure(world: World, episode: Episode, config: PatchConfig | None = None, num_show: int = 3,
                   title: str | None = None):
    """The :func:`plot_patches` figure of ``episode``'s poses with its time series beside the map: the steering
    command, the commanded and measured speeds, roll and pitch (a matplotlib ``Figure``)."""
    return _patches_figure(world, episode.pose, config, num_show, title, episode)


def plot_episode(world: World, episode: Episode, path: str | Path, config: PatchConfig | None = None,
                 num_show: int = 3, title: str | None = None) -> Path:
    """:func:`episode_figure` saved at ``path``."""
    return _save(episode_figure(world, episode, config, num_show, title), path)
