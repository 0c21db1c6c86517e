import numpy as np
import pytest
import torch

from vertiadaptor.evaluate.protocol import QueryWindows
from vertiadaptor.models import VA, VAConfig, ceiling
from vertiadaptor.models.ceiling import rollout_mse, rollout_mse_and_grad, rollout_optimal_alpha
from vertiadaptor.models.metrics import accuracy

HORIZON = 8


def _queries(batch, previous: bool) -> QueryWindows:
    """The trajectories of one world of ``batch`` as query windows ``(N, L+1, 6)``."""
    b = batch.with_previous_pose() if previous else batch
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
    alpha, mse, info = rollout_optimal_alpha(model, queries, HORIZON, {"prior": prior}, max_iter=100)
    assert info["start"] == "prior" and info["iterations"] >= 1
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
