"""Procedural world generator (deterministic from the seed).

Heights = spectrally shaped noise hills (power-law spectrum, wavelengths
above ~6 m) + rocks and pits (rounded bumps comparable to the vehicle) +
small-scale roughness. The hill amplitude is then solved for by bisection so
that the mean slope at cell resolution hits the level's target (low 3 deg,
medium 8 deg, high 18 deg): levels are *defined* by their slope statistics,
not by a hand-picked amplitude. Surface classes follow Verti-Bench's layout:
square patches (8 m) grouped into Voronoi clusters of a few classes, which
walk through a fixed cycle with the seed so that a handful of consecutive
worlds covers every class (a training set that misses a class cannot learn
it); rigid patches draw friction ~ N(mean, sd), deformable patches a
hardness. Hidden terrain multipliers (``worlds.hidden``), when asked for,
come from a generator of their own seeded by (seed, level, kind), so they
leave every other draw as it was.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from .classes import DEFORMABLE_IDS, IS_DEFORMABLE, RIGID_IDS, Hardness, sample_friction
from .hidden import HIDDEN_STREAM, NO_HIDDEN, HiddenChoice
from .world import KINDS, LEVELS, World, check_grid


@dataclass(frozen=True)
class LevelSpec:
    """What distinguishes the elevation levels."""

    target_mean_slope_deg: float
    spectral_exponent: float  # power spectrum ~ f^-beta; lower = rougher hills
    rocks_per_100m2: float
    rock_height_m: tuple[float, float]
    rock_radius_m: tuple[float, float]
    pit_fraction: float  # share of rocks that are pits instead
    roughness_m: float  # sd of the small-scale roughness


LEVEL_SPECS: dict[str, LevelSpec] = {
    "low": LevelSpec(3.0, 4.0, 0.2, (0.03, 0.08), (0.2, 0.5), 0.2, 0.004),
    "medium": LevelSpec(8.0, 3.6, 0.6, (0.05, 0.15), (0.2, 0.6), 0.25, 0.008),
    "high": LevelSpec(18.0, 3.2, 1.2, (0.08, 0.25), (0.2, 0.7), 0.3, 0.015),
}
MIN_HILL_WAVELENGTH_M = 6.0
MAX_HILL_WAVELENGTH_M = 60.0
NUM_START_GOAL = 10
START_GOAL_RADIUS_FRACTION = 60.0 / 129.0  # as Verti-Bench: start/goal on a circle, pairs opposite
START_GOAL_EDGE_MARGIN_M = 2.0


def _spectral_noise(n: int, cell_m: float, beta: float, rng: np.random.Generator) -> np.ndarray:
    """(n, n) zero-mean, unit-sd noise with power ~ f^-beta inside the hill band."""
    white = rng.standard_normal((n, n))
    fy = np.fft.fftfreq(n, d=cell_m)[:, None]
    fx = np.fft.rfftfreq(n, d=cell_m)[None, :]
    f = np.hypot(fx, fy)
    f_lo, f_hi = 1.0 / MAX_HILL_WAVELENGTH_M, 1.0 / MIN_HILL_WAVELENGTH_M
    amp = np.power(np.maximum(f, f_lo), -beta / 2) * np.exp(-((f / f_hi) ** 2))
    amp[0, 0] = 0.0
    field = np.fft.irfft2(np.fft.rfft2(white) * amp, s=(n, n))
    return (field - field.mean()) / field.std()


def _bumps(n: int, cell_m: float, spec: LevelSpec, rng: np.random.Generator) -> np.ndarray:
    """(n, n) rocks (positive) and pits (negative) as raised-cosine bumps."""
    size = (n - 1) * cell_m
    out = np.zeros((n, n))
    count = rng.poisson(spec.rocks_per_100m2 * size * size / 100.0)
    for _ in range(count):
        cx, cy = rng.uniform(0, size, 2)
        r = rng.uniform(*spec.rock_radius_m)
        h = rng.uniform(*spec.rock_height_m) * (-1 if rng.random() < spec.pit_fraction else 1)
        j0, j1 = max(0, int((cx - r) / cell_m)), min(n, int((cx + r) / cell_m) + 2)
        i0, i1 = max(0, int((cy - r) / cell_m)), min(n, int((cy + r) / cell_m) + 2)
        yy, xx = np.mgrid[i0:i1, j0:j1] * cell_m
        d = np.hypot(xx - cx, yy - cy) / r
        bump = h * 0.5 * (1 + np.cos(np.pi * np.minimum(d, 1.0)))
        region = out[i0:i1, j0:j1]
        out[i0:i1, j0:j1] = np.where(np.abs(bump) > np.abs(region), bump, region)
    return out


def _mean_slope_deg(h: np.ndarray, cell_m: float) -> float:
    gy, gx = np.gradient(h, cell_m)
    return float(np.degrees(np.arctan(np.hypot(gx, gy))).mean())


def _solve_amplitude(hills: np.ndarray, rest: np.ndarray, cell_m: float, target_deg: float) -> float:
    """Hill amplitude (m) with mean slope of ``amp * hills + rest`` equal to the target."""
    if _mean_slope_deg(rest, cell_m) >= target_deg:
        return 0.0
    lo, hi = 0.0, 1.0
    while _mean_slope_deg(hi * hills + rest, cell_m) < target_deg:
        lo, hi = hi, hi * 2
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if _mean_slope_deg(mid * hills + rest, cell_m) < target_deg:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-4 * hi:
            break
    return 0.5 * (lo + hi)


# Class order each kind's worlds walk through: rigid and deformable ids
# interleaved so that every 4 consecutive mixed classes hold both kinds.
CLASS_CYCLE: dict[str, tuple[int, ...]] = {
    "rigid": RIGID_IDS,
    "deformable": DEFORMABLE_IDS,
    "mixed": (0, 1, 7, 2, 3, 8, 4, 5, 9, 6),
}
CLASSES_PER_WORLD: dict[str, int] = {"rigid": 3, "deformable": 2, "mixed": 4}


def world_classes(kind: str, seed: int, level: str) -> list[int]:
    """The class ids of world ``seed`` of ``level``: the next CLASSES_PER_WORLD
    classes of CLASS_CYCLE[kind], so any ceil(|cycle| / per world) consecutive
    seeds of one level (3 mixed, 3 rigid, 2 deformable) cover every class of
    the kind; levels start one window apart."""
    cycle, per_world = CLASS_CYCLE[kind], CLASSES_PER_WORLD[kind]
    start = (seed + LEVELS.index(level)) * per_world
    return [cycle[(start + i) % len(cycle)] for i in range(per_world)]


def _class_layout(num_patches: int, chosen: list[int], rng: np.random.Generator) -> np.ndarray:
    """(P, P) class ids: Voronoi clusters over patch centres, each chosen class
    owning at least one site."""
    num_sites = max(len(chosen), int(rng.integers(4, 11)))
    site_class = np.array(chosen + list(rng.choice(chosen, size=num_sites - len(chosen))))
    sites = rng.uniform(0, num_patches, size=(num_sites, 2))
    centres = np.stack(np.meshgrid(np.arange(num_patches) + 0.5, np.arange(num_patches) + 0.5, indexing="ij"), -1)
    nearest = np.argmin(((centres[:, :, None, :] - sites[None, None]) ** 2).sum(-1), -1)
    return site_class[nearest].astype(np.uint8)


def start_goal_ring(world_half_m: float, heights_at, count: int = NUM_START_GOAL) -> np.ndarray:
    """(count, 2, 3) start/goal pairs on a ring, each goal opposite its start,
    at least START_GOAL_EDGE_MARGIN_M inside the world edge."""
    r = min(START_GOAL_RADIUS_FRACTION * 2 * world_half_m, world_half_m - START_GOAL_EDGE_MARGIN_M)
    ang = 2 * np.pi * np.arange(count) / count
    start = np.stack([r * np.cos(ang), r * np.sin(ang)], -1)
    pairs = np.stack([start, -start], 1)  # (count, 2, 2)
    z = heights_at(pairs)
    return np.concatenate([pairs, z[..., None]], -1).astype(np.float32)


def grid_cells(size_m: float, cell_m: float) -> int:
    """Height-map cells along an edge of a ``size_m`` world at ``cell_m``."""
    return int(round(size_m / cell_m)) + 1


def generate_world(level: str, kind: str = "rigid", seed: int = 0, size_m: float = 129.0,
                   cell_m: float = 0.1, patch_m: float = 8.0, name: str | None = None,
                   hidden: HiddenChoice = NO_HIDDEN) -> World:
    """A procedural world of ``level`` (low/medium/high) and ``kind``
    (rigid/deformable/mixed), deterministic in all arguments. Its hidden
    multipliers are drawn from the ranges of ``hidden`` (``worlds.hidden``)
    with ``default_rng([seed, level, kind, HIDDEN_STREAM])``."""
    if level not in LEVELS:
        raise InputError(f"unknown level {level!r}; choose from {', '.join(LEVELS)}")
    if kind not in KINDS:
        raise InputError(f"unknown kind {kind!r}; choose from {', '.join(KINDS)}")
    if not (size_m >= 10 * cell_m and cell_m > 0):
        raise InputError(f"size_m must be at least 10 cells (got size_m={size_m}, cell_m={cell_m})")
    spec = LEVEL_SPECS[level]
    seed_words = [seed, LEVELS.index(level), KINDS.index(kind)]
    hidden_terrain = hidden.draw(np.random.default_rng([*seed_words, HIDDEN_STREAM]))
    rng = np.random.default_rng(seed_words)
    n = check_grid(grid_cells(size_m, cell_m), f"a {size_m:g} m world at {cell_m:g} m cells")
    hills = _spectral_noise(n, cell_m, spec.spectral_exponent, rng)
    rough = spec.roughness_m * _spectral_noise(n, cell_m, 0.0, rng) if spec.roughness_m else 0.0
    rest = _bumps(n, cell_m, spec, rng) + rough
    amp = _solve_amplitude(hills, rest, cell_m, spec.target_mean_slope_deg)
    heights = amp * hills + rest
    heights -= heights.min()

    num_patches = max(1, int(math.floor((n - 1) * cell_m / patch_m)))
    patch_class = _class_layout(num_patches, world_classes(kind, seed, level), rng)
    deform = IS_DEFORMABLE[patch_class]
    friction = sample_friction(patch_class, rng)
    hardness = np.where(deform, rng.integers(int(Hardness.HARD), int(Hardness.SOFT) + 1, patch_class.shape),
                        int(Hardness.RIGID))
    world = World(heights=heights.astype(np.float32), patch_class=patch_class, patch_friction=friction,
                  patch_hardness=hardness, level=level, seed=seed, kind=kind, cell_m=cell_m, patch_m=patch_m,
                  source="procedural", name=name or f"{level}-{kind}-{seed:04d}",
                  metadata={"hill_amplitude_m": amp, "generator": "spectral-hills+bumps/2"},
                  hidden=hidden_terrain)
    world.start_goal = start_goal_ring(world.half_m, world.height_at)
    return world

