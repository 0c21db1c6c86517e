"""Baselines (MLP, neural ODE, first-order MAML) under VA's interface."""

import copy
import json

import pytest
import torch

from vertiadaptor import cli
from vertiadaptor.dataset import Transitions
from vertiadaptor.models import METHODS as REGISTRY
from vertiadaptor.models import RolloutProtocol, TrainConfig, evaluate, load_model, save_model
from vertiadaptor.models.baselines import Baseline, MAMLConfig, MLPConfig, NODEConfig
from vertiadaptor.models.losses import query_windows, rollout_errors, weighted_loss

METHODS = ("mlp", "node", "maml")


def _model(stats, method, **kw):
    torch.manual_seed(2)
    extra = {"inner_steps": 2} if method == "maml" else {}
    return Baseline(REGISTRY[method].config(hidden=16, embed_hidden=8, **extra, **kw), stats)


def _cfg():
    return TrainConfig(steps=5, num_worlds=3, num_trajectories=6, num_examples=3, trajectory_length=10, horizon=4,
                       validation_batches=1)


def _protocol(batches=1):
    return RolloutProtocol.of_training(_cfg(), batches, 5)


def _world(batch, f=0):
    t = batch.transitions()
    return Transitions(t.pose[f], t.control[f], t.embedding[f], t.next_pose[f])


@pytest.mark.parametrize("method", METHODS)
def test_training_reduces_the_loss_on_a_fixed_batch(stats, batch, method):
    model = _model(stats, method)
    objective = REGISTRY[method].objective(model, _cfg())
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(20):
        opt.zero_grad()
        loss = objective.loss(batch, torch.Generator().manual_seed(0))
        loss.backward()
        assert all(p.grad is not None for p in model.parameters())
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.8 * losses[0], losses


@pytest.mark.parametrize("method", METHODS)
def test_adaptation_reduces_the_example_loss_and_stops_early(stats, batch, method):
    model = _model(stats, method, adapt_steps=5000, adapt_window=20, adapt_tol=1e-2)
    ex = _world(batch, 1)
    before = {n: p.detach().clone() for n, p in model.state_dict().items()}
    pred = model.adapt(ex)
    assert 0 < pred.adapt_steps < 5000
    with torch.no_grad():
        assert float(pred.model.example_loss(ex)) < 0.9 * float(model.example_loss(ex))
    assert pred.loss_last < pred.loss_first
    for n, p in model.state_dict().items():  # the model itself is untouched
        assert torch.equal(p, before[n]), n
    assert model.adapt(ex, max_steps=7).adapt_steps == 7
    per_world = model.adapt(batch.transitions(), max_steps=7)  # (F, M, ·): one fine-tuned copy per world
    assert len(per_world.predictors) == batch.pose.shape[0] and per_world.adapt_steps == 7 * batch.pose.shape[0]
    x0, u, e = batch.pose[:, :, 0], batch.control, batch.embedding
    with torch.no_grad():
        torch.testing.assert_close(per_world.rollout(x0, u, e)[1],
                                   model.adapt(_world(batch, 1), max_steps=7).rollout(x0[1], u[1], e[1]))


def test_first_order_maml_gradient_is_the_query_gradient_at_the_fast_weights(stats, batch):
    """Oracle: the inner SGD written out by hand on a copy, then the query loss's gradient at the copy."""
    model = _model(stats, "maml")
    cfg = _cfg()
    world = type(batch)(batch.pose[:1], batch.control[:1], batch.embedding[:1])
    model.zero_grad()
    REGISTRY["maml"].objective(model, cfg).loss(world, torch.Generator().manual_seed(3)).backward()
    got = {n: p.grad.clone() for n, p in model.named_parameters()}
    fast = copy.deepcopy(model)
    inner = torch.optim.SGD(fast.parameters(), lr=model.config.adapt_lr)
    ex = _world(world.select(slice(0, cfg.num_examples)), 0)
    for _ in range(model.config.inner_steps):
        inner.zero_grad()
        fast.example_loss(ex).backward()
        inner.step()
    fast.zero_grad()
    windows = query_windows(world.select(slice(cfg.num_examples, None)), cfg.horizon, cfg.rollouts_per_query,
                            torch.Generator().manual_seed(3))
    weighted_loss(rollout_errors(fast.predict_delta, *windows), fast.delta_scale).backward()
    for n, p in fast.named_parameters():
        torch.testing.assert_close(got[n], p.grad, msg=n)


def test_mlp_fine_tuning_changes_only_the_last_layer(stats, batch):
    model = _model(stats, "mlp", adapt_steps=30)
    pred = model.adapt(_world(batch))
    n_last = model.net.num_layers - 1  # 4 hidden layers: 5 linear layers
    last = {f"net.weights.{n_last}", f"net.biases.{n_last}"}
    a, b = model.state_dict(), pred.model.state_dict()
    assert set(a) == set(b) and last <= set(a)
    for n in a:
        assert torch.equal(a[n], b[n]) != (n in last), n


