"""Baselines (MLP, neural ODE, first-order MAML) under VA's interface."""

import copy
import dataclasses
import json

import pytest
import torch

from vertiadaptor import cli
from vertiadaptor.dataset import TrajectoryBatch, Transitions
from vertiadaptor.errors import ConfigError
from vertiadaptor.frames import compose_body_delta
from vertiadaptor.models import METHODS as REGISTRY
from vertiadaptor.models import RolloutProtocol, TrainConfig, load_model, protocol_metrics, save_model
from vertiadaptor.models.adaptation.least_squares import ridge_cv, ridge_solve
from vertiadaptor.models.adaptation.settings import FineTuneAdaptation, MLPAdaptation, VAAdaptation
from vertiadaptor.models.baselines.config import MAMLConfig, MLPConfig, NODEConfig
from vertiadaptor.models.baselines.networks import Baseline
from vertiadaptor.models.losses import query_windows, rollout_errors, weighted_loss
from vertiadaptor.models.predictor import adapting_view
from vertiadaptor.models.tuning_grids import RIDGE_LAMBDAS

METHODS = ("mlp", "node", "maml")


def _model(stats, method, **adaptation):
    """A small baseline of ``method``, its adaptation settings the defaults but ``adaptation``."""
    torch.manual_seed(2)
    config = REGISTRY[method].config
    extra = {"inner_steps": 2} if method == "maml" else {}
    settings = dataclasses.replace(config().adaptation, **adaptation)
    return Baseline(config(hidden=16, embed_hidden=8, adaptation=settings, **extra), stats)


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
    model = _model(stats, method, steps=5000, window=20, tol=1e-2)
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
    inner = torch.optim.SGD(fast.parameters(), lr=model.config.adaptation.lr)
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
    model = _model(stats, "mlp", steps=30)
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
    model = _model(stats, method, steps=20)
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
    from vertiadaptor.models.losses import pose_error

    gen = torch.Generator().manual_seed(protocol.seed)
    sums = {}
    nw = min(protocol.num_worlds, sampler.num_worlds)
    with torch.no_grad():
        for _ in range(protocol.batches):
            b = sampler.sample(nw, protocol.num_trajectories, protocol.trajectory_length, gen)
            examples = b.select(slice(0, protocol.num_examples)).transitions()
            queries = b.select(slice(protocol.num_examples, None))
            windows = query_windows(queries, protocol.horizon, 1, None)
            steps = TrajectoryBatch(*windows).transitions()
            for tag, alpha in (("", model.coefficients(examples)), ("_prior", model.alpha_prior)):
                err = rollout_errors(lambda x, u, e: model.predict_delta(x, u, e, alpha), *windows)
                one = pose_error(compose_body_delta(steps.pose, model.predict_delta(
                    steps.pose, steps.control, steps.embedding, alpha)), steps.next_pose)
                vals = {"mse": err.pow(2).mean().item(), "mse_dof": err.pow(2).reshape(-1, 6).mean(0),
                        "loss": float(weighted_loss(err, model.delta_scale)),
                        "one_step_rmse": one.pow(2).mean((0, 1)).sqrt(),
                        "pos_err_m": err[..., :3].norm(dim=-1).mean((0, 1)),
                        "ang_err_rad": err[..., 3:].norm(dim=-1).mean((0, 1))}
                for k, v in vals.items():
                    sums[k + tag] = sums.get(k + tag, 0.0) + v / protocol.batches
    return {k: v.tolist() if isinstance(v, torch.Tensor) else v for k, v in sums.items()}


def test_evaluate_gives_vas_numbers_unchanged(small_model, splits):
    with torch.no_grad():
        small_model.alpha_prior.copy_(torch.tensor([0.4, 0.3, 0.2, 0.1]))
    new = protocol_metrics(small_model, splits[1], _protocol(2))
    ref = _reference_evaluate(small_model, splits[1], _protocol(2))
    assert new.pop("adapt_steps") == 0 and new.pop("adapt_s") > 0
    assert new.keys() == ref.keys()
    for k in ref:
        assert new[k] == pytest.approx(ref[k], rel=1e-5, abs=1e-7), k


def test_evaluate_a_baseline(stats, splits):
    model = _model(stats, "node", steps=30)
    res = protocol_metrics(model, splits[1], _protocol())
    assert res["adapt_steps"] == 30 and res["adapt_s"] > 0
    assert res["loss"] < res["loss_prior"]  # fine-tuning on the examples helps the untrained network


