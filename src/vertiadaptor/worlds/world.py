"""The ``World`` type and its file format.

Grid convention: ``heights[i, j]`` is the terrain height (m) at
``x = x_min + j * cell_m``, ``y = y_min + i * cell_m`` (row index grows
north, column index grows east); the world is centred on the origin, so
``x_min = y_min = -size_m / 2`` with ``size_m = (n - 1) * cell_m``.
Surface parameters live on a coarser P x P grid of square patches of
``patch_m`` (8 m by default), also centred on the origin: patch ``(pi, pj)``
covers ``x in [-P * patch_m / 2 + pj * patch_m, ... + patch_m)`` (same for y
with ``pi``); points beyond the grid (a world edge margin) take the nearest
edge patch. Verti-Bench's 16 x 16 patches of 8 m on its 129 m worlds are
exactly such a grid.

File format (``*.world.npz``, an uncompressed-safe numpy archive loaded with
``allow_pickle=False``): arrays ``heights`` (n, n) float32, ``patch_class``
(P, P) uint8, ``patch_friction`` (P, P) float32, ``patch_hardness`` (P, P)
int8 (see ``Hardness``), ``start_goal`` (G, 2, 3) float32 (start / goal
xyz pairs), and ``meta`` — a JSON string with ``schema``, ``name``, ``level``,
``seed``, ``kind``, ``cell_m``, ``patch_m``, ``source``, free ``metadata`` and ``hidden`` (the
:class:`~vertiadaptor.worlds.hidden.HiddenTerrain` multipliers ``{"friction", "sinkage", "drag", "rolling"}``;
files without it have all ones).
"""

from __future__ import annotations

import hashlib
import json
import math
import numbers
import zipfile
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Literal

import numpy as np

from .. import validate
from ..errors import InputError
from ..files import atomic_write, check_name
from .classes import IS_DEFORMABLE, NUM_CLASSES, Hardness
from .hidden import HiddenTerrain

SCHEMA = "vertiadaptor.world/1"
LEVELS = ("low", "medium", "high")
KINDS = ("rigid", "deformable", "mixed")
Level = Literal["low", "medium", "high"]
Kind = Literal["rigid", "deformable", "mixed"]
SUFFIX = ".world.npz"
MIN_SIZE_M = 4.0
"""the smallest world edge (m): the 0.42 m vehicle, the 1 m out-of-bounds margin on each side and room to drive"""
MAX_CELL_M = 1.0
"""the coarsest height-map cell (m): Verti-Bench's source resolution; a coarser map cannot hold the rocks and
pits a 0.12 m wheel meets"""
MAX_HEIGHT_M = 1000.0
"""the largest |height| (m) of a world: far above any terrain the vehicle drives, far below where float32 heights
and MuJoCo's height field lose the centimetres that matter"""
MAX_HEIGHT_CELLS = 4097 * 4097
"""the most height-map cells a world may have: 409.6 m at 0.1 m cells, a 64 MiB float32 map (generating one needs
about 2 GiB); larger maps are refused before anything is allocated"""
MAX_NAME_CHARS = 114
"""the longest world name: collect's episode ids ``NAME-<8 hex>-<4 digits>`` must stay within the 128 characters of
``files.NAME_PATTERN``"""
MAX_META_BYTES = 2**22
"""the largest ``meta`` (a JSON string) a world file may hold, 4 MiB; this project's are under 4 KiB"""
_ARRAY_DTYPES = {"heights": np.float32, "patch_class": np.uint8, "patch_friction": np.float32,
                 "patch_hardness": np.int8, "start_goal": np.float32}


