"""Import worlds from a Verti-Bench checkout.

Reads Verti-Bench's own layout (``envs/data/BenchMaps/sampled_maps`` in its
repository): ``Worlds/N.bmp`` (8-bit height image, row 0 = north) and
``Configs/Final/configN_LEVEL.yaml`` (terrain size and height range, 16 x 16
surface patches with class and friction, rock obstacles, 10 start/goal
pairs), with ``labelsN_LEVEL.npy`` (1 m class map) used as a cross-check.

Scaling. Verti-Bench sizes its worlds for a full-size vehicle and shrinks
terrain and obstacles for small ones. Here ``terrain_scale`` scales the
terrain uniformly (horizontal extent, heights and start/goal positions, so
slopes are unchanged) and ``rock_scale`` scales the rocks alone. Defaults:
terrain 1.0 (129 m x 129 m at 0.1 m, as in the paper) and rocks 0.1 (the
~4.4 m full-size boulders become ~0.4 m, about the size of the 1/10-scale
vehicle, as on a physical rock testbed). Rocks are baked into the height map
as raised-cosine bumps. Verti-Bench's configs hold no soil parameters for
deformable patches; their hardness is drawn per patch from a generator
seeded by the world id (recorded in the metadata). Hidden terrain multipliers
(``worlds.hidden``), when asked for, are drawn from a generator of their own
seeded by the world id too.
"""

from __future__ import annotations

import contextlib
import math
import re
from pathlib import Path
from typing import Iterator

import numpy as np
from PIL import Image
from scipy.ndimage import map_coordinates

from .. import validate
from ..errors import InputError
from ..files import read_yaml
from .classes import FRICTION_MEAN, IS_DEFORMABLE, Hardness, class_id
from .hidden import HIDDEN_STREAM, NO_HIDDEN, HiddenChoice
from .world import MAX_CELL_M, MAX_HEIGHT_CELLS, World, check_grid

LEVEL_NAMES = {"low": "low", "mid": "medium", "medium": "medium", "high": "high"}
FULL_SIZE_ROCK_M = 4.4
ROCK_HEIGHT_FRACTION = 0.5  # a baked rock rises half its footprint diameter
MAX_ROCK_SCALE = 10.0
"""the largest ``obstacles.rocks[k].scale`` and ``rock_scale``: a 44 m rock at full size (Verti-Bench's scales
are below 1.2)"""
MAX_TERRAIN_SCALE = 10.0
"""the largest ``terrain_scale``: Verti-Bench's 129 m worlds tenfold, 1.3 km"""
_CONFIG_RE = re.compile(r"^config(\d+)_(low|mid|medium|high)\.yaml$")
PACKAGED = Path(__file__).resolve().with_name("verti_bench_data")
"""the Verti-Bench worlds packaged with the project (the presets' test worlds, in Verti-Bench's layout)"""
MAX_EXTENT_M = (math.isqrt(MAX_HEIGHT_CELLS) - 1) * MAX_CELL_M
"""the largest |x|, |y| (m) a config's rock may have: the edge of the largest world (4096 m); a rock beyond the
map is left out, one beyond this is a broken config"""


def find_worlds(src: str | Path) -> dict[int, tuple[Path, Path]]:
    """World id -> (height image, config) for every world in a Verti-Bench folder."""
    src = Path(src)
    worlds_dir, config_dir = src / "Worlds", src / "Configs" / "Final"
    for d in (src, worlds_dir, config_dir):
        if not d.is_dir():
            raise InputError("not a Verti-Bench folder: expected subfolders Worlds/ and Configs/Final/", d)
    found: dict[int, tuple[Path, Path]] = {}
    for cfg in sorted(config_dir.glob("config*.yaml")):
        m = _CONFIG_RE.match(cfg.name)
        if m:
            found[int(m.group(1))] = (worlds_dir / f"{m.group(1)}.bmp", cfg)
    if not found:
        raise InputError("no configN_LEVEL.yaml files", config_dir)
    return dict(sorted(found.items()))


