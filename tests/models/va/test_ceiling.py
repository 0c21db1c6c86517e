import numpy as np
import pytest
import torch

from vertiadaptor.evaluate.protocol import QueryWindows
from vertiadaptor.models import VA, VAConfig
from vertiadaptor.models.metrics import accuracy
from vertiadaptor.models.va import ceiling
from vertiadaptor.models.va.ceiling import (lbfgs_stop_reason, rollout_mse, rollout_mse_and_grad, rollout_optimal_alpha,
                                            start_points)

HORIZON = 8


def _queries(batch, previous: bool) -> QueryWindows:
    """The trajectories of one world of ``batch`` as query windows ``(N, L+1, 6)``."""
    b = batch.with_history() if previous else batch
    return QueryWindows(b.pose[0], b.control[0], b.embedding[0], np.zeros((b.pose.shape[1], 2), dtype=int),
                        None if b.previous_pose is None else b.previous_pose[0])


def _model(motion, stats) -> VA:
    torch.manual_seed(3)
    return VA(VAConfig(k=4, hidden=16, embed_hidden=16, motion_input=motion), stats).double()


@pytest.mark.parametrize("motion", [False, True], ids=["va", "va-vel"])
def test_recovers_the_alpha_that_generated_the_windows(motion, stats, splits):
    """Windows rolled out by the model itself with alpha*: from the prior, L-BFGS finds alpha* and MSE ~ 0."""
    model = _model(motion, stats)
    batch = splits[1].sample(1, 6, HORIZON + 1, torch.Generator().manual_seed(1)).to(torch.float64)
    logged = _queries(batch, model.motion_input)
    alpha_star = torch.tensor([0.6, -0.2, 0.9, 0.3], dtype=torch.float64)
    with torch.no_grad():
        pose = model.load_adapted_state({"alpha": alpha_star}).rollout(
            logged.pose[:, 0], logged.control, logged.embedding, previous_pose=logged.previous_pose)
    queries = QueryWindows(pose, logged.control, logged.embedding, logged.source, logged.previous_pose)
    prior = model.alpha_prior.clone()
    start = rollout_mse(model, prior, queries, HORIZON)
    assert start > 1e-4
    alpha, mse, info = rollout_optimal_alpha(model, queries, HORIZON, {"prior": prior}, max_iter=100, starts=1)
    assert info["start"] == "prior" and info["iterations"] >= 1 and len(info["runs"]) == 1
    torch.testing.assert_close(alpha, alpha_star, atol=1e-5, rtol=0)
    assert mse < 1e-9 * start


def test_ceiling_is_at_most_every_start(stats, splits, monkeypatch):
    """A prior fitted on training worlds, a buffer fit and the one-step fit on the queries of an unseen world:
    the ceiling beats all three, and its MSE is the evaluation's ``mse`` of its alpha."""
    torch.manual_seed(3)
    model = VA(VAConfig(k=4, hidden=16, embed_hidden=16), stats)
    model.fit_prior(splits[0], torch.Generator().manual_seed(0), 1, 8, 6, 10)
    world = splits[1].sample(1, 10, 12, torch.Generator().manual_seed(2))
    buffer = world.select(slice(0, 4)).transitions().reshape(-1)
    queries = _queries(world.select(slice(4, None)), False)  # windows of 12 steps, the first 8 scored
    starts = {"prior": model.alpha_prior.clone(), "buffer": model.adapt(buffer).alpha,
              "queries-one-step": model.adapt(queries.transitions()).alpha}
    monkeypatch.setattr(ceiling, "CHUNK", 4)  # 6 windows: two chunks
    alpha, mse, info = rollout_optimal_alpha(model, queries, HORIZON, starts, max_iter=50)
    assert set(info["starts"]) == set(starts)
    for name, a in starts.items():
        start = accuracy(model.load_adapted_state({"alpha": a}), queries, HORIZON, model.delta_scale)["mse"]
        assert info["starts"][name] == pytest.approx(start, rel=1e-6)
        assert mse <= start
    assert mse < 0.99 * min(info["starts"].values())  # strictly better than the best start, not just no worse
    scored = accuracy(model.load_adapted_state({"alpha": alpha}), queries, HORIZON, model.delta_scale)["mse"]
    assert mse == pytest.approx(scored, rel=1e-6)
    assert info["mse_float64"] == pytest.approx(mse, rel=1e-5)


@pytest.mark.parametrize("motion", [False, True], ids=["va", "va-vel"])
def test_gradient_is_the_gradient_of_the_scored_mse(motion, stats, splits, monkeypatch):
    """The chunked gradient L-BFGS is given equals central differences of the scored MSE (float64)."""
    model = _model(motion, stats)
    batch = splits[1].sample(1, 5, HORIZON + 1, torch.Generator().manual_seed(4)).to(torch.float64)
    queries = _queries(batch, model.motion_input)
    monkeypatch.setattr(ceiling, "CHUNK", 2)  # 5 windows: three chunks
    alpha = torch.tensor([0.5, 0.1, -0.4, 0.7], dtype=torch.float64)
    value, grad = rollout_mse_and_grad(model, alpha, queries, HORIZON)
    assert value == pytest.approx(rollout_mse(model, alpha, queries, HORIZON), rel=1e-12)
    h, eye = 1e-6, torch.eye(4, dtype=torch.float64)
    central = torch.tensor([(rollout_mse(model, alpha + h * e, queries, HORIZON)
                             - rollout_mse(model, alpha - h * e, queries, HORIZON)) / (2 * h) for e in eye],
                           dtype=torch.float64)
    torch.testing.assert_close(grad, central, rtol=1e-6, atol=1e-9 * float(central.abs().max()))