def test_presets_keep_the_paper_budgets():
    for config, n in ((MLPConfig, 40_000), (MAMLConfig, 20_000), (NODEConfig, 500)):
        paper = config.preset("paper")
        assert paper.adaptation.steps == config().adaptation.steps == n and paper.hidden == 313
        assert config.preset("demo").hidden == 221 and config.preset("tiny").adaptation.steps < n
    assert MAMLConfig.preset("tiny").inner_steps == 2 and TrainConfig.preset("paper").steps == 1000


def test_cli_train_node_and_evaluate(recorded_dataset, tmp_path, capsys):
    cli.main(["dataset", "split", str(recorded_dataset.path), "--test-fraction", "0.34", "--val-fraction", "0.17",
              "--allow-missing-classes"])
    run = tmp_path / "run"
    assert cli.main(["train", "--method", "node", "--data", str(recorded_dataset.path), "--embeddings", "none",
                     "--out", str(run), "--preset", "tiny", "--steps", "2", "--adaptation.steps", "5",
                     "--num-trajectories", "5", "--num-examples", "2", "--no-progress", "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["method"] == "node" and result["steps"] == 2
    assert json.loads((run / "model.json").read_text())["method"] == "node"
    assert cli.main(["evaluate", "--runs", str(run), "--data", str(recorded_dataset.path), "--embeddings", "none",
                     "--out", str(tmp_path / "eval"), "--examples", "12", "--max-horizon", "8", "--horizon", "4",
                     "--no-reference", "--no-tuned", "--json"]) == 0
    res = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert set(res["methods"]) == {"node"} and res["adapt_steps"]["node"]["mean"] == 5
    assert res["mse"]["node"]["all"]["mean"] > 0


@pytest.mark.parametrize("method", ("mlp", "maml"))
def test_cli_train_other_baselines(method, tmp_path, capsys):
    out = tmp_path / method
    assert cli.main(["train", "--method", method, "--data", "synthetic:8,4", "--out", str(out), "--preset", "tiny",
                     "--steps", "2", "--adaptation.steps", "5", "--no-progress", "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["method"] == method and result["val"]["adapt_steps"] == 5
    assert isinstance(load_model(out), Baseline)


# ---------------------------------------------------------------------- the tuned configuration's options
def _trajectory(family, world_id, length, seed=0):
    """One contiguous trajectory of ``length`` transitions in one synthetic world, ``(length, ·)``."""
    b = family.sampler([world_id]).sample(1, 1, length, torch.Generator().manual_seed(seed))
    return _world(b)


def _cat(*parts):
    return Transitions(*(torch.cat([getattr(p, f) for p in parts]) for f in ("pose", "control", "embedding",
                                                                            "next_pose")))


def _heldout_loss_by_hand(model, held, horizon):
    """Sigma-weighted rollout loss from every step of a contiguous ``held`` with ``horizon`` steps left."""
    poses = torch.cat([held.pose, held.next_pose[-1:]])
    starts = range(len(held) - horizon + 1)
    windows = (torch.stack([poses[t:t + horizon + 1] for t in starts]),
               torch.stack([held.control[t:t + horizon] for t in starts]),
               torch.stack([held.embedding[t:t + horizon] for t in starts]))
    with torch.no_grad():
        return float(weighted_loss(rollout_errors(model.predict_delta, *windows), model.delta_scale))


def test_new_adaptation_options_are_validated():
    for bad in ({"holdout": 1.0}, {"holdout": -0.1}, {"holdout_horizon": 0}, {"patience": 0}, {"pull": -1.0},
                {"pull": float("inf")}, {"lr": 0.0}, {"window": 0}, {"steps": -1}, {"steps": 1.5}):
        for adaptation in (FineTuneAdaptation, MLPAdaptation):
            with pytest.raises(ConfigError, match=f"adaptation.{next(iter(bad))} must be") as caught:
                adaptation(**bad)
            assert caught.value.field == f"adaptation.{next(iter(bad))}"
    with pytest.raises(ConfigError, match="adaptation.solver"):
        MLPAdaptation(solver="sgd")
    with pytest.raises(ConfigError, match="adaptation of a NODEConfig must be a FineTuneAdaptation"):
        NODEConfig(adaptation=MLPAdaptation())  # the closed-form last layer is the MLP's only
    with pytest.raises(ConfigError, match="adaptation of a MLPConfig must be a MLPAdaptation"):
        MLPConfig(adaptation=FineTuneAdaptation())
    for config in (MLPConfig, NODEConfig, MAMLConfig):  # defaults: the paper's adaptation, nothing held out
        c = config().adaptation
        assert (c.holdout, c.pull, c.freeze_conditioning) == (0.0, 0.0, False)
    assert MLPConfig().adaptation.solver == "adam"


def test_ridge_solve_is_the_augmented_least_squares():
    g = torch.Generator().manual_seed(0)
    M, d, o = 40, 9, 6
    F = torch.randn(M, d, generator=g, dtype=torch.float64)
    Y = torch.randn(M, o, generator=g, dtype=torch.float64)
    W0 = torch.randn(d, o, generator=g, dtype=torch.float64)
    lam = 0.3
    # ||F W - Y||^2 / M + lam ||W - W0||^2  ==  (1/M) || [F; sqrt(M lam) I] W - [Y; sqrt(M lam) W0] ||^2
    r = (M * lam) ** 0.5
    want = torch.linalg.lstsq(torch.cat([F, r * torch.eye(d, dtype=torch.float64)]),
                              torch.cat([Y, r * W0])).solution
    torch.testing.assert_close(ridge_solve(F, Y, W0, lam), want, atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(ridge_solve(F, Y, W0, 1e-12), torch.linalg.lstsq(F, Y).solution, atol=1e-8,
                               rtol=1e-8)  # lam -> 0: plain least squares
    assert torch.equal(ridge_solve(F, Y, W0, float("inf")), W0)
    # cross-validation over contiguous folds, against a loop with lstsq on each fold's complement
    lambdas = (1e-3, 1.0, float("inf"))
    lam_cv, cv = ridge_cv(F, Y, W0, lambdas, folds=4)
    want_cv = []
    for lam in lambdas:
        err = 0.0
        for k in range(4):
            val = torch.zeros(M, dtype=torch.bool)
            val[k * 10:(k + 1) * 10] = True
            Ft, Yt, m = F[~val], Y[~val], int((~val).sum())
            if lam == float("inf"):
                W = W0
            else:
                r = (m * lam) ** 0.5
                W = torch.linalg.lstsq(torch.cat([Ft, r * torch.eye(d, dtype=torch.float64)]),
                                       torch.cat([Yt, r * W0])).solution
            err += float((F[val] @ W - Y[val]).pow(2).sum())
        want_cv.append(err / M)
    assert cv == pytest.approx(want_cv, rel=1e-9) and lam_cv == lambdas[min(range(3), key=want_cv.__getitem__)]


def test_ridge_last_layer_adaptation(stats, family):
    model = _model(stats, "mlp", solver="ridge")
    ex = _trajectory(family, 40, 60)
    pred = model.adapt(ex)
    assert pred.adapt_steps == 0 and pred.steps_run == 0 and pred.fit.ridge_lambda in RIDGE_LAMBDAS
    assert len(pred.fit.ridge_cv) == len(RIDGE_LAMBDAS)
    with torch.no_grad():
        feats = model.features(ex.pose, ex.control, ex.embedding).double()
        feats = torch.cat([feats, torch.ones(len(ex), 1, dtype=torch.float64)], 1)
        y = model.conditioning.normalized_targets(ex.pose, ex.next_pose).double()
        w, b = model.last_layer()
        w0 = torch.cat([w[0], b[0]]).double()
        want = ridge_solve(feats, y, w0, pred.fit.ridge_lambda)
    got_w, got_b = pred.model.last_layer()
    torch.testing.assert_close(torch.cat([got_w[0], got_b[0]]).double(), want, atol=1e-5, rtol=1e-5)
    a, c = model.state_dict(), pred.model.state_dict()  # everything else is the trained model's
    n_last = model.net.num_layers - 1
    for n in a:
        if n not in (f"net.weights.{n_last}", f"net.biases.{n_last}"):
            assert torch.equal(a[n], c[n]), n
    with torch.no_grad():  # the CV's choice fits the buffer no worse than the trained layer
        assert float(pred.model.example_loss(ex)) <= float(model.example_loss(ex)) + 1e-6


@pytest.mark.parametrize("method", METHODS)
def test_holdout_from_another_world_never_returns_worse_than_the_prior(stats, family, method):
    model = _model(stats, method, holdout=0.2, holdout_horizon=4, lr=5e-3, steps=200,
                   window=10, patience=2)
    held = _trajectory(family, 45, 10, seed=1)  # the last 20 % of the buffer: another world
    ex = _cat(_trajectory(family, 40, 40), held)
    pred = model.adapt(ex)
    prior_loss = _heldout_loss_by_hand(model, held, 4)
    got = _heldout_loss_by_hand(pred.model, held, 4)
    assert pred.holdout_steps[0] == 0 and pred.holdout_losses[0] == pytest.approx(prior_loss, rel=1e-5)
    assert got <= prior_loss * (1 + 1e-6)
    best = min(range(len(pred.holdout_losses)), key=pred.holdout_losses.__getitem__)
    assert got == pytest.approx(pred.holdout_losses[best], rel=1e-5)
    assert pred.adapt_steps == pred.holdout_steps[best] <= pred.steps_run


def _driven_by(model, drive):
    """The transitions ``model`` itself predicts under the controls / embeddings of ``drive`` (contiguous)."""
    with torch.no_grad():
        poses = model.prior().rollout(drive.pose[:1], drive.control[None], drive.embedding[None])[0]
    return Transitions(poses[:-1], drive.control, drive.embedding, poses[1:])


@pytest.mark.parametrize("method", METHODS)
def test_holdout_keeps_the_prior_where_it_is_exact(stats, family, method):
    """Held-out transitions that the prior predicts exactly: any adapted weights are worse there."""
    model = _model(stats, method, holdout=0.25, lr=3e-3, steps=60, window=10)
    buffer = _cat(_trajectory(family, 41, 30), _driven_by(model, _trajectory(family, 40, 10, seed=2)))
    pred = model.adapt(buffer)
    assert pred.holdout_losses[0] < 1e-8 and all(h > 1e-6 for h in pred.holdout_losses[1:])
    assert pred.steps_run > 0 and pred.adapt_steps == 0
    for n, p in model.state_dict().items():
        assert torch.equal(pred.model.state_dict()[n], p), n
    no_holdout = model.with_adaptation(dataclasses.replace(model.config.adaptation, holdout=0.0)).adapt(buffer)
    assert no_holdout.adapt_steps > 0  # without the holdout the same buffer changes the weights
    if method == "mlp":  # the ridge layer is rejected the same way
        ridge = model.with_adaptation(dataclasses.replace(model.config.adaptation, solver="ridge")).adapt(buffer)
        assert ridge.holdout_losses[0] < 1e-8 < ridge.holdout_losses[1]
        assert torch.equal(ridge.model.last_layer()[0], model.last_layer()[0])


def _max_change(a, b, prefix="net."):
    return max(float((a[n] - b[n]).abs().max()) for n in a if n.startswith(prefix))


def test_a_strong_pull_keeps_the_pretrained_weights(stats, family):
    ex = _trajectory(family, 40, 40)
    free = _model(stats, "node", lr=1e-3, steps=40, tol=0.0)
    pulled = _model(stats, "node", lr=1e-3, steps=40, tol=0.0, pull=1e6)
    w0 = free.state_dict()
    moved = _max_change(free.adapt(ex).model.state_dict(), w0)
    kept = _max_change(pulled.adapt(ex).model.state_dict(), w0)
    assert moved > 1e-2 and kept < 0.1 * moved, (moved, kept)


def test_frozen_conditioning_is_not_adapted(stats, family):
    ex = _trajectory(family, 40, 40)
    for freeze in (True, False):
        model = _model(stats, "node", steps=10, freeze_conditioning=freeze)
        before = model.state_dict()
        after = model.adapt(ex).model.state_dict()
        cond = [n for n in before if n.startswith("conditioning.") and "encoder" in n]
        assert cond and all(torch.equal(before[n], after[n]) for n in cond) == freeze
        assert _max_change(after, before) > 0  # the network itself is adapted either way


def test_maml_adapts_with_its_inner_step_count(stats, family):
    model = _model(stats, "maml")
    tuned = model.with_adaptation(dataclasses.replace(model.config.adaptation, steps=model.config.inner_steps,
                                                      holdout=0.2))
    assert tuned.net is model.net and tuned.config.adaptation.steps == 2 and model.config.adaptation.steps == 20_000
    pred = tuned.adapt(_trajectory(family, 40, 40))
    assert pred.steps_run == 2 and pred.holdout_steps == [0, 2] and pred.adapt_steps in (0, 2)
    with pytest.raises(ConfigError):
        adapting_view(model, dataclasses.replace(model.config, hidden=8))
    with pytest.raises(ConfigError):
        model.with_adaptation(VAAdaptation())
