import numpy as np
import pytest
import torch

from vertiadaptor.evaluate.protocol import QueryWindows
from vertiadaptor.models import VA, VAConfig
from vertiadaptor.models.losses import pose_error
from vertiadaptor.models.metrics import accuracy
from vertiadaptor.models.va import ceiling
from vertiadaptor.models.va.ceiling import (lbfgs_stop_reason, path_optimal_alpha, path_rate, rollout_mse,
                                            rollout_mse_and_grad, rollout_optimal_alpha, start_points)
from vertiadaptor.models.va.model import AdaptedVA

HORIZON = 8

pytestmark = pytest.mark.usefixtures("one_thread")  # many small ops: a second thread only contends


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


# ------------------------------------------------------------------ the path ceiling (one alpha per window)
def _path_queries(model, splits, source, alphas=None, seed=7, horizon=HORIZON) -> QueryWindows:
    """Windows of the test split at ``source`` ``(Q, 2)``; with ``alphas`` ``(Q, k)`` their poses are the
    model's own rollouts, window w with alphas[w]."""
    batch = splits[1].sample(1, len(source), horizon + 1, torch.Generator().manual_seed(seed)).to(torch.float64)
    logged = _queries(batch, model.motion_input)
    pose = logged.pose
    if alphas is not None:
        with torch.no_grad():
            pose = torch.cat([model.load_adapted_state({"alpha": a}).rollout(
                logged.pose[w:w + 1, 0], logged.control[w:w + 1], logged.embedding[w:w + 1],
                previous_pose=None if logged.previous_pose is None else logged.previous_pose[w:w + 1])
                for w, a in enumerate(alphas)])
    return QueryWindows(pose, logged.control, logged.embedding, np.asarray(source), logged.previous_pose)


def _increment_ratios(path, source, rate) -> list[float]:
    """|alpha_w - alpha_prev| / (rate (t_w - t_prev)) of consecutive windows of each episode, by loops."""
    out = []
    for e in sorted({int(e) for e, _ in source}):
        chain = sorted((int(t), q) for q, (ee, t) in enumerate(source) if int(ee) == e)
        for (t0, a), (t1, b) in zip(chain, chain[1:]):
            b_e = rate[e] if isinstance(rate, dict) else rate
            out.append(float((path[b] - path[a]).norm()) / (b_e * (t1 - t0)))
    return out


