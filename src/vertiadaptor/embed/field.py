"""Embedding field: terrain codes precomputed on an (x, y, yaw) lattice, interpolated.

Encoding a patch per MPPI sample per step is far too slow (docs/design.md section
7), so a planner encodes each world once on a lattice

    x_i = x0 + i * spacing_m  (i < nx),   y_j = y0 + j * spacing_m  (j < ny),
    yaw_k = -pi + k * 2 pi / yaw_bins     (k < yaw_bins)

and interpolates trilinearly at arbitrary poses: x and y clamped to the
lattice, yaw periodic (bin yaw_bins - 1 neighbours bin 0). At a lattice point
the field returns the stored code exactly.

z does not enter: the elevation SWAE centres each patch on its own centre
height, so its code is independent of the pose z (swae.py); the lattice poses
use z = terrain height (any z gives the same codes). Roll and pitch do not
change a patch either (the patch frame uses yaw only).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import torch

from ..errors import InputError
from ..progress import Progress
from ..worlds.world import World

FORMAT = "vertiadaptor.embedding-field"


@dataclasses.dataclass(frozen=True)
class FieldConfig:
    """Lattice of an embedding field. ``region`` = (x_min, x_max, y_min, y_max) in
    metres, default the whole world."""

    spacing_m: float = 0.5
    yaw_bins: int = 16
    region: tuple[float, float, float, float] | None = None

    def __post_init__(self):
        if not self.spacing_m > 0:
            raise InputError(f"field spacing_m must be positive, got {self.spacing_m}")
        if self.yaw_bins < 1:
            raise InputError(f"field yaw_bins must be >= 1, got {self.yaw_bins}")


class EmbeddingField:
    """Codes (ny, nx, yaw_bins, E) on the lattice of the module docstring."""

    def __init__(self, codes: torch.Tensor, x0: float, y0: float, spacing_m: float, meta: dict | None = None):
        if codes.ndim != 4:
            raise ValueError(f"codes must be (ny, nx, yaw_bins, E), got {tuple(codes.shape)}")
        self.codes = codes.contiguous()
        self.ny, self.nx, self.yaw_bins, self.dim = codes.shape
        self.x0, self.y0, self.spacing_m = float(x0), float(y0), float(spacing_m)
        self.meta = dict(meta or {})
        self._flat = self.codes.view(-1, self.dim)

    # ---- lattice ------------------------------------------------------------
    @staticmethod
    def lattice_axes(world: World, config: FieldConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(xs (nx,), ys (ny,), yaws (yaw_bins,)) of the lattice over ``config.region``."""
        h = world.half_m
        x_min, x_max, y_min, y_max = config.region if config.region is not None else (-h, h, -h, h)
        if not (x_max >= x_min and y_max >= y_min):
            raise InputError(f"field region {config.region} is empty")
        nx = int(math.floor((x_max - x_min) / config.spacing_m + 1e-9)) + 1
        ny = int(math.floor((y_max - y_min) / config.spacing_m + 1e-9)) + 1
        xs = x_min + config.spacing_m * np.arange(nx)
        ys = y_min + config.spacing_m * np.arange(ny)
        yaws = -math.pi + 2 * math.pi / config.yaw_bins * np.arange(config.yaw_bins)
        return xs, ys, yaws

    @staticmethod
    def lattice_poses(world: World, config: FieldConfig) -> np.ndarray:
        """(ny * nx * yaw_bins, 6) lattice poses in storage order (y, x, yaw), z = terrain height."""
        xs, ys, yaws = EmbeddingField.lattice_axes(world, config)
        yy, xx, kk = np.meshgrid(ys, xs, yaws, indexing="ij")
        poses = np.zeros(yy.shape + (6,))
        poses[..., 0], poses[..., 1], poses[..., 5] = xx, yy, kk
        poses[..., 2] = world.height_at(poses[..., :2])
        return poses.reshape(-1, 6)

    @classmethod
    def build(cls, encoder, world: World, config: FieldConfig | None = None, chunk: int = 4096,
              progress: Progress | None = None) -> "EmbeddingField":
        """Encode every lattice pose with ``encoder.encode_poses`` (a TerrainEncoder); ``progress`` counts the
        poses encoded."""
        config = config or FieldConfig()
        xs, ys, yaws = cls.lattice_axes(world, config)
        poses = cls.lattice_poses(world, config)
        codes = torch.empty(len(poses), encoder.dim)
        progress = (progress or Progress("field", enabled=False)).start(len(poses))
        for start in range(0, len(poses), chunk):
            codes[start:start + chunk] = encoder.encode_poses(world, poses[start:start + chunk]).cpu()
            progress.advance(min(chunk, len(poses) - start))
        progress.close()
        meta = {"world": world.content_hash(), "world_name": world.name, "spacing_m": config.spacing_m,
                "yaw_bins": config.yaw_bins, "region": [float(xs[0]), float(xs[-1]), float(ys[0]), float(ys[-1])],
                "cache_key": getattr(encoder, "key", None)}
        return cls(codes.view(len(ys), len(xs), len(yaws), encoder.dim), xs[0], ys[0], config.spacing_m, meta)

    # ---- queries ----------------------------------------------------------------
    def __call__(self, poses: torch.Tensor) -> torch.Tensor:
        """Trilinear codes at poses (K, 6) (or (..., 6); only x, y, yaw are used) -> (K, E)
        (or (..., E)), float32 on the field's device."""
        poses = torch.as_tensor(poses)
        if poses.shape[-1] != 6:
            raise ValueError(f"poses must be (..., 6), got {tuple(poses.shape)}")
        lead = poses.shape[:-1]
        p = poses.reshape(-1, 6).to(self.codes.device)
        if p.dtype != torch.float64:
            p = p.to(torch.float32)
        tx = ((p[:, 0] - self.x0) / self.spacing_m).clamp(0, self.nx - 1)
        ty = ((p[:, 1] - self.y0) / self.spacing_m).clamp(0, self.ny - 1)
        tk = torch.remainder((p[:, 5] + math.pi) * (self.yaw_bins / (2 * math.pi)), self.yaw_bins)
        ix0 = tx.floor().clamp(max=max(self.nx - 2, 0))
        iy0 = ty.floor().clamp(max=max(self.ny - 2, 0))
        ik0 = tk.floor().clamp(max=self.yaw_bins - 1)
        fx, fy, fk = (tx - ix0).float(), (ty - iy0).float(), (tk - ik0).float()
        ix0, iy0, ik0 = ix0.long(), iy0.long(), ik0.long()
        ix1 = (ix0 + 1).clamp(max=self.nx - 1)
        iy1 = (iy0 + 1).clamp(max=self.ny - 1)
        ik1 = (ik0 + 1) % self.yaw_bins
        out = torch.zeros(len(p), self.dim, device=self.codes.device)
        for iy, wy in ((iy0, 1 - fy), (iy1, fy)):
            for ix, wx in ((ix0, 1 - fx), (ix1, fx)):
                base = (iy * self.nx + ix) * self.yaw_bins
                wxy = wy * wx
                for ik, wk in ((ik0, 1 - fk), (ik1, fk)):
                    out.addcmul_(self._flat.index_select(0, base + ik), (wxy * wk)[:, None])
        return out.view(*lead, self.dim)

    def to(self, device: str | torch.device) -> "EmbeddingField":
        return EmbeddingField(self.codes.to(device), self.x0, self.y0, self.spacing_m, self.meta)

    # ---- files: safetensors, metadata as JSON in its header -------------------------
    def save(self, path: str | Path) -> Path:
        from ..files import write_tensors

        path = Path(path)
        write_tensors(path, {"codes": self.codes}, {"format": FORMAT, "meta": json.dumps(
            {"x0": self.x0, "y0": self.y0, "spacing_m": self.spacing_m, **self.meta})})
        return path

    @classmethod
    def load(cls, path: str | Path, device: str | torch.device = "cpu") -> "EmbeddingField":
        from safetensors import safe_open

        from ..files import read_tensors

        codes = read_tensors(Path(path))["codes"]
        with safe_open(str(path), framework="pt") as f:
            header = f.metadata() or {}
        if header.get("format") != FORMAT:
            raise InputError(f"not an embedding field (format {header.get('format')!r})", path)
        meta = json.loads(header["meta"])
        x0, y0, dx = meta.pop("x0"), meta.pop("y0"), meta.pop("spacing_m")
        return cls(codes.to(device), x0, y0, dx, {**meta, "spacing_m": dx})
