"""The calibrated kinematic bicycle (models/baselines/bicycle.py) against independent oracles."""

import math

import pytest
import torch

from vertiadaptor.dataset import Transitions
from vertiadaptor.dataset.contract import NonFiniteDataError
from vertiadaptor.models import KinematicBicycle, RolloutProtocol, protocol_metrics
from vertiadaptor.models.losses import query_windows

DT, WHEELBASE, MAX_STEER = 0.1, 0.32, math.radians(30.0)


def generate(a, b, tau, x0, controls):
    """Oracle: the bicycle written out in the world frame (closed-form arc per step), float64.
    x0 (B, 6), controls (B, T, 2) -> poses (B, T+1, 6); the speed lag starts at the steady state."""
    k = 1.0 if tau == 0 else 1 - math.exp(-DT / tau)
    x, y, yaw = x0[:, 0].clone(), x0[:, 1].clone(), x0[:, 5].clone()
    v = a * controls[:, 0, 1]
    poses = [x0]
    for t in range(controls.shape[1]):
        steer, cmd = controls[:, t, 0], controls[:, t, 1]
        v = v + (a * cmd - v) * k
        w = v * torch.tan(b * steer * MAX_STEER) / WHEELBASE
        x = x + v / w * (torch.sin(yaw + w * DT) - torch.sin(yaw))
        y = y - v / w * (torch.cos(yaw + w * DT) - torch.cos(yaw))
        yaw = yaw + w * DT
        poses.append(torch.stack([x, y, x0[:, 2], x0[:, 3], x0[:, 4], torch.atan2(torch.sin(yaw), torch.cos(yaw))], -1))
    return torch.stack(poses, 1)


def random_drive(B, T, seed):
    g = torch.Generator().manual_seed(seed)
    x0 = torch.rand(B, 6, generator=g, dtype=torch.float64) * 2 - 1
    sign = torch.where(torch.rand(B, T, generator=g) < 0.5, -1.0, 1.0).double()
    steer = sign * (0.1 + 0.9 * torch.rand(B, T, generator=g, dtype=torch.float64))  # never 0: the oracle divides by w
    speed = 0.3 + 2.7 * torch.rand(B, T, generator=g, dtype=torch.float64)
    return x0, torch.stack([steer, speed], -1)


def as_transitions(poses, controls):
    """Windows (B, T+1, 6), (B, T, 2) -> one buffer of B*T transitions (gaps between windows)."""
    B, T = controls.shape[:2]
    return Transitions(poses[:, :-1].reshape(B * T, 6), controls.reshape(B * T, 2),
                       torch.zeros(B * T, 128, dtype=poses.dtype), poses[:, 1:].reshape(B * T, 6))


def test_fit_recovers_a_known_bicycle_with_lag_and_predicts_it():
    a, b, tau = 0.8, 0.7, 0.3
    x0, controls = random_drive(4, 40, seed=0)
    poses = generate(a, b, tau, x0, controls)
    pred = KinematicBicycle().adapt(as_transitions(poses, controls))
    assert pred.adapt_steps == 0
    assert float(pred.speed_gain) == pytest.approx(a, abs=1e-6)
    assert float(pred.steer_gain) == pytest.approx(b, abs=1e-6)
    assert float(pred.tau_s) == pytest.approx(tau, abs=1e-6)
    out = pred.rollout(x0, controls, torch.zeros(4, 40, 128, dtype=torch.float64))
    assert torch.allclose(out, poses, atol=1e-8, rtol=0)


def test_without_lag_one_step_predictions_match_the_oracle():
    x0, controls = random_drive(3, 30, seed=1)
    poses = generate(1.1, 0.6, 0.0, x0, controls)
    pred = KinematicBicycle().adapt(as_transitions(poses, controls))
    assert float(pred.speed_gain) == pytest.approx(1.1, abs=1e-6)
    assert float(pred.steer_gain) == pytest.approx(0.6, abs=1e-6)
    assert float(pred.tau_s) < 0.01  # k = 1 - exp(-dt / tau) within 1e-4 of 1
    nxt = pred.predict(poses[:, :-1], controls, torch.zeros(3, 30, 128, dtype=torch.float64))
    assert torch.allclose(nxt, poses[:, 1:], atol=1e-6, rtol=0)