def _classic_rk4(f, y, dt):
    k1 = f(y)
    k2 = f(y + dt / 2 * k1)
    k3 = f(y + dt / 2 * k2)
    k4 = f(y + dt * k3)
    return dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def test_node_is_rk4_of_its_network(stats, batch):
    model = _model(stats, "node").double()
    net = model.net.to_sequentials()[0]
    pose, u, e = batch.pose[0, :, 0].double(), batch.control[0, :, 0].double(), batch.embedding[0, :, 0].double()
    with torch.no_grad():
        got = model.predict_delta(pose, u, e)
        ctx = model.conditioning.held_inputs(u, e)
        sigma, dt = model.delta_scale, model.config.dt_s
        for i in range(pose.shape[0]):  # per sample, on an independent nn.Sequential copy
            s0 = torch.zeros(6, dtype=torch.float64)
            s0[3:5] = pose[i, 3:5]
            want = _classic_rk4(lambda s: net(torch.cat([s, ctx[i]])) * sigma / dt, s0, dt)
            torch.testing.assert_close(got[i], want, atol=1e-12, rtol=1e-10)
    mlp = _model(stats, "mlp").double()  # and the MLP is the network itself, no ODE
    with torch.no_grad():
        s0 = torch.zeros(pose.shape[0], 6, dtype=torch.float64)
        s0[:, 3:5] = pose[:, 3:5]
        want = mlp.net.to_sequentials()[0](torch.cat([s0, mlp.conditioning.held_inputs(u, e)], -1)) * mlp.delta_scale
        torch.testing.assert_close(mlp.predict_delta(pose, u, e), want)


@pytest.mark.parametrize("method", METHODS)
def test_checkpoint_round_trip_gives_identical_predictions(stats, batch, method, tmp_path):
    model = _model(stats, method, adapt_steps=20)
    save_model(model, tmp_path, step=3)
    loaded = load_model(tmp_path)
    assert type(loaded) is Baseline and loaded.config == model.config
    assert json.loads((tmp_path / "model.json").read_text())["method"] == method
    ex = _world(batch)
    x0, u, e = batch.pose[0, :, 0], batch.control[0], batch.embedding[0]
    with torch.no_grad():
        assert torch.equal(model.prior().rollout(x0, u, e), loaded.prior().rollout(x0, u, e))
        assert torch.equal(model.adapt(ex).rollout(x0, u, e), loaded.adapt(ex).rollout(x0, u, e))


def _reference_evaluate(model, sampler, protocol):
    """The validation numbers written out for VA alone (coefficients by hand, no predictor interface)."""
    gen = torch.Generator().manual_seed(protocol.seed)
    sums = {}
    nw = min(protocol.num_worlds, sampler.num_worlds)
    with torch.no_grad():
        for _ in range(protocol.batches):
            b = sampler.sample(nw, protocol.num_trajectories, protocol.trajectory_length, gen)
            examples = b.select(slice(0, protocol.num_examples)).transitions()
            windows = query_windows(b.select(slice(protocol.num_examples, None)), protocol.horizon, 1, None)
            for tag, alpha in (("", model.coefficients(examples)), ("_prior", model.alpha_prior)):
                err = rollout_errors(lambda x, u, e: model.predict_delta(x, u, e, alpha), *windows)
                last = err[:, :, -1]
                vals = {"loss": float(weighted_loss(err, model.delta_scale)),
                        "pos_err_m": float(last[..., :3].norm(dim=-1).mean()),
                        "yaw_err_rad": float(last[..., 5].abs().mean()),
                        "rp_err_rad": float(last[..., 3:5].pow(2).mean().sqrt())}
                for k, v in vals.items():
                    sums[k + tag] = sums.get(k + tag, 0.0) + v / protocol.batches
    return sums


def test_evaluate_gives_vas_numbers_unchanged(small_model, splits):
    with torch.no_grad():
        small_model.alpha_prior.copy_(torch.tensor([0.4, 0.3, 0.2, 0.1]))
    new = evaluate(small_model, splits[1], _protocol(2))
    ref = _reference_evaluate(small_model, splits[1], _protocol(2))
    assert new.pop("adapt_steps") == 0 and new.pop("adapt_s") > 0
    assert new == ref  # bit-identical


def test_evaluate_a_baseline(stats, splits):
    model = _model(stats, "node", adapt_steps=30)
    res = evaluate(model, splits[1], _protocol())
    assert res["adapt_steps"] == 30 and res["adapt_s"] > 0
    assert res["loss"] < res["loss_prior"]  # fine-tuning on the examples helps the untrained network


def test_presets_keep_the_paper_budgets():
    for config, n in ((MLPConfig, 40_000), (MAMLConfig, 20_000), (NODEConfig, 500)):
        paper = config.preset("paper")
        assert paper.adapt_steps == config().adapt_steps == n and paper.hidden == 313
        assert config.preset("demo").hidden == 221 and config.preset("tiny").adapt_steps < n
    assert MAMLConfig.preset("tiny").inner_steps == 2 and TrainConfig.preset("paper").steps == 1000


def test_cli_train_node_and_evaluate(recorded_dataset, tmp_path, capsys):
    cli.main(["dataset", "split", str(recorded_dataset.path), "--test-fraction", "0.34", "--val-fraction", "0.17"])
    run = tmp_path / "run"
    assert cli.main(["train", "--method", "node", "--data", str(recorded_dataset.path), "--embeddings", "none",
                     "--out", str(run), "--preset", "tiny", "--steps", "2", "--adapt-steps", "5", "--no-progress",
                     "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["method"] == "node" and result["steps"] == 2
    assert json.loads((run / "model.json").read_text())["method"] == "node"
    assert cli.main(["evaluate", "--run", str(run), "--data", str(recorded_dataset.path), "--embeddings", "none",
                     "--batches", "1", "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["method"] == "node" and res["all"]["adapt_steps"] == 5 and res["all"]["pos_err_m"] > 0


@pytest.mark.parametrize("method", ("mlp", "maml"))
def test_cli_train_other_baselines(method, tmp_path, capsys):
    out = tmp_path / method
    assert cli.main(["train", "--method", method, "--data", "synthetic:8,4", "--out", str(out), "--preset", "tiny",
                     "--steps", "2", "--adapt-steps", "5", "--no-progress", "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["method"] == method and result["val_adapt_steps"] == 5
    assert isinstance(load_model(out), Baseline)