def _read_config(path: Path) -> dict:
    cfg = read_yaml(path)
    for key in ("terrain", "textures", "positions"):
        if not isinstance(cfg, dict) or key not in cfg:
            raise InputError(f"config lacks the '{key}' section", path)
    for key, kind in (("terrain", dict), ("textures", list), ("positions", list)):
        if not isinstance(cfg[key], kind):
            raise InputError(f"'{key}' must be a {'mapping' if kind is dict else 'list'}, got "
                             f"{type(cfg[key]).__name__}", path)
    if not all(isinstance(t, dict) for t in cfg["textures"]):
        raise InputError("every texture entry must be a mapping", path)
    obstacles = cfg.get("obstacles") or {}
    rocks = (obstacles.get("rocks") or []) if isinstance(obstacles, dict) else None
    if not isinstance(rocks, list):
        raise InputError("obstacles.rocks must be a list", path)
    for k, rock in enumerate(rocks):
        position = rock.get("position") if isinstance(rock, dict) else None
        if not isinstance(position, dict) or not {"x", "y"} <= set(position):
            raise InputError(f"obstacles.rocks[{k}] lacks its position {{x, y}}", path)
        for name, value in (("position.x", position["x"]), ("position.y", position["y"])):
            validate.number(value, f"obstacles.rocks[{k}].{name}", path, at_least=-MAX_EXTENT_M,
                            at_most=MAX_EXTENT_M)
        validate.number(rock.get("scale", 1.0), f"obstacles.rocks[{k}].scale", path, at_least=0,
                        at_most=MAX_ROCK_SCALE)
    return cfg


def _read_height_image(path: Path) -> np.ndarray:
    """The 8-bit height image (rows, cols) as float64, its size checked from the header (at most
    :data:`MAX_HEIGHT_CELLS` pixels) before any pixel is decoded."""
    if not path.is_file():
        raise InputError("height image missing", path)
    try:
        with _pillow_size_check_off():  # Pillow's own refuses only past 179 M pixels, with a traceback
            image = Image.open(path)
        with image:
            validate.size(image.size[::-1], "height image", path, at_most=MAX_HEIGHT_CELLS, item_bytes=8,
                          what="pixels")
            img = np.asarray(image.convert("L"), dtype=np.float64)
    except OSError as e:
        raise InputError(f"cannot read height image: {e}", path) from None
    if img.ndim != 2 or img.shape[0] != img.shape[1]:
        raise InputError(f"height image must be square, got {img.shape}", path)
    return img[::-1]  # row 0 = south, as World expects


@contextlib.contextmanager
def _pillow_size_check_off() -> Iterator[None]:
    """Pillow's decompression-bomb check off inside the block (the caller bounds the image's size itself)."""
    limit, Image.MAX_IMAGE_PIXELS = Image.MAX_IMAGE_PIXELS, None
    try:
        yield
    finally:
        Image.MAX_IMAGE_PIXELS = limit