@dataclass(eq=False)
class World:
    """A terrain world: heights, surface patches, level, seed, start/goal pairs."""

    heights: np.ndarray  # (n, n) float32, metres
    patch_class: np.ndarray  # (P, P) uint8 class ids
    patch_friction: np.ndarray  # (P, P) float32 sliding friction
    patch_hardness: np.ndarray  # (P, P) int8 Hardness values, -1 on rigid patches
    level: str
    seed: int
    name: str
    kind: str
    cell_m: float = 0.1
    patch_m: float = 8.0
    source: str = "procedural"
    start_goal: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 3), np.float32))
    metadata: dict = field(default_factory=dict)
    hidden: HiddenTerrain = field(default_factory=HiddenTerrain)
    """terrain multipliers the simulator applies and no model input shows (all ones: none)"""

    def __post_init__(self):
        for name, dtype in _ARRAY_DTYPES.items():
            value = np.asarray(getattr(self, name))
            if value.dtype.kind not in "biuf":
                raise InputError(f"{name} must be a numeric array, got dtype {value.dtype}")
            setattr(self, name, np.ascontiguousarray(value, dtype=dtype))
        if self.start_goal.size == 0:
            self.start_goal = self.start_goal.reshape(0, 2, 3)
        for name in ("cell_m", "patch_m"):
            if not isinstance(getattr(self, name), numbers.Real) or isinstance(getattr(self, name), bool):
                raise InputError(f"{name} must be a number, got {getattr(self, name)!r}")
        validate.integer(self.seed, "seed", at_least=0)
        if not isinstance(self.metadata, dict):
            raise InputError(f"metadata must be a mapping, got {self.metadata!r}")
        if not isinstance(self.hidden, HiddenTerrain):
            raise InputError(f"hidden must be a HiddenTerrain, got {self.hidden!r}")
        self.validate()

    def validate(self, path: str | Path | None = None) -> None:
        """Raise InputError (naming ``path`` when given) if the world is inconsistent or physically impossible."""
        check_name(self.name, "world name", path)
        if len(self.name) > MAX_NAME_CHARS:
            raise InputError(f"world name {self.name!r} has {len(self.name)} characters, more than the "
                             f"{MAX_NAME_CHARS} that leave room for its episode ids", path)
        h = self.heights
        if h.ndim != 2 or h.shape[0] != h.shape[1]:
            raise InputError(f"height map must be square, got shape {h.shape}", path)
        if h.shape[0] < 3:
            raise InputError(f"height map too small: {h.shape}", path)
        if not np.isfinite(h).all():
            raise InputError(f"height map has {int((~np.isfinite(h)).sum())} NaN/inf cells", path)
        if np.abs(h).max() > MAX_HEIGHT_M:
            raise InputError(f"heights must lie within +-{MAX_HEIGHT_M:g} m, got {float(h.min()):g} .. "
                             f"{float(h.max()):g} m", path)
        validate.number(self.cell_m, "cell_m", path, above=0, at_most=MAX_CELL_M)
        if not (math.isfinite(self.patch_m) and self.patch_m > 0):
            raise InputError(f"patch_m must be positive, got {self.patch_m!r}", path)
        p = self.patch_class.shape
        if len(p) != 2 or p[0] != p[1] or self.patch_friction.shape != p or self.patch_hardness.shape != p:
            raise InputError(
                f"patch arrays must be square and of one shape, got class {p}, friction "
                f"{self.patch_friction.shape}, hardness {self.patch_hardness.shape}", path)
        bad = self.patch_class >= NUM_CLASSES
        if bad.any():
            raise InputError(f"unknown class id(s) {sorted(set(self.patch_class[bad].tolist()))}; "
                             f"ids are 0..{NUM_CLASSES - 1}", path)
        deform = IS_DEFORMABLE[self.patch_class]
        if (self.patch_hardness[deform] < 0).any() or (self.patch_hardness[~deform] != Hardness.RIGID).any():
            raise InputError("patch_hardness must be 0/1/2 on deformable patches and -1 on rigid ones", path)
        if not np.isfinite(self.patch_friction).all() or (self.patch_friction <= 0).any():
            raise InputError("patch_friction must be finite and positive", path)
        if self.level not in LEVELS:
            raise InputError(f"level must be one of {LEVELS}, got {self.level!r}", path)
        if self.kind not in KINDS:
            raise InputError(f"kind must be one of {KINDS}, got {self.kind!r}", path)
        if self.size_m < MIN_SIZE_M:
            raise InputError(f"the world is {self.size_m:g} m across, smaller than the {MIN_SIZE_M:g} m a vehicle "
                             "needs to drive", path)
        sg = self.start_goal
        if sg.ndim != 3 or sg.shape[1:] != (2, 3):
            raise InputError(f"start_goal must have shape (G, 2, 3) (start / goal xyz pairs), got {sg.shape}", path)
        if not np.isfinite(sg).all() or (np.abs(sg[..., :2]) > self.half_m).any():
            raise InputError(f"start_goal points must be finite and inside the map (|x|, |y| <= {self.half_m:g} m)",
                             path)
        low, high = float(h.min()) - 1.0, float(h.max()) + 1.0
        if ((sg[..., 2] < low) | (sg[..., 2] > high)).any():
            raise InputError(f"start_goal z must lie on the terrain (within {low:g} .. {high:g} m, the height range "
                             f"+-1 m), got {float(sg[..., 2].min()):g} .. {float(sg[..., 2].max()):g} m", path)

    # ---- geometry -------------------------------------------------------
    @property
    def n(self) -> int:
        return self.heights.shape[0]

    @property
    def size_m(self) -> float:
        return (self.n - 1) * self.cell_m

    @property
    def half_m(self) -> float:
        return self.size_m / 2

    @property
    def num_patches(self) -> int:
        return self.patch_class.shape[0]

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        """Bilinear height (m) at world points ``xy`` (..., 2); clamped at the edge."""
        xy = np.asarray(xy, dtype=np.float64)
        g = (xy + self.half_m) / self.cell_m
        g = np.clip(g, 0, self.n - 1)
        j0 = np.minimum(np.floor(g[..., 0]).astype(np.int64), self.n - 2)
        i0 = np.minimum(np.floor(g[..., 1]).astype(np.int64), self.n - 2)
        fx, fy = g[..., 0] - j0, g[..., 1] - i0
        h = self.heights
        return ((1 - fy) * ((1 - fx) * h[i0, j0] + fx * h[i0, j0 + 1])
                + fy * ((1 - fx) * h[i0 + 1, j0] + fx * h[i0 + 1, j0 + 1]))

    def patch_index(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Patch (row, col) of world points ``xy`` (..., 2), clipped to the grid."""
        xy = np.asarray(xy, dtype=np.float64)
        k = np.floor(xy / self.patch_m + self.num_patches / 2).astype(np.int64)
        k = np.clip(k, 0, self.num_patches - 1)
        return k[..., 1], k[..., 0]

    def surface_at(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(class id, friction, hardness) under world points ``xy`` (..., 2)."""
        r, c = self.patch_index(xy)
        return self.patch_class[r, c], self.patch_friction[r, c], self.patch_hardness[r, c]

    @cached_property
    def class_map(self) -> np.ndarray:
        """(n, n) uint8 class id at every height cell."""
        coords = np.arange(self.n) * self.cell_m - self.half_m
        k = np.clip(np.floor(coords / self.patch_m + self.num_patches / 2).astype(np.int64), 0, self.num_patches - 1)
        return self.patch_class[np.ix_(k, k)]

    def slope_deg(self) -> np.ndarray:
        """(n, n) terrain slope in degrees from central differences at cell resolution."""
        gy, gx = np.gradient(self.heights.astype(np.float64), self.cell_m)
        return np.degrees(np.arctan(np.hypot(gx, gy)))

    def slope_stats(self) -> dict[str, float]:
        """Slope statistics in degrees: mean, median, p95, max."""
        s = self.slope_deg()
        return {"slope_mean_deg": float(s.mean()), "slope_p50_deg": float(np.median(s)),
                "slope_p95_deg": float(np.percentile(s, 95)), "slope_max_deg": float(s.max())}

    def content_hash(self) -> str:
        """sha256 over the arrays and the physical metadata (hex, 16 chars). The hidden multipliers count only
        when they are not all ones, so a world without them keeps the hash it had before they existed."""
        h = hashlib.sha256()
        for a in (self.heights, self.patch_class, self.patch_friction, self.patch_hardness, self.start_goal):
            h.update(str(a.shape).encode())
            h.update(a.tobytes())
        h.update(json.dumps([self.cell_m, self.patch_m, self.level, self.kind]).encode())
        if not self.hidden.is_default():
            h.update(json.dumps({"hidden": self.hidden.to_dict()}, sort_keys=True).encode())
        return h.hexdigest()[:16]

    def summary(self) -> dict:
        """JSON-able description: name, level, kind, size, classes present, hidden multipliers, slopes."""
        classes, counts = np.unique(self.patch_class, return_counts=True)
        return {"name": self.name, "level": self.level, "kind": self.kind, "seed": self.seed,
                "source": self.source, "size_m": self.size_m, "cell_m": self.cell_m,
                "height_range_m": float(np.ptp(self.heights)),
                "class_fraction": {int(c): float(k / counts.sum()) for c, k in zip(classes, counts)},
                "start_goal_pairs": int(len(self.start_goal)), "hidden": self.hidden.to_dict(),
                **self.slope_stats()}

    # ---- file format ----------------------------------------------------
    def meta(self) -> dict:
        """The JSON-able metadata of the file format (also a dataset store's world attributes)."""
        return {"schema": SCHEMA, "name": self.name, "level": self.level, "seed": int(self.seed),
                "kind": self.kind, "cell_m": float(self.cell_m), "patch_m": float(self.patch_m),
                "source": self.source, "metadata": self.metadata, "hidden": self.hidden.to_dict()}

    def save(self, path: str | Path) -> Path:
        """Write atomically to ``path`` (``.world.npz`` appended if missing)."""
        path = Path(path)
        if not path.name.endswith(SUFFIX):
            path = path.with_name(path.name + SUFFIX)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = dict(heights=self.heights, patch_class=self.patch_class, patch_friction=self.patch_friction,
                      patch_hardness=self.patch_hardness, start_goal=self.start_goal,
                      meta=np.array(json.dumps(self.meta())))

        def write(tmp: str) -> None:
            with open(tmp, "wb") as f:  # a file object: np.savez would append ".npz" to a path
                np.savez_compressed(f, **arrays)

        atomic_write(path, write)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "World":
        """Read a ``.world.npz`` file; InputError naming the file on any problem."""
        path = Path(path)
        if not path.is_file():
            raise InputError("no such world file", path)
        try:
            with zipfile.ZipFile(path) as archive:
                members = _array_members(archive, path)
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in members}
        except InputError:
            raise
        except Exception as e:  # zipfile / numpy format errors
            raise InputError(f"not a readable world file ({type(e).__name__}: {e})", path) from None
        try:
            meta = json.loads(str(arrays["meta"]))
        except json.JSONDecodeError as e:
            raise InputError(f"world metadata is not JSON: {e}", path) from None
        if not isinstance(meta, dict):
            raise InputError(f"world metadata must be a JSON object, got {meta!r}", path)
        if meta.get("schema") != SCHEMA:
            raise InputError(f"unsupported world schema {meta.get('schema')!r} (expected {SCHEMA})", path)
        try:
            hidden = HiddenTerrain.from_dict(meta["hidden"], path) if "hidden" in meta else HiddenTerrain()
            return cls(heights=arrays["heights"], patch_class=arrays["patch_class"],
                       patch_friction=arrays["patch_friction"], patch_hardness=arrays["patch_hardness"],
                       start_goal=arrays["start_goal"], level=meta["level"], seed=meta["seed"],
                       name=meta["name"], kind=meta["kind"], cell_m=meta["cell_m"],
                       patch_m=meta["patch_m"], source=meta["source"], metadata=meta.get("metadata", {}),
                       hidden=hidden)
        except InputError as e:
            raise InputError(e.problem, path) from None
        except KeyError as e:
            raise InputError(f"world metadata lacks key {e}", path) from None