def _minimise(value_and_grad, x0, **options) -> str:
    """One ``torch.optim.LBFGS`` step (strong Wolfe) on ``value_and_grad(x) -> (f, df/dx)``, then its stop reason."""
    x = x0.clone().requires_grad_(True)
    opt = torch.optim.LBFGS([x], lr=1.0, line_search_fn="strong_wolfe", **options)

    def closure():
        f, g = value_and_grad(x.detach())
        x.grad = g
        return f

    opt.step(closure)
    return lbfgs_stop_reason(opt, float(closure()))


def _quadratic(x):
    """f = 1/2 x^T A x - b^T x with A = diag(1, 10, 100), b = 1."""
    a = torch.tensor([1.0, 10.0, 100.0], dtype=torch.float64)
    return float(0.5 * (a * x * x).sum() - x.sum()), a * x - 1


def test_stop_reason_gradient_tolerance_max_iter_and_a_stalled_line_search():
    """On the quadratic L-BFGS reaches a largest |gradient| of 3.7e-9 (f's float64 rounding) in 16 iterations: a
    gradient tolerance of 1e-7 stops it there; below that, the slope of the next direction (-1e-18) is under the
    change tolerance 1e-14 (no step taken), and with a change tolerance of 1e-20 the line search returns a zero
    step (stalled, not a tolerance)."""
    x0 = torch.tensor([3.0, -2.0, 1.0], dtype=torch.float64)
    assert _minimise(_quadratic, x0, max_iter=100, tolerance_grad=1e-7, tolerance_change=1e-14) == "gradient_tolerance"
    assert _minimise(_quadratic, x0, max_iter=2, max_eval=10, tolerance_grad=1e-7) == "max_iter"
    assert _minimise(_quadratic, x0, max_iter=5, max_eval=3, tolerance_grad=1e-7) == "max_eval"
    assert _minimise(_quadratic, x0, max_iter=100, tolerance_grad=1e-9,
                     tolerance_change=1e-14) == "direction_tolerance"
    assert _minimise(_quadratic, x0, max_iter=100, tolerance_grad=1e-9,
                     tolerance_change=1e-20) == "line_search_stalled"
    assert _minimise(_quadratic, torch.ones(3, dtype=torch.float64) / torch.tensor([1.0, 10.0, 100.0]),
                     max_iter=100, tolerance_grad=1e-9) == "gradient_tolerance"  # the start is the optimum

    def wrong_gradient(x):  # f = |x|^2 with the gradient's sign flipped: no step along -g lowers f
        return float(x.square().sum()), -2 * x

    assert _minimise(wrong_gradient, x0, max_iter=100, tolerance_grad=1e-9,
                     tolerance_change=1e-12) == "line_search_stalled"


def test_start_points_order_and_perturbation_are_fixed():
    starts = {"prior": torch.zeros(4), "buffer": torch.tensor([1.0, -1.0, 0.5, 0.0]), "one-step": torch.ones(4)}
    mses = {"prior": 0.3, "buffer": 0.1, "one-step": 0.2}
    points = start_points(starts, mses, 5)
    assert list(points) == ["buffer", "perturbed-1", "one-step", "prior", "perturbed-2"]
    rms = float(starts["buffer"].square().mean().sqrt())
    for name in ("perturbed-1", "perturbed-2"):
        assert 0 < float((points[name] - starts["buffer"]).abs().max()) < 0.5 * rms
    assert not torch.equal(points["perturbed-1"], points["perturbed-2"])
    again = start_points(starts, mses, 2)
    assert list(again) == ["buffer", "perturbed-1"] and torch.equal(again["perturbed-1"], points["perturbed-1"])


def test_several_starts_are_never_worse_than_one(stats, splits):
    """The same problem as above: three L-BFGS runs keep the best, the first of them the single-start run."""
    torch.manual_seed(3)
    model = VA(VAConfig(k=4, hidden=16, embed_hidden=16), stats)
    model.fit_prior(splits[0], torch.Generator().manual_seed(0), 1, 8, 6, 10)
    world = splits[1].sample(1, 10, 12, torch.Generator().manual_seed(2))
    buffer = world.select(slice(0, 4)).transitions().reshape(-1)
    queries = _queries(world.select(slice(4, None)), False)
    starts = {"prior": model.alpha_prior.clone(), "buffer": model.adapt(buffer).alpha}
    _, one, _ = rollout_optimal_alpha(model, queries, HORIZON, starts, max_iter=5, starts=1)
    alpha, three, info = rollout_optimal_alpha(model, queries, HORIZON, starts, max_iter=5, starts=3)
    assert [r["start"] for r in info["runs"]] == ["buffer" if starts_mse_buffer_lower(info) else "prior",
                                                  "perturbed-1", "prior" if starts_mse_buffer_lower(info) else "buffer"]
    assert info["runs"][0]["mse"] == pytest.approx(one, rel=1e-9)
    assert three <= one and three == min(r["mse"] for r in info["runs"])
    assert info["evaluations"] == sum(r["evaluations"] for r in info["runs"])
    assert all(r["stopped"] in ceiling.STOP_REASONS for r in info["runs"])
    assert accuracy(model.load_adapted_state({"alpha": alpha}), queries, HORIZON,
                    model.delta_scale)["mse"] == pytest.approx(three, rel=1e-6)


def starts_mse_buffer_lower(info) -> bool:
    return info["starts"]["buffer"] < info["starts"]["prior"]
