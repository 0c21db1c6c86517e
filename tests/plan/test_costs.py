"""The MPPI cost terms (plan/costs.py) on hand-made trajectories, against closed-form values."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from vertiadaptor.errors import ConfigError
from vertiadaptor.plan import TERMS, CostConfig, cost_terms, trajectory_cost

BOUNDS = (0.0, 10.0, 0.0, 10.0)
ZERO = CostConfig(**{name: 0.0 for name in ("goal_distance", "terminal_distance", "roll", "pitch", "rollover",
                                            "off_map", "obstacle", "steer_effort", "speed_effort",
                                            "steer_smoothness", "speed_smoothness")})


def path(xy, roll=None, pitch=None):
    """Poses (1, H+1, 6) through the xy points (H+1, 2), with the given roll and pitch per pose."""
    xy = torch.as_tensor(xy, dtype=torch.float64)
    poses = torch.zeros(len(xy), 6, dtype=torch.float64)
    poses[:, :2] = xy
    if roll is not None:
        poses[:, 3] = torch.as_tensor(roll, dtype=torch.float64)
    if pitch is not None:
        poses[:, 4] = torch.as_tensor(pitch, dtype=torch.float64)
    return poses[None]


def terms(poses, controls=None, goal=(5.0, 5.0), previous=None, **weights):
    controls = torch.zeros(1, poses.shape[1] - 1, 2, dtype=torch.float64) if controls is None else controls
    config = CostConfig(**{**ZERO.__dict__, **weights})
    out = cost_terms(poses, controls, torch.tensor(goal, dtype=torch.float64), BOUNDS, config, previous)
    assert list(out) == list(TERMS)
    return {k: float(v[0]) for k, v in out.items()}


def only(name, value):
    """Every term zero except ``name``."""
    return {k: pytest.approx(value if k == name else 0.0, abs=1e-12) for k in TERMS}


def test_goal_distance_sums_the_predicted_steps_and_the_terminal_term_takes_the_last():
    # straight from (5, 1) towards the goal (5, 5) at 0.5 m a step: distances 3.5, 3, 2.5, 2 after the start
    poses = path([[5.0, 1.0 + 0.5 * t] for t in range(5)])
    assert terms(poses, goal=(5.0, 5.0), goal_distance=2.0) == only("goal_distance", 2.0 * (3.5 + 3 + 2.5 + 2))
    assert terms(poses, goal=(5.0, 5.0), terminal_distance=3.0) == only("terminal_distance", 3.0 * 2.0)
    # a 3-4-5 offset; the goal's z is not used
    still = path([[8.0, 9.0]] * 4)
    assert terms(still, goal=(5.0, 5.0, 7.0), goal_distance=1.0) == only("goal_distance", 3 * 5.0)


def test_roll_and_pitch_are_squared_and_summed_over_the_predicted_poses():
    roll, pitch = [0.4, 0.1, -0.2, 0.3], [0.9, -0.05, 0.25, 0.0]  # pose 0 is the current one: not counted
    poses = path([[5.0, 5.0]] * 4, roll, pitch)
    assert terms(poses, roll=3.0) == only("roll", 3.0 * (0.01 + 0.04 + 0.09))
    assert terms(poses, pitch=2.0) == only("pitch", 2.0 * (0.0025 + 0.0625))


def test_rollover_counts_the_steps_whose_body_z_is_tilted_past_the_limit():
    rng = np.random.default_rng(0)
    roll, pitch = rng.uniform(-1.4, 1.4, 41), rng.uniform(-1.4, 1.4, 41)
    yaw = rng.uniform(-math.pi, math.pi, 41)
    poses = path([[5.0, 5.0]] * 41, roll, pitch)
    poses[0, :, 5] = torch.as_tensor(yaw)
    # oracle: the angle between the body z axis (ZYX Euler rotation) and world z
    body_z = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], -1)).apply([0.0, 0.0, 1.0])
    tilt = np.degrees(np.arccos(body_z[:, 2]))
    assert CostConfig().tilt_limit_rad == pytest.approx(math.radians(70.0))  # the simulator's flip threshold
    expected = int((tilt[1:] > 70.0).sum())
    assert 0 < expected < 40
    assert terms(poses, rollover=7.0) == only("rollover", 7.0 * expected)
    assert terms(poses, rollover=7.0, tilt_limit_rad=math.radians(30.0)) == \
        only("rollover", 7.0 * int((tilt[1:] > 30.0).sum()))


def test_off_map_counts_the_steps_within_the_margin_of_the_edge_or_outside():
    # bounds 0..10 m, margin 1 m: (0.5, 5) edge band, (5, 5) inside, (9.5, 5) band, (11, 5) outside,
    # (5, -1) outside, (1.5, 8.9) inside
    poses = path([[5.0, 5.0], [0.5, 5.0], [5.0, 5.0], [9.5, 5.0], [11.0, 5.0], [5.0, -1.0], [1.5, 8.9]])
    assert CostConfig().map_margin_m == 1.0  # the simulator's out-of-bounds margin
    assert terms(poses, off_map=4.0) == only("off_map", 4.0 * 4)
    assert terms(poses, off_map=4.0, map_margin_m=0.0) == only("off_map", 4.0 * 2)


def test_obstacle_counts_each_circle_a_step_is_inside():
    circles = ((3.0, 3.0, 1.0), (4.0, 3.0, 1.5))
    # (3, 3.5) in both, (2.2, 3) in the first only, (5.4, 3) in the second only, (8, 8) in none
    poses = path([[0.0, 0.0], [3.0, 3.5], [2.2, 3.0], [5.4, 3.0], [8.0, 8.0]])
    assert terms(poses, obstacle=10.0, obstacles=circles) == only("obstacle", 10.0 * 4)


def test_effort_and_smoothness_of_the_controls():
    poses = path([[5.0, 5.0]] * 4)
    controls = torch.tensor([[[0.5, 1.0], [-0.5, 2.0], [0.0, 2.5]]], dtype=torch.float64)
    assert terms(poses, controls, steer_effort=2.0, speed_effort=0.5) == \
        only("effort", 2.0 * (0.25 + 0.25 + 0.0) + 0.5 * (1 + 4 + 6.25))
    # changes between consecutive controls: steer -1, +0.5; speed +1, +0.5
    assert terms(poses, controls, steer_smoothness=3.0, speed_smoothness=2.0) == \
        only("smoothness", 3.0 * (1 + 0.25) + 2.0 * (1 + 0.25))
    # with the control applied last, [0.5, 3.0]: one more change, steer 0, speed -2
    previous = torch.tensor([0.5, 3.0], dtype=torch.float64)
    assert terms(poses, controls, previous=previous, steer_smoothness=3.0, speed_smoothness=2.0) == \
        only("smoothness", 3.0 * (1 + 0.25) + 2.0 * (4 + 1 + 0.25))


def test_trajectory_cost_is_the_sum_of_the_terms_per_sample():
    g = torch.Generator().manual_seed(0)
    poses = torch.rand(7, 6, 6, generator=g, dtype=torch.float64) * 12 - 1
    controls = torch.rand(7, 5, 2, generator=g, dtype=torch.float64)
    config = CostConfig(obstacles=((4.0, 4.0, 2.0),), steer_effort=0.3, speed_effort=0.2)
    goal = torch.tensor([6.0, 2.0], dtype=torch.float64)
    parts = cost_terms(poses, controls, goal, BOUNDS, config)
    total = trajectory_cost(poses, controls, goal, BOUNDS, config)
    assert total.shape == (7,)
    torch.testing.assert_close(total, sum(parts.values()))
    for k in range(7):  # samples are independent: each row equals its own single-sample cost
        alone = trajectory_cost(poses[k:k + 1], controls[k:k + 1], goal, BOUNDS, config)
        torch.testing.assert_close(alone, total[k:k + 1])


@pytest.mark.parametrize("bad", [dict(roll=-1.0), dict(goal_distance=math.inf), dict(obstacles=((1.0, 2.0),)),
                                 dict(obstacles=((1.0, 2.0, 0.0),)), dict(tilt_limit_rad=0.0),
                                 dict(map_margin_m=-0.5)])
def test_invalid_cost_configs_are_refused(bad):
    with pytest.raises(ConfigError):
        CostConfig(**bad)