def _array_members(archive: zipfile.ZipFile, path: Path) -> list[str]:
    """The names of a world file's arrays, each checked from its ``.npy`` header alone (nothing allocated): present,
    and no larger than a world holds (:data:`MAX_HEIGHT_CELLS` values, a ``meta`` of :data:`MAX_META_BYTES`)."""
    names = [*_ARRAY_DTYPES, "meta"]
    stored = set(archive.namelist())
    missing = [name for name in names if f"{name}.npy" not in stored]
    if missing:
        raise InputError(f"world file lacks arrays {sorted(missing)}", path)
    for name in names:
        with archive.open(f"{name}.npy") as f:
            version = np.lib.format.read_magic(f)
            read_header = {(1, 0): np.lib.format.read_array_header_1_0,
                           (2, 0): np.lib.format.read_array_header_2_0}.get(version)
            if read_header is None:
                raise InputError(f"{name}: unsupported .npy format version {version}", path)
            shape, _, dtype = read_header(f)
        if name == "meta":
            validate.size((math.prod(shape) * dtype.itemsize,), "meta", path, at_most=MAX_META_BYTES, item_bytes=1,
                          what="bytes")
        else:
            validate.size(shape, name, path, at_most=MAX_HEIGHT_CELLS, item_bytes=dtype.itemsize)
    return names


