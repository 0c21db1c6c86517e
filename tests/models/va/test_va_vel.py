"""The velocity-aware methods (``ConditioningConfig.motion_input``: va-vel, mlp-vel, node-vel, maml-vel) against
hand-written loops and a family whose speed lags."""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from vertiadaptor import cli
from vertiadaptor.dataset import RAW_EMBED_DIM, TrajectoryBatch
from vertiadaptor.errors import InputError
from vertiadaptor.files import write_json
from vertiadaptor.frames import compose_body_delta, world_to_body_delta
from vertiadaptor.models import (METHODS, VA, Baseline, MAMLConfig, MLPConfig, NODEConfig, OnlineAdapter, PerProblem,
                                 TrainConfig, VAConfig, load_model)
from vertiadaptor.models.adaptation.holdout import holdout_loss
from vertiadaptor.models.adaptation.settings import FineTuneAdaptation, MLPAdaptation
from vertiadaptor.models.baselines.maml import MAMLObjective
from vertiadaptor.models.baselines.networks import RolloutObjective
from vertiadaptor.models.checkpoint import load_run, read_model_json, save_model
from vertiadaptor.models.losses import pose_error, weighted_loss
from vertiadaptor.models.normalization import estimate_stats
from vertiadaptor.models.registry import method_of
from vertiadaptor.models.va.model import VAObjective
from vertiadaptor.models.va.rls import RLSAdapter, RLSConfig

DT = 0.1


@dataclasses.dataclass(frozen=True)
class LagSampler:
    """Straight driving with a first-order speed lag: v_{t+1} = v_t + lag (speed_t - v_t), x += v_{t+1} dt.

    Per world a lag in [0.15, 0.35]; per window a random heading, start speed U(0, 3) and commands U(0, 3)
    redrawn every step, so the next step's motion depends on the previous one's, which no pose shows.
    Gives ``previous_pose`` (the pose one step before each window)."""

    num_worlds: int = 6

    def sample(self, num_worlds, num_trajectories, length, generator):
        F, N, L = num_worlds, num_trajectories, length
        lag = 0.15 + 0.2 * torch.rand(F, 1, generator=generator)
        yaw = math.pi * (2 * torch.rand(F, N, generator=generator) - 1)
        v = v0 = 3 * torch.rand(F, N, generator=generator)
        speed = 3 * torch.rand(F, N, L, generator=generator)
        heading = torch.stack([torch.cos(yaw), torch.sin(yaw)], -1)
        xy, poses = torch.zeros(F, N, 2), []
        for t in range(L + 1):
            poses.append(torch.cat([xy, torch.zeros(F, N, 3), yaw[..., None]], -1))
            if t < L:
                v = v + lag * (speed[..., t] - v)
                xy = xy + v[..., None] * DT * heading
        pose = torch.stack(poses, 2)
        previous = pose[:, :, 0].clone()
        previous[..., :2] -= v0[..., None] * DT * heading  # the step into the window, at the start speed
        control = torch.stack([torch.zeros(F, N, L), speed], -1)
        return TrajectoryBatch(pose, control, torch.zeros(F, N, L, RAW_EMBED_DIM), torch.arange(F), previous)


@pytest.fixture(scope="module")
def lag():
    sampler = LagSampler()
    return sampler, estimate_stats(sampler, torch.Generator().manual_seed(0), num_batches=2)


def _models(stats, k=12, seed=0):
    torch.manual_seed(seed)
    va = VA(VAConfig(k=k, hidden=32, embed_hidden=8, use_elevation=False, use_semantic=False), stats)
    torch.manual_seed(seed)
    vel = VA(VAConfig(k=k, hidden=32, embed_hidden=8, use_elevation=False, use_semantic=False, motion_input=True),
             stats)
    return va, vel