def test_synthetic_family_gains_are_recovered_and_beat_the_prior(splits, family):
    batch = splits[1].sample(8, 6, 48, torch.Generator().manual_seed(7))
    true = family.world_params(batch.world_ids)
    model = KinematicBicycle()
    pred = model.adapt(batch.select(slice(0, 4)).transitions())
    assert pred.speed_gain.shape == (8,)
    # the family's speed also depends on the slope (drag) and its lateral motion on drift and slide
    assert (pred.speed_gain - true["speed_gain"]).abs().max() < 0.05
    assert (pred.steer_gain - true["steer_gain"]).abs().max() < 0.03
    assert (pred.tau_s < 0.1).all()  # the family has no lag
    poses, controls, emb = query_windows(batch.select(slice(4, None)), 8, 1, None)

    def planar_error(p):
        return (p.rollout(poses[:, :, 0], controls, emb)[:, :, -1, :2] - poses[:, :, -1, :2]).norm(dim=-1).mean()

    assert planar_error(pred) < 0.4 * planar_error(model.prior())


def test_evaluate_runs_through_the_shared_interface(splits):
    model = KinematicBicycle()
    res = protocol_metrics(model, splits[1], RolloutProtocol(batches=1))
    assert model.training and res["adapt_steps"] == 0
    assert res["pos_err_m"][-1] < res["pos_err_m_prior"][-1] and res["mse"] < 0.5 * res["mse_prior"]


def test_problem_dims_equal_per_problem_rollouts(batch):
    model = KinematicBicycle()
    ex = batch.transitions()  # (3, 60, ·)
    pred = model.adapt(ex)
    poses, controls, emb = query_windows(batch, 5, 2, torch.Generator().manual_seed(0))  # (3, 12, ...)
    out = pred.rollout(poses[:, :, 0], controls, emb)
    assert out.shape == (3, 12, 6, 6) and out.dtype == torch.float32
    for i in range(3):
        one = model.adapt(Transitions(ex.pose[i], ex.control[i], ex.embedding[i], ex.next_pose[i]))
        assert torch.allclose(out[i], one.rollout(poses[i, :, 0], controls[i], emb[i]), atol=1e-6)
        assert torch.allclose(pred.predict(poses[:, :, 0], controls[:, :, 0], emb[:, :, 0])[i],
                              one.predict(poses[i, :, 0], controls[i, :, 0], emb[i, :, 0]), atol=1e-6)
    prior = model.prior()
    assert torch.equal(prior.rollout(poses[:, :, 0], controls, emb)[1],
                       prior.rollout(poses[1, :, 0], controls[1], emb[1]))
    with pytest.raises(ValueError, match="problems"):
        pred.rollout(poses[:2, :, 0], controls[:2], emb[:2])


def test_degenerate_buffers_fall_back_to_nominal_gains():
    model = KinematicBicycle()
    still = torch.randn(2, 20, 6)
    pred = model.adapt(Transitions(still, torch.zeros(2, 20, 2), torch.zeros(2, 20, 128), still))
    for g in (pred.speed_gain, pred.steer_gain):
        assert torch.equal(g, torch.ones(2, dtype=torch.float64))
    assert torch.equal(pred.tau_s, torch.zeros(2, dtype=torch.float64))
    x0, controls = random_drive(2, 20, seed=2)
    controls[..., 0] = 0.0  # straight driving: no information on the steering gain
    path = torch.cat([torch.zeros(2, 1), (0.9 * controls[..., 1] * DT).cumsum(1)], 1)  # (2, 21) m at speed gain 0.9
    poses = x0[:, None] + torch.zeros(2, 21, 6, dtype=torch.float64)
    poses[..., 0] += path * torch.cos(x0[:, None, 5])
    poses[..., 1] += path * torch.sin(x0[:, None, 5])
    straight = model.adapt(as_transitions(poses, controls))
    assert float(straight.steer_gain) == 1.0 and float(straight.speed_gain) == pytest.approx(0.9, abs=1e-6)
    prior = model.prior()
    assert (float(prior.speed_gain), float(prior.steer_gain), float(prior.tau_s)) == (1.0, 1.0, 0.0)
    assert torch.equal(model.delta_scale, torch.ones(6))
    assert torch.equal(KinematicBicycle(delta_scale=torch.full((6,), 2.0)).delta_scale, torch.full((6,), 2.0))
    bad = torch.full((3, 6), float("nan"))
    with pytest.raises(NonFiniteDataError, match="pose"):
        model.adapt(Transitions(bad, torch.zeros(3, 2), torch.zeros(3, 128), bad))
