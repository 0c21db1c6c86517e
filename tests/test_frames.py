"""Pose conventions (frames.py): wrapped angle deltas and the exact world <-> body round trip."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from vertiadaptor.frames import compose_body_delta, world_to_body_delta, wrap_angle
from vertiadaptor.models.losses import pose_error


def _angle_diff_oracle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """b - a as the angle of the complex ratio (an independent wrap)."""
    return np.angle(np.exp(1j * b) / np.exp(1j * a))


def _poses_crossing_pi(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Consecutive poses whose roll and yaw lie near +-pi (crossing it about half the time)
    and whose pitch spans [-pi/2, pi/2]."""
    rng = np.random.default_rng(seed)
    p = np.empty((n, 6))
    p[:, :3] = rng.uniform(-50, 50, (n, 3))
    p[:, 3] = wrap_angle(math.pi + rng.uniform(-0.2, 0.2, n))
    p[:, 4] = rng.uniform(-math.pi / 2, math.pi / 2, n)
    p[:, 5] = wrap_angle(math.pi + rng.uniform(-0.2, 0.2, n))
    q = p.copy()
    q[:, :3] += rng.uniform(-0.4, 0.4, (n, 3))
    q[:, 3] = wrap_angle(p[:, 3] + rng.uniform(-0.3, 0.3, n))
    q[:, 4] = np.clip(p[:, 4] + rng.uniform(-0.3, 0.3, n), -math.pi / 2, math.pi / 2)
    q[:, 5] = wrap_angle(p[:, 5] + rng.uniform(-0.3, 0.3, n))
    return p, q


def test_roll_crossing_pi_is_a_small_delta():
    p = np.array([0.0, 0, 0, 3.1, 0.2, 0.5])
    q = np.array([0.0, 0, 0, -3.1, 0.2, 0.5])
    d = world_to_body_delta(p, q)
    assert d[3] == pytest.approx(2 * math.pi - 6.2, abs=1e-12)  # +0.0832, not -6.2
    assert compose_body_delta(p, d)[3] == pytest.approx(-3.1, abs=1e-12)


def test_angle_deltas_are_wrapped_like_the_oracle():
    p, q = _poses_crossing_pi(4000, seed=0)
    d = world_to_body_delta(p, q)
    assert (np.abs(d[:, 3:]) <= math.pi).all()
    for j in (3, 4, 5):
        np.testing.assert_allclose(d[:, j], _angle_diff_oracle(p[:, j], q[:, j]), atol=1e-12, rtol=0)
    crossed = np.sign(p[:, 3]) != np.sign(q[:, 3])
    assert 0.2 < crossed.mean() < 0.8  # the test data does cross +-pi
    # the translation: world displacement rotated by -yaw_t (independent 2x2 rotation)
    c, s = np.cos(p[:, 5]), np.sin(p[:, 5])
    w = q[:, :2] - p[:, :2]
    np.testing.assert_allclose(d[:, 0], c * w[:, 0] + s * w[:, 1], atol=1e-12)
    np.testing.assert_allclose(d[:, 1], -s * w[:, 0] + c * w[:, 1], atol=1e-12)
    np.testing.assert_allclose(d[:, 2], q[:, 2] - p[:, 2], atol=1e-12)


@pytest.mark.parametrize("lib", ["numpy", "torch"])
def test_world_body_world_round_trip_is_exact_near_pi(lib):
    p, q = _poses_crossing_pi(4000, seed=1)
    if lib == "torch":
        p, q = torch.from_numpy(p), torch.from_numpy(q)
    back = compose_body_delta(p, world_to_body_delta(p, q))
    back = back.numpy() if lib == "torch" else back
    q = q.numpy() if lib == "torch" else q
    # no wrapping in the comparison: the composed angles are the logged ones, in (-pi, pi]
    np.testing.assert_allclose(back, q, atol=1e-12, rtol=0)
    assert (back[:, 3:] > -math.pi).all() and (back[:, 3:] <= math.pi).all()


def test_body_world_body_round_trip_and_composed_angles_wrapped():
    p, _ = _poses_crossing_pi(4000, seed=2)
    rng = np.random.default_rng(3)
    d = np.concatenate([rng.uniform(-0.5, 0.5, (4000, 3)), rng.uniform(-0.3, 0.3, (4000, 3))], 1)
    nxt = compose_body_delta(p, d)
    assert (nxt[:, 3:] > -math.pi).all() and (nxt[:, 3:] <= math.pi).all()
    np.testing.assert_allclose(world_to_body_delta(p, nxt), d, atol=1e-12, rtol=0)


def test_integrating_a_roll_through_pi_stays_on_the_logged_trajectory():
    roll = wrap_angle(np.linspace(2.9, 3.5, 61))  # a roll over +pi, logged wrapped
    pose = np.zeros((61, 6))
    pose[:, 3] = roll
    deltas = world_to_body_delta(pose[:-1], pose[1:])
    np.testing.assert_allclose(deltas[:, 3], 0.01, atol=1e-12)  # one constant step, no 2 pi outlier
    x = pose[0]
    for dd in deltas:
        x = compose_body_delta(x, dd)
    assert x[3] == pytest.approx(roll[-1], abs=1e-12)


def test_pose_error_wraps_roll_pitch_and_yaw():
    p, q = _poses_crossing_pi(2000, seed=4)
    e = pose_error(torch.from_numpy(q), torch.from_numpy(p)).numpy()
    np.testing.assert_allclose(e[:, :3], q[:, :3] - p[:, :3], atol=1e-12)
    for j in (3, 4, 5):
        np.testing.assert_allclose(e[:, j], _angle_diff_oracle(p[:, j], q[:, j]), atol=1e-12, rtol=0)
    # a predicted pitch that ran past pi/2 (no valid ZYX pitch, but a rollout can produce it)
    e = pose_error(torch.tensor([0.0, 0, 0, 3.1, 2.0, 3.0], dtype=torch.float64),
                   torch.tensor([0.0, 0, 0, -3.1, -1.5, -3.0], dtype=torch.float64))
    torch.testing.assert_close(e[3:], torch.tensor([6.2, 3.5, 6.0], dtype=torch.float64) - 2 * math.pi)