def test_registry_and_architecture(stats):
    """Every method has a -vel entry: its own config, model and objective with the one history setting."""
    for name in ("va", "mlp", "node", "maml"):
        plain, vel = METHODS[name], METHODS[f"{name}-vel"]
        assert (vel.config, vel.model, vel.objective) == (plain.config, plain.model, plain.objective)
        for preset in ("tiny", "paper"):
            a, b = plain.preset(preset), vel.preset(preset)
            assert not a.motion_input and b.motion_input and dataclasses.replace(b, motion_input=False) == a
            assert (method_of(a), method_of(b)) == (name, f"{name}-vel")
            assert (a.layer_sizes[0], b.layer_sizes[0]) == (24, 30) and a.layer_sizes[1:] == b.layer_sizes[1:]
    cfg = VAConfig(k=3, hidden=10, embed_hidden=4, motion_input=True)
    m, base = VA(cfg, stats), VA(VAConfig(k=3, hidden=10, embed_hidden=4), stats)
    assert m.num_parameters() == base.num_parameters() + 3 * 6 * 10  # the 6 motion inputs of each basis
    assert m.motion_input and not base.motion_input


def test_a_run_names_its_history_and_is_read_back_with_it(tmp_path, stats):
    """model.json says va-vel; one written before the field existed (no motion_input) is read as its method
    says; a file whose config contradicts its method is refused naming the file."""
    save_model(VA(VAConfig(k=2, hidden=8, embed_hidden=4, motion_input=True), stats), tmp_path)
    meta = read_model_json(tmp_path)
    assert meta["method"] == "va-vel" and meta["model"]["motion_input"] is True
    del meta["model"]["motion_input"]
    write_json(tmp_path / "model.json", meta)
    assert load_run(tmp_path).model.motion_input
    write_json(tmp_path / "model.json", {**meta, "method": "va", "model": {**meta["model"], "motion_input": True}})
    with pytest.raises(InputError, match="model.json.*va-vel|va-vel.*model.json"):
        load_run(tmp_path)


def test_the_motion_input_is_the_previous_body_frame_delta(stats):
    """Only the previous pose's displacement relative to the pose matters, in the frame of the previous pose."""
    m = VA(VAConfig(k=2, hidden=8, embed_hidden=4, motion_input=True), stats)
    g = torch.Generator().manual_seed(0)
    pose, prev = torch.randn(5, 6, generator=g), torch.randn(5, 6, generator=g)
    u, e = torch.rand(5, 2, generator=g), torch.randn(5, RAW_EMBED_DIM, generator=g)
    _, held, _ = m.conditioning.inputs(pose, u, e, prev)
    want = world_to_body_delta(prev, pose) / m.delta_scale
    torch.testing.assert_close(held[:, 18:], want)
    with torch.no_grad():
        shifted = pose.clone(), prev.clone()
        for p in shifted:
            p[:, :3] += torch.tensor([4.0, -2.0, 1.0])  # a common translation changes no motion input
        torch.testing.assert_close(m.basis_increments(*shifted[:1], u, e, shifted[1]),
                                   m.basis_increments(pose, u, e, prev))
        with pytest.raises(ValueError, match="previous"):
            m.basis_increments(pose, u, e)


