"""The global path: shortest ways on hand-made grids, detours through a gap in a wall, the path follower, and a
trial that gets through the gap only when guided."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from vertiadaptor.errors import ConfigError
from vertiadaptor.models.baselines.bicycle import KinematicBicycle
from vertiadaptor.navigate.guidance import GlobalPath, GuidanceConfig, PathFollower, plan_path, shortest_cells
from vertiadaptor.navigate.routes import Route
from vertiadaptor.navigate.trial import TrialConfig, run_trial
from vertiadaptor.sim import Simulator

GAP_Y = (4.0, 7.0)
"""the opening in the wall of ``walled``"""


def walled(flat_world, gap: bool = True):
    """A flat 30 m world with a 0.6 m wall along x in [-0.5, 0.5], open for y in GAP_Y when ``gap``."""
    world = flat_world(30.0, name="walled" if gap else "closed")
    xy = -world.half_m + np.arange(world.n) * world.cell_m
    heights = np.zeros((world.n, world.n), np.float32)
    heights[:, np.abs(xy) <= 0.5] = 0.6
    if gap:
        heights[(xy >= GAP_Y[0]) & (xy <= GAP_Y[1]), :] = 0.0
    return dataclasses.replace(world, heights=heights)


def test_shortest_cells_go_round_a_blocked_cell_and_refuse_a_cut_grid():
    ok = np.ones((3, 3), bool)
    ok[1, 1] = False
    cells = shortest_cells(ok, (0, 0), (2, 2), step_m=1.0)
    steps = np.diff(np.array(cells), axis=0)
    assert cells[0] == (0, 0) and cells[-1] == (2, 2) and (1, 1) not in cells
    assert (np.abs(steps) <= 1).all() and np.hypot(*steps.T).sum() == pytest.approx(2 + math.sqrt(2))
    ok[:, 1] = False
    assert shortest_cells(ok, (0, 0), (2, 2), step_m=1.0) is None
    assert shortest_cells(ok, (0, 0), (0, 0), step_m=1.0) == [(0, 0)]


def test_the_path_detours_through_the_gap(flat_world):
    world = walled(flat_world)
    path = plan_path(world, (-8.0, 0.0), (8.0, 0.0), GuidanceConfig(slope_limits_deg=(20.0,)))
    assert path is not None and path.limit_deg == 20.0
    np.testing.assert_allclose(path.points[[0, -1]], [[-8.0, 0.0], [8.0, 0.0]])
    crossing = path.points[np.abs(path.points[:, 0]) <= 0.75]
    assert len(crossing) and (crossing[:, 1] > GAP_Y[0]).all() and (crossing[:, 1] < GAP_Y[1]).all()
    # no way through the gap is shorter than the straight lines to its near edge; 8-neighbour steps through
    # cells flatter than the limit (the wall's steep rim ~0.5 m wide) cost at most the octile distance to a
    # point 1 m inside the gap, plus a cell diagonal at each end
    octile = lambda dx, dy: max(dx, dy) + (math.sqrt(2) - 1) * min(dx, dy)  # noqa: E731
    assert 2 * math.hypot(8.0, GAP_Y[0]) <= path.length_m <= 2 * octile(8.0, GAP_Y[0] + 1.0) + 2 * math.sqrt(0.5)


def test_limits_are_tried_in_order_and_none_connects_means_no_path(flat_world):
    closed = walled(flat_world, gap=False)
    assert plan_path(closed, (-8.0, 0.0), (8.0, 0.0), GuidanceConfig(slope_limits_deg=(20.0, 45.0))) is None
    over = plan_path(closed, (-8.0, 0.0), (8.0, 0.0), GuidanceConfig(slope_limits_deg=(20.0, 89.0)))
    assert over.limit_deg == 89.0 and over.length_m == pytest.approx(16.0, abs=0.3)
    assert plan_path(closed, (-8.0, 0.0), (8.0, 0.0), GuidanceConfig()) is None
    region = (-10.0, 10.0, -2.0, 2.0)  # the gap lies outside it: no way round inside the region
    assert plan_path(walled(flat_world), (-8.0, 0.0), (8.0, 0.0), GuidanceConfig(slope_limits_deg=(20.0,)),
                     region) is None
    with pytest.raises(ConfigError):
        GuidanceConfig(slope_limits_deg=(95.0,))


def test_the_follower_steers_a_lookahead_along_and_never_goes_back():
    path = GlobalPath(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]), 20.0)
    follow = PathFollower(path, lookahead_m=3.0)
    np.testing.assert_allclose(follow.target((2.0, 0.5)), [5.0, 0.0])
    np.testing.assert_allclose(follow.target((9.5, 0.2)), [10.0, 2.5])
    np.testing.assert_allclose(follow.target((2.0, 0.0)), [10.0, 2.5])  # driven back: the progress stays
    np.testing.assert_allclose(follow.target((10.2, 9.0)), [10.0, 10.0])  # past the end: the goal itself
    assert follow.progress_m == pytest.approx(19.0)


def test_a_guided_trial_gets_through_the_gap_an_unguided_one_stalls_at_the_wall(flat_world, stand_in):
    world = walled(flat_world)
    sim = Simulator(world)
    route = Route(world.name, 0, (-8.0, 0.0), (8.0, 0.0), "test")
    rules = TrialConfig(timeout_s=30.0, timing="wait")
    straight = run_trial(sim, route, stand_in(speed_mps=1.5), KinematicBicycle().prior(), rules).record
    assert not straight["success"] and max(p[0] for p in straight["path"]) < 0.0
    path = plan_path(world, route.start, route.goal, GuidanceConfig(slope_limits_deg=(20.0,)))
    # pure pursuit cuts corners by about its lookahead's reach: 1.5 m keeps it off the gap's corner (at 3 m it
    # clips the wall there and rolls over)
    guided = run_trial(sim, route, stand_in(speed_mps=1.5), KinematicBicycle().prior(), rules,
                       guide=PathFollower(path, 1.5)).record
    assert guided["success"]
    at_wall = np.array([p for p in guided["path"] if abs(p[0]) <= 0.5])
    assert (at_wall[:, 1] > GAP_Y[0]).all() and (at_wall[:, 1] < GAP_Y[1]).all()