@pytest.mark.parametrize("motion", [False, True], ids=["va", "va-vel"])
def test_a_per_window_alpha_rolls_out_as_separate_rollouts(motion, stats, splits):
    """AdaptedVA with alpha (Q, k) = Q rollouts with alpha (k,) each (the path ceiling relies on it)."""
    model = _model(motion, stats)
    queries = _path_queries(model, splits, [(0, 0)] * 5)
    alphas = torch.randn(5, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    together = AdaptedVA(model, alphas).rollout(queries.pose[:, 0], queries.control, queries.embedding,
                                                previous_pose=queries.previous_pose)
    one = lambda w: AdaptedVA(model, alphas[w]).rollout(  # noqa: E731
        queries.pose[w:w + 1, 0], queries.control[w:w + 1], queries.embedding[w:w + 1],
        previous_pose=None if queries.previous_pose is None else queries.previous_pose[w:w + 1])
    torch.testing.assert_close(together, torch.cat([one(w) for w in range(5)]), rtol=1e-12, atol=1e-12)
    assert rollout_mse(model, alphas, queries, HORIZON) == pytest.approx(
        np.mean([rollout_mse(model, alphas[w], window_of(queries, w), HORIZON) for w in range(5)]), rel=1e-12)


def window_of(queries: QueryWindows, w: int) -> QueryWindows:
    one = lambda x: None if x is None else x[w:w + 1]  # noqa: E731
    return QueryWindows(queries.pose[w:w + 1], queries.control[w:w + 1], queries.embedding[w:w + 1],
                        queries.source[w:w + 1], one(queries.previous_pose))


def test_a_zero_rate_gives_the_constant_ceiling(stats, splits, monkeypatch):
    """b = 0 on windows of one drive: the path is one vector, and its MSE the constant ceiling's (same start)."""
    model = _model(False, stats)
    source = [(0, 3 * i) for i in range(6)]
    generating = torch.tensor([0.6, -0.2, 0.9, 0.3], dtype=torch.float64) + 0.3 * torch.randn(
        6, 4, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    queries = _path_queries(model, splits, source, generating)
    monkeypatch.setattr(ceiling, "CHUNK", 4)  # two chunks
    prior = model.alpha_prior.clone()
    constant, constant_mse, _ = rollout_optimal_alpha(model, queries, HORIZON, {"prior": prior}, max_iter=100,
                                                      starts=1)
    path, mse, info = path_optimal_alpha(model, queries, HORIZON, {"prior": prior.expand(6, 4)}, 0.0, max_iter=100)
    assert torch.equal(path, path[:1].expand(6, 4))
    assert mse == pytest.approx(constant_mse, rel=1e-6) and mse < 0.9 * info["start_mse"]
    torch.testing.assert_close(path[0], constant, atol=1e-4, rtol=0)
    assert info["rate"] == {0: 0.0} and info["max_ratio"] == 0.0


def test_a_large_rate_recovers_each_windows_own_alpha(stats, splits):
    """Windows rolled out with their own alpha (two drives): with a bound far above their changes the path
    finds every window's alpha and an MSE ~ 0, beyond any constant vector."""
    model = _model(False, stats)
    source = [(0, 0), (0, 4), (0, 8), (1, 2), (1, 5)]
    generating = torch.tensor([0.6, -0.2, 0.9, 0.3], dtype=torch.float64) + 0.3 * torch.randn(
        5, 4, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    queries = _path_queries(model, splits, source, generating)
    start = model.alpha_prior.expand(5, 4)
    _, constant_mse, _ = rollout_optimal_alpha(model, queries, HORIZON, {"prior": start[0]}, starts=1)
    path, mse, info = path_optimal_alpha(model, queries, HORIZON, {"prior": start}, 10.0, max_iter=300)
    torch.testing.assert_close(path, generating, atol=1e-4, rtol=0)
    assert mse < 1e-8 * info["start_mse"] and mse < 1e-6 * constant_mse
    assert info["rate"] == {0: 10.0, 1: 10.0} and 0 < info["max_ratio"] < 0.1


def test_the_path_is_never_worse_than_its_start_and_keeps_the_start_rate(stats, splits, monkeypatch):
    """From a path that moves (a random walk), the bound its own fastest step: no increment of the result
    exceeds it, the MSE is at most the start's, and a run that ends worse returns the start."""
    model = _model(True, stats)
    source = [(0, 0), (0, 3), (0, 6), (0, 9), (2, 1), (2, 4), (5, 0)]
    steps = 0.05 * torch.randn(7, 4, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    walk = torch.cat([model.alpha_prior + steps[:4].cumsum(0), model.alpha_prior + steps[4:6].cumsum(0),
                      model.alpha_prior[None]])
    queries = _path_queries(model, splits, source, seed=9)
    rate = path_rate(walk, source)
    ratios = _increment_ratios(walk, source, {e: 1.0 for e in rate})
    assert rate[0] == pytest.approx(max(ratios[:3]) * (1 + 1e-6)) and rate[2] == pytest.approx(ratios[3] * (1 + 1e-6))
    assert rate[5] == 0.0
    path, mse, info = path_optimal_alpha(model, queries, HORIZON, {"walk": walk}, rate, max_iter=30)
    assert mse < info["starts"]["walk"] == pytest.approx(rollout_mse(model, walk, queries, HORIZON), rel=1e-12)
    assert max(_increment_ratios(path, source, rate)) <= 1 + 1e-9
    assert info["max_ratio"] == pytest.approx(max(_increment_ratios(path, source, rate)), rel=1e-9)
    assert info["stopped"] in ceiling.STOP_REASONS
    with pytest.raises(ValueError, match="beyond the bound"):
        path_optimal_alpha(model, queries, HORIZON, {"walk": walk}, {e: 0.99 * r for e, r in rate.items()})

    def worse(value_and_grad, x0, norm, max_iter):
        return x0 - 50.0, 10.0, {"iterations": 1, "evaluations": 1, "stopped": "max_iter", "grad_max": 1.0}

    monkeypatch.setattr(ceiling, "_lbfgs", worse)
    kept, kept_mse, kept_info = path_optimal_alpha(model, queries, HORIZON, {"walk": walk}, rate)
    assert torch.equal(kept, walk) and kept_mse == kept_info["starts"]["walk"] and kept_info["start"] == "walk"


def test_one_step_paths_match_scipy_on_the_constrained_least_squares(stats, splits):
    """Horizon 1: the error is affine in each window's alpha (e = e0 + A alpha), so the best path is a convex
    quadratic under the increment balls; scipy's SLSQP on that problem is the oracle, with a bound half the
    speed of the windows' own least-squares path, so constraints are active."""
    scipy_optimize = pytest.importorskip("scipy.optimize")
    model = _model(False, stats).requires_grad_(False)
    source = [(0, 0), (0, 2), (0, 3), (0, 6), (1, 1), (1, 4)]
    queries = _path_queries(model, splits, source, seed=11, horizon=1)
    Q, k = len(source), 4
    errors = lambda a: torch.stack([  # noqa: E731
        pose_error(AdaptedVA(model, a[w]).rollout(queries.pose[w:w + 1, 0], queries.control[w:w + 1, :1],
                                                  queries.embedding[w:w + 1, :1])[0, 1],
                   queries.pose[w, 1]) for w in range(Q)])  # (Q, 6)
    e0 = errors(torch.zeros(Q, k, dtype=torch.float64))
    A = torch.stack([errors(torch.eye(k, dtype=torch.float64)[i].expand(Q, k)) - e0 for i in range(k)], -1)
    probe = torch.randn(Q, k, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    torch.testing.assert_close(errors(probe), e0 + (A @ probe[..., None])[..., 0], rtol=1e-9, atol=1e-12)
    A, e0 = A.numpy(), e0.numpy()
    own = np.stack([np.linalg.lstsq(A[w], -e0[w], rcond=None)[0] for w in range(Q)])
    rate = {e: 0.5 * r for e, r in path_rate(torch.from_numpy(own), source, slack=0.0).items()}
    pairs = [(0, 1), (1, 2), (2, 3), (4, 5)]

    def mse(x):  # and its gradient
        r = e0 + np.einsum("wdk,wk->wd", A, x.reshape(Q, k))
        return float((r ** 2).mean()), (2 / r.size * np.einsum("wdk,wd->wk", A, r)).ravel()

    def ball(x, a, b):  # rho^2 - |x_b - x_a|^2 >= 0 and its gradient
        d = x.reshape(Q, k)[b] - x.reshape(Q, k)[a]
        grad = np.zeros((Q, k))
        grad[a], grad[b] = 2 * d, -2 * d
        return (rate[source[b][0]] * (source[b][1] - source[a][1])) ** 2 - d @ d, grad.ravel()

    constraints = [{"type": "ineq", "fun": lambda x, a=a, b=b: ball(x, a, b)[0],
                    "jac": lambda x, a=a, b=b: ball(x, a, b)[1]} for a, b in pairs]
    start = np.tile(model.alpha_prior.numpy(), Q)
    oracle = scipy_optimize.minimize(mse, start, jac=True, method="SLSQP", constraints=constraints,
                                     options={"ftol": 1e-13, "maxiter": 1000})
    assert oracle.success
    path, got, info = path_optimal_alpha(model, queries, 1, {"prior": torch.from_numpy(start).reshape(Q, k)}, rate,
                                         max_iter=300)
    assert got == pytest.approx(oracle.fun, rel=1e-6)
    np.testing.assert_allclose(path.numpy(), oracle.x.reshape(Q, k), atol=1e-5 * np.abs(oracle.x).max())
    assert info["at_bound"] > 0 and max(_increment_ratios(path, source, rate)) <= 1 + 1e-9
    assert info["stopped"] != "max_iter", info
