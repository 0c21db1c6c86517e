"""Route rules: endpoints on the map and inside the margin, separation, crossing the hardest region."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vertiadaptor.navigate.routes import RouteConfig, world_routes
from vertiadaptor.worlds.classes import Hardness


def _distance_to_segment(p, a, b) -> float:
    p, a, b = map(np.asarray, (p, a, b))
    t = np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0, 1)
    return float(np.linalg.norm(p - (a + t * (b - a))))


def _check_on_map(world, routes, config):
    limit = world.half_m - config.margin_m
    for r in routes:
        for x, y in (r.start, r.goal):
            assert abs(x) <= limit + 1e-9 and abs(y) <= limit + 1e-9, r
        assert math.isclose(r.start_yaw, math.atan2(r.goal[1] - r.start[1], r.goal[0] - r.start[0]))


def test_generated_routes_cross_a_rough_square(flat_world):
    # flat world with one 5 m x 5 m corrugated square centred at (6, -4): the steepest place by construction
    world = flat_world(40.0)
    x = np.arange(world.n) * world.cell_m - world.half_m
    xx, yy = np.meshgrid(x, x)
    rough = (np.abs(xx - 6) < 2.5) & (np.abs(yy + 4) < 2.5)
    world.heights[rough] = (0.3 * np.sin(2 * np.pi * xx[rough] / 1.0)).astype(np.float32)
    config = RouteConfig(separation_m=40.0, margin_m=4.0)
    routes = world_routes(world, 5, config)
    assert len(routes) == 5
    _check_on_map(world, routes, config)
    inner_side = 2 * (world.half_m - config.margin_m)
    for r in routes:
        assert r.length_m == pytest.approx(min(40.0, 0.75 * inner_side))  # 24 m on this 40 m world
        assert _distance_to_segment((6, -4), r.start, r.goal) < 2.5, r  # through the rough square
        assert abs(r.crosses[0] - 6) < 2.5 and abs(r.crosses[1] + 4) < 2.5
    headings = {round(math.degrees(math.atan2(r.goal[1] - r.start[1], r.goal[0] - r.start[0])) % 180) for r in routes}
    assert len(headings) == 5  # five different lines through the region


def test_generated_routes_prefer_soft_ground_on_flat_terrain(flat_world):
    world = flat_world(40.0)  # patches of 8 m: 5 x 5 patches; make patch (row 1, col 3) soft sand
    world.patch_class[1, 3], world.patch_hardness[1, 3] = 8, Hardness.SOFT
    world.patch_class[3, 1], world.patch_hardness[3, 1] = 8, Hardness.HARD
    routes = world_routes(world, 3, RouteConfig())
    # patch (1, 3) covers x in [4, 12), y in [-12, -4)
    for r in routes:
        assert 4 <= r.crosses[0] <= 12 and -12 <= r.crosses[1] <= -4
        assert _distance_to_segment(r.crosses, r.start, r.goal) < 1e-6


def test_verti_bench_pairs_are_shrunk_about_their_midpoints(flat_world):
    world = flat_world(60.0)
    world.source = "verti-bench"
    world.start_goal = np.array([[[25, 0, 0], [-25, 0, 0]],       # 50 m -> 40 m: (20, 0) -> (-20, 0)
                                 [[3, 4, 0], [9, 12, 0]],         # 10 m: unchanged
                                 [[29, 29, 0], [20, 20, 0]]],     # an endpoint in the edge margin: dropped
                                np.float32)
    routes = world_routes(world, 2, RouteConfig(separation_m=40.0, margin_m=4.0))
    assert [r.source for r in routes] == ["verti-bench"] * 2
    np.testing.assert_allclose([routes[0].start, routes[0].goal], [[20, 0], [-20, 0]], atol=1e-6)
    np.testing.assert_allclose([routes[1].start, routes[1].goal], [[3, 4], [9, 12]], atol=1e-6)
    again = world_routes(world, 3, RouteConfig(separation_m=40.0, margin_m=4.0))  # only 2 usable: reused
    assert again[2] == again[0]