def _patch_grid(cfg: dict, path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(P, P) class ids, friction and deformable flag from the textures list, row 0 = south."""
    textures = cfg["textures"]
    for k, t in enumerate(textures):
        index = t.get("index")
        if not isinstance(index, list) or len(index) != 2:
            raise InputError(f"textures[{k}] needs an index [row, col], got {index!r}", path)
        for j, v in enumerate(index):
            validate.integer(v, f"textures[{k}].index[{j}]", path, at_least=0)
    idx = np.array([t["index"] for t in textures], dtype=np.int64).reshape(len(textures), 2)
    if not len(textures):
        raise InputError("textures is empty", path)
    p = int(idx.max()) + 1
    if len(textures) != p * p:
        raise InputError(f"textures must form a full square grid, got {len(textures)} entries for {p}x{p}", path)
    cls = np.zeros((p, p), np.uint8)
    fric = np.full((p, p), np.nan, np.float32)
    for k, (t, (r, c)) in enumerate(zip(textures, idx)):
        validate.has_keys(t, ("terrain_type",), f"textures[{k}] (patch {r},{c})", path)
        try:
            cls[r, c] = class_id(validate.text(t["terrain_type"], f"textures[{k}].terrain_type", path))
        except ValueError as e:
            raise InputError(f"patch {r},{c}: {e}", path) from None
        if "friction" in t:
            fric[r, c] = validate.number(t["friction"], f"patch {r},{c}: friction", path, above=0)
        if bool(t.get("is_deformable", False)) != bool(IS_DEFORMABLE[cls[r, c]]):
            raise InputError(f"patch {r},{c}: is_deformable disagrees with class {t['terrain_type']}", path)
    return cls[::-1], fric[::-1], IS_DEFORMABLE[cls[::-1]]


def _patch_size(cfg: dict, path: Path) -> float:
    """Patch edge (m) from the spacing of neighbouring texture centres (8 m in Verti-Bench)."""
    centres = {tuple(t["index"]): (k, t.get("center_position")) for k, t in enumerate(cfg["textures"])}
    (ka, a), (kb, b) = centres.get((0, 0), (0, None)), centres.get((0, 1), (0, None))
    if isinstance(a, dict) and isinstance(b, dict) and "x" in a and "x" in b:
        size = abs(validate.number(b["x"], f"textures[{kb}].center_position.x", path)
                   - validate.number(a["x"], f"textures[{ka}].center_position.x", path))
        if size > 0:
            return size
        raise InputError(f"textures[{ka}] and textures[{kb}] (patches 0,0 and 0,1) have the same "
                         "center_position.x", path)
    return 2 * float(cfg["terrain"]["length"]) / (int(len(cfg["textures"]) ** 0.5))


def _bake_rocks(heights: np.ndarray, cell_m: float, rocks: list[dict], rock_scale: float,
                terrain_scale: float) -> int:
    """Raise raised-cosine bumps at each rock into ``heights`` (n, n) in place; returns the count."""
    n = heights.shape[0]
    half = (n - 1) * cell_m / 2
    for rock in rocks:
        pos, s = rock["position"], float(rock.get("scale", 1.0))
        cx, cy = pos["x"] * terrain_scale + half, pos["y"] * terrain_scale + half
        r = 0.5 * FULL_SIZE_ROCK_M * s * rock_scale
        j0, j1 = max(0, int((cx - r) / cell_m)), min(n, int((cx + r) / cell_m) + 2)
        i0, i1 = max(0, int((cy - r) / cell_m)), min(n, int((cy + r) / cell_m) + 2)
        if j0 >= j1 or i0 >= i1:
            continue
        yy, xx = np.mgrid[i0:i1, j0:j1] * cell_m
        d = np.minimum(np.hypot(xx - cx, yy - cy) / r, 1.0)
        region = heights[i0:i1, j0:j1]
        base = float(np.median(region[d < 1])) if (d < 1).any() else float(region.mean())
        bump = base + ROCK_HEIGHT_FRACTION * 2 * r * 0.5 * (1 + np.cos(np.pi * d))
        heights[i0:i1, j0:j1] = np.where(d < 1, np.maximum(region, bump), region)
    return len(rocks)


def import_world(src: str | Path, world_id: int, terrain_scale: float = 1.0, rock_scale: float = 0.1,
                 cell_m: float = 0.1, hidden: HiddenChoice = NO_HIDDEN) -> World:
    """One Verti-Bench world as a World at ``cell_m`` resolution, its hidden multipliers drawn from the ranges
    of ``hidden`` (``worlds.hidden``) with ``default_rng([world_id, HIDDEN_STREAM])``.

    Over 60 lines because it is the import recipe in order (checks, height map, rocks, textures to surface
    patches, start / goal pairs), each step a few lines on the previous one's arrays."""
    if not all(math.isfinite(v) for v in (terrain_scale, rock_scale, cell_m)) or not (
            terrain_scale > 0 and rock_scale >= 0 and cell_m > 0):
        raise InputError(f"scales and cell size must be positive (terrain_scale={terrain_scale}, "
                         f"rock_scale={rock_scale}, cell_m={cell_m})")
    validate.number(rock_scale, "rock_scale", at_least=0, at_most=MAX_ROCK_SCALE)
    validate.number(terrain_scale, "terrain_scale", above=0, at_most=MAX_TERRAIN_SCALE)
    hidden_terrain = hidden.draw(np.random.default_rng([world_id, HIDDEN_STREAM]))
    worlds = find_worlds(src)
    if world_id not in worlds:
        raise InputError(f"world {world_id} not found; available ids: {_ranges(list(worlds))}", src)
    image_path, cfg_path = worlds[world_id]
    cfg = _read_config(cfg_path)
    level = LEVEL_NAMES[_CONFIG_RE.match(cfg_path.name).group(2)]
    terrain = cfg["terrain"]
    missing = [k for k in ("length", "min_height", "max_height") if k not in terrain]
    if missing:
        raise InputError(f"terrain section lacks {', '.join(missing)}", cfg_path)
    length = validate.number(terrain["length"], "terrain.length", cfg_path)
    half = length * terrain_scale
    h_min = validate.number(terrain["min_height"], "terrain.min_height", cfg_path)
    h_max = validate.number(terrain["max_height"], "terrain.max_height", cfg_path)
    if half <= 0 or h_max < h_min:
        raise InputError(f"terrain.length must be positive and max_height >= min_height (got length "
                         f"{terrain['length']!r}, heights {h_min:g}..{h_max:g})", cfg_path)
    n = check_grid(int(round(2 * half / cell_m)) + 1, f"terrain.length {length:g} m (a {2 * half:g} m world at "
                   f"terrain scale {terrain_scale:g}) at {cell_m:g} m cells", cfg_path)
    img = _read_height_image(image_path)
    src_heights = (h_min + img / 255.0 * (h_max - h_min)) * terrain_scale
    m = img.shape[0]
    coords = (np.arange(n) * cell_m) / (2 * half) * (m - 1)  # output node -> source pixel coordinate
    gi, gj = np.meshgrid(coords, coords, indexing="ij")
    heights = map_coordinates(src_heights, [gi, gj], order=3, mode="nearest")
    rocks = (cfg.get("obstacles") or {}).get("rocks") or []
    num_rocks = _bake_rocks(heights, cell_m, rocks, rock_scale, terrain_scale) if rock_scale > 0 else 0

    patch_class, friction, deform = _patch_grid(cfg, cfg_path)
    if np.isnan(friction[~deform]).any():
        raise InputError("a rigid patch lacks its friction", cfg_path)
    friction = np.where(deform, FRICTION_MEAN[patch_class], friction)
    rng = np.random.default_rng([world_id, 0xB0])
    hardness = np.where(deform, rng.integers(int(Hardness.HARD), int(Hardness.SOFT) + 1, patch_class.shape),
                        int(Hardness.RIGID))
    pairs = []
    for k, pair in enumerate(cfg["positions"]):
        try:
            pairs.append([[validate.number(v, f"positions[{k}].{end}", cfg_path) for v in pair[end][:2]]
                          for end in ("start", "goal")])
        except (KeyError, TypeError, IndexError):
            raise InputError(f"positions[{k}] lacks start/goal", cfg_path) from None
        if any(len(p) != 2 for p in pairs[-1]):
            raise InputError(f"positions[{k}]: start and goal need x and y", cfg_path)
    try:
        world = World(heights=heights.astype(np.float32), patch_class=patch_class, patch_friction=friction,
                      patch_hardness=hardness, level=level, seed=world_id, kind=str(cfg.get("terrain_type", "rigid")),
                      cell_m=cell_m, patch_m=_patch_size(cfg, cfg_path) * terrain_scale, source="verti-bench",
                      name=f"vb-{world_id:03d}-{level}",
                      metadata={"verti_bench_id": world_id, "config": cfg_path.name, "terrain_scale": terrain_scale,
                                "rock_scale": rock_scale, "rocks_baked": num_rocks,
                                "obstacle_density": cfg.get("obstacle_density"),
                                "deformable_hardness": "sampled per patch, seed = world id "
                                                       "(not in Verti-Bench config)"},
                      hidden=hidden_terrain)
        xy = np.asarray(pairs, dtype=np.float64).reshape(-1, 2, 2) * terrain_scale  # (G, 2, 2)
        world.start_goal = np.concatenate([xy, world.height_at(xy)[..., None]], -1).astype(np.float32)  # as stored
        world.validate()
    except InputError as e:
        raise InputError(e.problem, cfg_path) from None
    return world


def read_label_map(src: str | Path, world_id: int) -> np.ndarray | None:
    """Verti-Bench's own (129, 129) class map of a world, row 0 = south, or None if
    absent. Pixel (i, j) is the 1 m cell whose centre lies at x = -63.5 + j,
    y = -64.5 + i metres (the original image's pixel (r, c) has its north-west
    corner at x = -64 + c, y = 64 - r)."""
    _, cfg_path = find_worlds(src)[world_id]
    path = cfg_path.with_name(cfg_path.name.replace("config", "labels").replace(".yaml", ".npy"))
    if not path.is_file():
        return None
    return np.load(path, allow_pickle=False)[::-1]


def _ranges(ids: list[int]) -> str:
    """Sorted ids as compact ranges: [1, 2, 3, 5] -> '1-3,5'."""
    runs: list[str] = []
    start = prev = ids[0]
    for i in ids[1:] + [None]:
        if i is None or i != prev + 1:
            runs.append(f"{start}-{prev}" if prev != start else f"{start}")
            start = i
        prev = i
    return ",".join(runs)