def _trained_one_step_error(model, sampler, steps):
    """Adam 1e-3 on Algorithm 1 (``VAObjective``) for ``steps`` steps, then the held-out one-step squared
    forward error after adapting on a buffer of each of 3 worlds, and the variance of that motion."""
    cfg = dataclasses.replace(TrainConfig.preset("tiny"), num_worlds=4, num_trajectories=6, num_examples=3,
                              trajectory_length=10, horizon=4, rollouts_per_query=1)
    objective, opt, g = VAObjective(model, cfg), torch.optim.Adam(model.parameters(), 1e-3), torch.Generator()
    g.manual_seed(0)
    for _ in range(steps):
        loss = objective.loss(sampler.sample(4, 6, 10, g), g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    batch = sampler.sample(3, 6, 40, torch.Generator().manual_seed(2))
    queries = batch.select(slice(4, None)).transitions()
    with torch.no_grad():
        delta = model.adapt(batch.select(slice(0, 4)).transitions()).predict_delta(
            queries.pose, queries.control, queries.embedding, queries.previous_pose)
    truth = world_to_body_delta(queries.pose, queries.next_pose)[..., 0]
    return float((delta[..., 0] - truth).pow(2).mean()), float(truth.var())


@pytest.mark.parametrize("steps, ratio", [(25, 0.3), pytest.param(80, 0.1, marks=pytest.mark.slow)])
def test_va_vel_recovers_the_speed_lag_where_va_cannot(lag, steps, ratio):
    """Same architecture, seed, training and buffers: only va-vel's input shows the current speed.
    Measured: 25 steps va 1.08e-3 vs va-vel 8.2e-5 (forward-motion variance 1.15e-3); 80 steps 7.3e-4 vs 1.6e-5."""
    sampler, stats = lag
    va, vel = _models(stats, k=4)
    err_va, variance = _trained_one_step_error(va, sampler, steps)
    err_vel, _ = _trained_one_step_error(vel, sampler, steps)
    assert err_va > 0.5 * variance  # the pose-only model cannot see the speed
    assert err_vel < ratio * err_va, (err_va, err_vel)


def test_rollout_feeds_the_predicted_motion_back(lag):
    """Oracle: the rollout written out by hand, each step's previous pose the previous *predicted* pose."""
    sampler, stats = lag
    batch = sampler.sample(2, 4, 10, torch.Generator().manual_seed(3))
    _, vel = _models(stats, k=4)
    pred = vel.adapt(batch.select(slice(0, 2)).transitions())
    x0, u, e = batch.pose[:, 2:, 0], batch.control[:, 2:], batch.embedding[:, 2:]
    prev0 = batch.previous_pose[:, 2:]
    with torch.no_grad():
        traj = pred.rollout(x0, u, e, previous_pose=prev0)
        x, prev, want = x0, prev0, [x0]
        for t in range(u.shape[2]):
            delta = vel.predict_delta(x, u[:, :, t], e[:, :, t], pred.alpha, prev)
            prev, x = x, compose_body_delta(x, delta)
            want.append(x)
        torch.testing.assert_close(traj, torch.stack(want, 2))
        assert traj.shape == (2, 2, 11, 6)
        # open loop: the logged poses after the start do not enter
        other = batch.pose[:, 2:].clone()
        other[:, :, 1:, :2] += 5.0
        torch.testing.assert_close(pred.rollout(other[:, :, 0], u, e, previous_pose=prev0), traj)
        # without a previous pose the vehicle is taken to be at rest: the first step differs
        at_rest = pred.rollout(x0, u, e)
        torch.testing.assert_close(pred.predict(x0, u[:, :, 0], e[:, :, 0]), at_rest[:, :, 1])
        assert not torch.allclose(at_rest[:, :, 1], traj[:, :, 1])


def test_objective_is_algorithm_1_with_the_previous_poses(lag):
    """Oracle: ridge solve on the examples and hand-rolled query rollouts (T = L, so offsets are 0)."""
    sampler, stats = lag
    batch = sampler.sample(2, 4, 6, torch.Generator().manual_seed(4))
    _, vel = _models(stats, k=3)
    cfg = dataclasses.replace(TrainConfig.preset("tiny"), num_examples=2, horizon=6, trajectory_length=6,
                              rollouts_per_query=1)
    loss = VAObjective(vel, cfg).loss(batch, torch.Generator().manual_seed(0))
    with torch.no_grad():
        alpha = vel.coefficients(batch.select(slice(0, 2)).transitions())
        poses, u, e = batch.pose[:, 2:], batch.control[:, 2:], batch.embedding[:, 2:]
        x, prev, errs = poses[:, :, 0], batch.previous_pose[:, 2:], []
        for t in range(6):
            prev, x = x, compose_body_delta(x, vel.predict_delta(x, u[:, :, t], e[:, :, t], alpha, prev))
            errs.append(pose_error(x, poses[:, :, t + 1]))
        want = weighted_loss(torch.stack(errs, 2), vel.delta_scale)
    torch.testing.assert_close(loss.detach(), want)
    # a batch without previous poses spends each window's first step on it
    bare = TrajectoryBatch(batch.pose, batch.control, batch.embedding)
    spent = bare.with_history()
    assert spent.length == 5 and torch.equal(spent.previous_pose, batch.pose[:, :, 0])


def test_rls_adapts_va_vel(lag):
    """RLS on va-vel's coefficients (forgetting 1) equals VA* on the same transitions with the prior's ridge."""
    sampler, stats = lag
    batch = sampler.sample(1, 2, 30, torch.Generator().manual_seed(5))
    _, vel = _models(stats, k=4)
    ex = batch.transitions().problem(0)
    adapter = RLSAdapter(vel, RLSConfig(forgetting=1.0, prior_samples=len(ex)), examples=ex.slice(slice(0, 20)))
    for t in range(20, len(ex)):
        adapter.observe(ex.pose[t], ex.control[t], ex.embedding[t], ex.next_pose[t], ex.previous_pose[t])
    products = vel.inner_products(ex)
    # information of the start (20 samples' Gram + 20 lambda I) plus the 40 observed: all 60 with 20 lambda
    want = torch.linalg.solve(products.gram + 20 * vel.config.ridge * torch.eye(4, dtype=torch.float64),
                              products.cross)
    torch.testing.assert_close(adapter.rls.alpha, want, rtol=1e-6, atol=1e-8)


def test_cli_train_va_vel(tmp_path, capsys):
    out = tmp_path / "vel"
    assert cli.main(["train", "--method", "va-vel", "--data", "synthetic:8,4", "--out", str(out), "--preset", "tiny",
                     "--steps", "2", "--no-progress", "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["method"] == "va-vel" and math.isfinite(result["val"]["loss"])
    model = load_model(out)
    assert isinstance(model, VA) and model.prior().motion_input


# ---------------------------------------------------------------------- node-vel
NODE_SMALL = dict(hidden=24, embed_hidden=8, use_elevation=False, use_semantic=False,
                  adaptation=FineTuneAdaptation(steps=10, window=5))


def _node_models(stats, seed=0):
    torch.manual_seed(seed)
    node = Baseline(NODEConfig(**NODE_SMALL), stats)
    torch.manual_seed(seed)
    return node, Baseline(NODEConfig(**NODE_SMALL, motion_input=True), stats)


def test_node_vel_registry_and_architecture(stats):
    assert METHODS["node-vel"].config is NODEConfig and METHODS["node-vel"].objective is RolloutObjective
    node, vel = _node_models(stats)
    assert vel.num_parameters() == node.num_parameters() + 6 * 24 and vel.config.layer_sizes[0] == 30
    assert METHODS["node-vel"].preset("tiny").adaptation == NODEConfig.preset("tiny").adaptation


def test_node_vel_objective_and_rollout_feed_the_predicted_motion_back(lag):
    """Oracle: the rollout loss written out by hand (T = L, so offsets are 0), from each window's previous pose."""
    sampler, stats = lag
    batch = sampler.sample(2, 3, 5, torch.Generator().manual_seed(4))
    _, vel = _node_models(stats)
    cfg = dataclasses.replace(TrainConfig.preset("tiny"), horizon=5, trajectory_length=5, rollouts_per_query=1)
    loss = RolloutObjective(vel, cfg).loss(batch, torch.Generator().manual_seed(0))
    with torch.no_grad():
        x, prev, errs, poses = batch.pose[:, :, 0], batch.previous_pose, [], [batch.pose[:, :, 0]]
        for t in range(5):
            step = vel.predict_delta(x, batch.control[:, :, t], batch.embedding[:, :, t], previous_pose=prev)
            prev, x = x, compose_body_delta(x, step)
            errs.append(pose_error(x, batch.pose[:, :, t + 1]))
            poses.append(x)
        torch.testing.assert_close(loss.detach(), weighted_loss(torch.stack(errs, 2), vel.delta_scale))
        traj = vel.prior().rollout(batch.pose[:, :, 0], batch.control, batch.embedding, batch.previous_pose)
        torch.testing.assert_close(traj, torch.stack(poses, 2))


def test_node_vel_adaptation_reads_the_previous_poses(lag):
    """Fine-tuning per problem keeps each problem's previous poses; the held-out check rolls out from them."""
    sampler, stats = lag
    batch = sampler.sample(2, 2, 20, torch.Generator().manual_seed(6))
    _, vel = _node_models(stats)
    examples = batch.transitions()
    adapted = vel.adapt(examples)
    assert isinstance(adapted, PerProblem) and all(p.motion_input for p in adapted.predictors)
    one = examples.problem(1)
    held = one.slice(slice(30, 38))
    with torch.no_grad():
        x, prev, errs = held.pose[0], held.previous_pose[0], []
        for t in range(8):
            prev, x = x, compose_body_delta(x, vel.predict_delta(x, held.control[t], held.embedding[t],
                                                                 previous_pose=prev))
            errs.append(pose_error(x, held.next_pose[t]))
        first_window = weighted_loss(torch.stack(errs)[None], vel.delta_scale)
    torch.testing.assert_close(torch.tensor(holdout_loss(vel, held.slice(slice(0, 8)), 8)), first_window.float(),
                               rtol=1e-5, atol=1e-8)  # 8 contiguous steps: one window of 8


def test_online_adapters_keep_the_pose_before_each_transition(lag):
    """OnlineAdapter's examples carry the logged previous poses of a contiguous drive (the first one, with no
    observation before it, at rest) and restart at a jump; RLSAdapter reads the same."""
    sampler, stats = lag
    ex = sampler.sample(1, 1, 12, torch.Generator().manual_seed(8)).transitions().problem(0)
    _, vel = _models(stats, k=3)
    online = OnlineAdapter(vel, window=12, period=100, min_samples=12)
    rls = RLSAdapter(vel, RLSConfig(forgetting=1.0))
    order = list(range(6)) + list(range(8, 12))  # a gap after step 5: step 8 did not follow step 5
    for t in order:
        online.observe(ex.pose[t], ex.control[t], ex.embedding[t], ex.next_pose[t])
        rls.observe(ex.pose[t], ex.control[t], ex.embedding[t], ex.next_pose[t])
    want = ex.previous_pose[order].clone()
    want[0], want[6] = ex.pose[0], ex.pose[8]  # nothing observed before them: at rest
    torch.testing.assert_close(online.examples().previous_pose, want)
    given = RLSAdapter(vel, RLSConfig(forgetting=1.0))
    for i, t in enumerate(order):
        given.observe(ex.pose[t], ex.control[t], ex.embedding[t], ex.next_pose[t], want[i])
    torch.testing.assert_close(rls.rls.alpha, given.rls.alpha)


# ---------------------------------------------------------------------- mlp-vel, maml-vel
MLP_SMALL = dict(hidden=24, embed_hidden=8, use_elevation=False, use_semantic=False)
MLP_ADAPTATION = dict(steps=10, window=5)


def _train_rollout(model, objective, sampler, steps):
    """Adam 1e-3 on ``objective`` for ``steps`` steps, then the unadapted held-out one-step squared forward error
    and the variance of that motion."""
    cfg = dataclasses.replace(TrainConfig.preset("tiny"), num_worlds=4, num_trajectories=6, num_examples=3,
                              trajectory_length=10, horizon=4, rollouts_per_query=1)
    obj, opt, g = objective(model, cfg), torch.optim.Adam(model.parameters(), 1e-3), torch.Generator().manual_seed(0)
    for _ in range(steps):
        loss = obj.loss(sampler.sample(4, 6, 10, g), g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    q = sampler.sample(3, 6, 40, torch.Generator().manual_seed(2)).transitions()
    with torch.no_grad():
        delta = model.prior().predict_delta(q.pose, q.control, q.embedding, q.previous_pose)
    truth = world_to_body_delta(q.pose, q.next_pose)[..., 0]
    return float((delta[..., 0] - truth).pow(2).mean()), float(truth.var())


def test_mlp_vel_recovers_the_speed_lag_where_mlp_cannot(lag):
    """The baselines get the history VA-vel gets: same architecture, seed and training, only the input differs.
    Measured (150 steps): mlp 9.2e-4 vs mlp-vel 1.5e-5 (forward-motion variance 1.09e-3). maml-vel's objective
    is checked against a hand-written loop below."""
    sampler, stats = lag
    errors = []
    for motion in (False, True):
        torch.manual_seed(0)
        model = Baseline(MLPConfig(**MLP_SMALL, motion_input=motion, adaptation=MLPAdaptation(**MLP_ADAPTATION)),
                         stats)
        errors.append(_train_rollout(model, RolloutObjective, sampler, 150))
    (err, variance), (err_vel, _) = errors
    assert err > 0.5 * variance and err_vel < 0.1 * err, (err, err_vel)


def test_maml_vel_objective_is_first_order_maml_with_the_previous_poses(lag):
    """Oracle: the inner SGD on the examples' one-step loss (with their previous poses) and the query rollouts
    written out by hand from each window's previous pose (T = L, so offsets are 0)."""
    sampler, stats = lag
    batch = sampler.sample(2, 4, 6, torch.Generator().manual_seed(4))
    torch.manual_seed(0)
    model = Baseline(MAMLConfig(**MLP_SMALL, motion_input=True, inner_steps=2,
                                adaptation=FineTuneAdaptation(**MLP_ADAPTATION)), stats)
    cfg = dataclasses.replace(TrainConfig.preset("tiny"), num_examples=2, horizon=6, trajectory_length=6,
                              rollouts_per_query=1)
    loss = MAMLObjective(model, cfg).loss(batch, torch.Generator().manual_seed(0))
    want = 0.0
    for f in range(2):
        ex = batch.select(slice(0, 2)).transitions().problem(f)
        fast = {n: p.detach().clone().requires_grad_(True) for n, p in model.named_parameters()}
        for _ in range(2):
            y = model.conditioning.normalized_targets(ex.pose, ex.next_pose)
            pred = torch.func.functional_call(model, fast, (ex.pose, ex.control, ex.embedding, ex.previous_pose))
            grads = torch.autograd.grad((pred - y).pow(2).sum(-1).mean(), list(fast.values()))
            fast = {n: (p - model.config.adaptation.lr * g).detach().requires_grad_(True)
                    for (n, p), g in zip(fast.items(), grads)}
        with torch.no_grad():
            poses, u, e = batch.pose[f, 2:], batch.control[f, 2:], batch.embedding[f, 2:]
            x, prev, errs = poses[:, 0], batch.previous_pose[f, 2:], []
            for t in range(6):
                step = model.predict_delta(x, u[:, t], e[:, t], fast, prev)
                prev, x = x, compose_body_delta(x, step)
                errs.append(pose_error(x, poses[:, t + 1]))
            want += float(weighted_loss(torch.stack(errs, 1), model.delta_scale)) / 2
    assert float(loss.detach()) == pytest.approx(want, rel=1e-5)


def test_mlp_vel_closed_form_last_layer_reads_the_previous_poses(lag):
    """The tuned MLP's ridge last layer is fitted on the velocity-aware features: oracle, the ridge normal
    equations towards the trained layer written out in float64 numpy at the lambda cross-validation chose."""
    sampler, stats = lag
    ex = sampler.sample(1, 4, 40, torch.Generator().manual_seed(9)).transitions().problem(0)
    torch.manual_seed(0)
    model = Baseline(MLPConfig(**MLP_SMALL, motion_input=True,
                               adaptation=MLPAdaptation(**MLP_ADAPTATION, solver="ridge")), stats)
    adapted = model.adapt(ex)
    lam = adapted.fit.ridge_lambda
    assert math.isfinite(lam)
    with torch.no_grad():
        feats = model.features(ex.pose, ex.control, ex.embedding, ex.previous_pose)
        with pytest.raises(ValueError, match="previous"):
            model.features(ex.pose, ex.control, ex.embedding)
        y = model.conditioning.normalized_targets(ex.pose, ex.next_pose).double().numpy()
    f = np.concatenate([feats.double().numpy(), np.ones((len(ex), 1))], 1)
    w, b = model.last_layer()
    w0 = np.concatenate([w[0].detach().double().numpy(), b[0].detach().double().numpy()], 0)
    want = np.linalg.solve(f.T @ f / len(ex) + lam * np.eye(f.shape[1]), f.T @ y / len(ex) + lam * w0)
    aw, ab = adapted.model.last_layer()
    got = np.concatenate([aw[0].detach().double().numpy(), ab[0].detach().double().numpy()], 0)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