def check_grid(n: int, what: str, path: str | Path | None = None) -> int:
    """``n`` if an ``n`` x ``n`` height map fits :data:`MAX_HEIGHT_CELLS`, else an InputError that says
    ``what`` asked for it and how large its array would be."""
    if n * n > MAX_HEIGHT_CELLS:
        side = math.isqrt(MAX_HEIGHT_CELLS)
        raise InputError(f"{what} is a {n} x {n} height map ({n * n * 4 / 2**30:.3g} GiB as float32, more to "
                         f"generate); at most {side} x {side} cells", path)
    return n


def load_worlds(directory: str | Path) -> list[World]:
    """All worlds in ``directory`` (sorted by file name); InputError if none."""
    directory = Path(directory)
    if not directory.is_dir():
        raise InputError("no such world directory", directory)
    files = sorted(directory.glob("*" + SUFFIX))
    if not files:
        raise InputError(f"no *{SUFFIX} files", directory)
    return [World.load(f) for f in files]


def resolve_world(path: str | Path) -> Path:
    """Accept a world file with or without the ``.world.npz`` suffix."""
    p = Path(path)
    if not p.exists() and not p.name.endswith(SUFFIX):
        q = p.with_name(p.name + SUFFIX)
        if q.exists():
            return q
    return p
