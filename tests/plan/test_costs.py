"""The MPPI cost terms (plan/costs.py) on hand-made trajectories, against closed-form values."""

import dataclasses
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from vertiadaptor.errors import ConfigError
from vertiadaptor.plan import TERMS, CostConfig, cost_terms, trajectory_cost

BOUNDS = (0.0, 10.0, 0.0, 10.0)
WEIGHTS = ("goal_distance", "terminal_distance", "roll", "pitch", "rollover", "tilt_margin", "stall", "slip", "off_map",
           "obstacle", "steer_effort", "speed_effort", "steer_smoothness", "speed_smoothness")
ZERO = CostConfig(**{name: 0.0 for name in WEIGHTS})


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


def batch(xy, roll=None, pitch=None, yaw=None):
    """Poses (K, H+1, 6) through the xy points (K, H+1, 2), with roll, pitch and yaw (K, H+1) per pose."""
    poses = torch.zeros(*torch.as_tensor(xy).shape[:2], 6, dtype=torch.float64)
    poses[..., :2] = torch.as_tensor(xy, dtype=torch.float64)
    for i, angle in ((3, roll), (4, pitch), (5, yaw)):
        if angle is not None:
            poses[..., i] = torch.as_tensor(angle, dtype=torch.float64)
    return poses


def batch_terms(poses, goal=(5.0, 5.0), **weights):
    """Every term (K,) of the K = 2, H = 3 ``poses`` under ``weights`` (the others zero)."""
    controls = torch.zeros(poses.shape[0], poses.shape[1] - 1, 2, dtype=torch.float64)
    config = CostConfig(**{**ZERO.__dict__, **weights})
    return cost_terms(poses, controls, torch.tensor(goal, dtype=torch.float64), BOUNDS, config)


def assert_only(out, name, values):
    for k in TERMS:
        expected = values if k == name else [0.0] * len(values)
        assert out[k].tolist() == pytest.approx(expected, abs=1e-12), k


def test_tilt_margin_squares_the_tilt_past_the_margin_angle():
    # sample 0 rolls only (tilt = |roll|): 0.5, 0.8, -1.0 past a 0.6 rad margin: 0, 0.2, 0.4
    # sample 1 rolls 0.3 and pitches 0.9 at step 1 (tilt acos(cos 0.3 cos 0.9)), pitch -0.7 at step 2, flat at 3
    roll = [[0.0, 0.5, 0.8, -1.0], [1.2, 0.3, 0.0, 0.0]]  # pose 0 is the current one: not counted
    pitch = [[0.0, 0.0, 0.0, 0.0], [0.0, 0.9, -0.7, 0.0]]
    poses = batch([[[5.0, 5.0]] * 4] * 2, roll, pitch)
    tilt_1 = math.acos(math.cos(0.3) * math.cos(0.9))
    expected = [0.2 ** 2 + 0.4 ** 2, (tilt_1 - 0.6) ** 2 + 0.1 ** 2]
    assert_only(batch_terms(poses, tilt_margin=5.0, tilt_margin_rad=0.6), "tilt_margin", [5.0 * e for e in expected])
    assert CostConfig().tilt_margin_rad == pytest.approx(math.radians(40.0))
    assert CostConfig().tilt_limit_rad == pytest.approx(math.radians(70.0))  # the hard limit stays at the flip


def test_stall_charges_each_step_whose_progress_to_the_goal_falls_short():
    # goal (5, 5); sample 0 from (5, 1): 0.5 m closer, standing, 0.02 m closer; sample 1 from (5, 1): 0.1 m
    # away, standing, 0.1 m back; floor 0.05 m a step
    xy = [[[5.0, 1.0], [5.0, 1.5], [5.0, 1.5], [5.0, 1.52]], [[5.0, 1.0], [5.0, 0.9], [5.0, 0.9], [5.0, 1.0]]]
    out = batch_terms(batch(xy), stall=4.0, min_progress_m_per_step=0.05)
    assert_only(out, "stall", [4.0 * (0 + 0.05 + 0.03), 4.0 * (0.15 + 0.05 + 0)])
    # sideways across the goal direction: the distance from (5, 1) to (5, 5) grows from 4 to 5 in step 1
    across = batch([[[5.0, 1.0], [8.0, 1.0], [8.0, 1.0], [8.0, 1.0]]] * 2)
    assert_only(batch_terms(across, stall=1.0, min_progress_m_per_step=0.0), "stall", [1.0, 1.0])


def test_slip_is_the_sideways_motion_across_the_no_slip_chord():
    # sample 0 facing +y (yaw pi/2) slides 0.1 m a step towards -x: body-frame left, 0.1 m a step
    # sample 1: a no-slip arc (radius 2 m, 0.1 rad a step, heading tangent) then one step sliding 0.05 m right
    # while moving 0.2 m forward, heading unchanged
    yaw0 = [math.pi / 2] * 4
    r = 2.0
    arc = [(r * math.sin(0.1 * t), r * (1 - math.cos(0.1 * t))) for t in range(3)]
    heading = 0.2
    last = (arc[2][0] + 0.2 * math.cos(heading) + 0.05 * math.sin(heading),
            arc[2][1] + 0.2 * math.sin(heading) - 0.05 * math.cos(heading))
    xy = [[[5.0, 5.0], [4.9, 5.0], [4.8, 5.0], [4.7, 5.0]], [*arc, last]]
    poses = batch(xy, yaw=[yaw0, [0.0, 0.1, 0.2, 0.2]])
    assert_only(batch_terms(poses, slip=3.0), "slip", [3.0 * 0.3, 3.0 * 0.05])


def test_a_zero_weight_removes_its_term_from_the_total():
    g = torch.Generator().manual_seed(1)
    poses = torch.rand(2, 4, 6, generator=g, dtype=torch.float64) * 8 + 1
    poses[..., 3:5] = poses[..., 3:5] / 4 - 0.5  # tilts up to ~57 degrees: past the 40-degree margin
    controls = torch.rand(2, 3, 2, generator=g, dtype=torch.float64)
    goal = torch.tensor([6.0, 2.0], dtype=torch.float64)
    full = CostConfig()
    parts = cost_terms(poses, controls, goal, BOUNDS, full)
    for name in ("tilt_margin", "stall", "slip"):
        assert (parts[name] > 0).all(), name  # the defaults weigh every new term
        without = trajectory_cost(poses, controls, goal, BOUNDS, dataclasses.replace(full, **{name: 0.0}))
        torch.testing.assert_close(without, trajectory_cost(poses, controls, goal, BOUNDS, full) - parts[name])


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
                                 dict(map_margin_m=-0.5), dict(tilt_margin=-1.0), dict(tilt_margin_rad=-0.1),
                                 dict(stall=math.nan), dict(min_progress_m_per_step=-0.01), dict(slip=-2.0)])
def test_invalid_cost_configs_are_refused(bad):
    with pytest.raises(ConfigError):
        CostConfig(**bad)
