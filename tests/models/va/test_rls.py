"""Recursive least squares (models/va/rls.py) against batch solves, known coefficients and closed forms."""

import math

import numpy as np
import pytest
import torch

from vertiadaptor.dataset import Transitions
from vertiadaptor.errors import ConfigError
from vertiadaptor.models import VA, AdaptedVA, Predictor, VAAdaptation, VAConfig
from vertiadaptor.models.va.rls import RecursiveLeastSquares, RLSAdapter, RLSConfig

F64 = torch.float64


@pytest.fixture(scope="module")
def model6(stats):
    torch.manual_seed(3)
    return VA(VAConfig(k=6, hidden=16, embed_hidden=16), stats)


@pytest.fixture(scope="module")
def drive(splits):
    """200 consecutive transitions of each of two synthetic worlds, ``(2, 200, ·)``."""
    return splits[0].sample(2, 1, 200, torch.Generator().manual_seed(7)).transitions()


@pytest.fixture(scope="module")
def features(model6, drive):
    """Basis increments G/sigma ``(400, 6, 6)`` along the two drives, world after world (float64)."""
    with torch.no_grad():
        return model6.basis_increments(drive.pose, drive.control, drive.embedding).reshape(400, 6, 6).double()


def _ridge_oracle(G: np.ndarray, y: np.ndarray, alpha0: np.ndarray, information: float):
    """argmin sum ||y_t - G_t^T a||^2 + information ||a - alpha0||^2 and its inverse information (numpy)."""
    k = G.shape[1]
    A = np.einsum("mid,mjd->ij", G, G) + information * np.eye(k)
    return np.linalg.solve(A, np.einsum("mid,md->i", G, y) + information * alpha0), np.linalg.inv(A)


def test_forgetting_one_equals_the_batch_ridge_solution_with_the_same_prior(model6, drive):
    ex = Transitions(drive.pose[0, :80], drive.control[0, :80], drive.embedding[0, :80], drive.next_pose[0, :80])
    with torch.no_grad():
        G = model6.basis_increments(ex.pose, ex.control, ex.embedding).double()
        y = model6.conditioning.normalized_targets(ex.pose, ex.next_pose).double()
    alpha0 = torch.linspace(-0.5, 1.0, 6, dtype=F64)
    cfg = RLSConfig(forgetting=1.0, prior_samples=40)
    rls = RecursiveLeastSquares.from_prior(alpha0, model6.config.ridge, cfg)
    for t in range(len(ex)):
        rls.update(G[t], y[t])
    want_alpha, want_cov = _ridge_oracle(G.numpy(), y.numpy(), alpha0.numpy(), 40 * model6.config.ridge)
    np.testing.assert_allclose(rls.alpha.numpy(), want_alpha, rtol=0, atol=1e-6 * np.abs(want_alpha).max())
    np.testing.assert_allclose(rls.covariance.numpy(), want_cov, rtol=0, atol=1e-6 * np.abs(want_cov).max())


def test_adapter_starts_at_va_star_and_continues_its_solve(model6, drive):
    """From VA* on a buffer A, RLS with f = 1 on B equals the ridge solve on A + B with A's ridge term."""
    A = Transitions(drive.pose[0, :50], drive.control[0, :50], drive.embedding[0, :50], drive.next_pose[0, :50])
    B = Transitions(*(t[0, 50:90] for t in (drive.pose, drive.control, drive.embedding, drive.next_pose)))
    adapter = RLSAdapter(model6, RLSConfig(forgetting=1.0), examples=A)
    torch.testing.assert_close(adapter.predictor.alpha, model6.adapt(A).alpha)
    for t in range(len(B)):
        assert adapter.observe(B.pose[t], B.control[t], B.embedding[t], B.next_pose[t])
    both = Transitions(*(torch.cat([getattr(A, f), getattr(B, f)]) for f in ("pose", "control", "embedding",
                                                                                 "next_pose")))
    with torch.no_grad():
        G = model6.basis_increments(both.pose, both.control, both.embedding).double().numpy()
        y = model6.conditioning.normalized_targets(both.pose, both.next_pose).double().numpy()
    want, _ = _ridge_oracle(G, y, np.zeros(6), len(A) * model6.config.ridge)
    np.testing.assert_allclose(adapter.rls.alpha.numpy(), want, rtol=0, atol=1e-6 * np.abs(want).max())
    pred = adapter.predictor
    assert isinstance(pred, Predictor) and pred.alpha.dtype == torch.float32
    with torch.no_grad():
        torch.testing.assert_close(pred.predict(B.pose[:3], B.control[:3], B.embedding[:3]),
                                   AdaptedVA(model6, torch.from_numpy(want).float()).predict(
                                       B.pose[:3], B.control[:3], B.embedding[:3]))


def _switch(features, noise=0.05):
    """Targets of two known coefficient vectors: alpha_A on the first 200 transitions, alpha_B after."""
    g = torch.Generator().manual_seed(1)
    a_A, a_B = torch.randn(6, generator=g, dtype=F64), torch.randn(6, generator=g, dtype=F64)
    truth = torch.cat([a_A.expand(200, 6), a_B.expand(200, 6)])
    y = torch.einsum("tkd,tk->td", features, truth) + noise * torch.randn(400, 6, generator=g, dtype=F64)
    return a_A, a_B, y


def _steps_to_track(features, config):
    """Transitions after the switch until the relative prediction error on world B stays below 0.1, and
    the changes detected (None: never within the 200 transitions of B)."""
    a_A, a_B, y = _switch(features)
    G_B = features[200:]

    def rel(a, target):
        return float((torch.einsum("tkd,k->td", G_B, a - target).square().mean()
                      / torch.einsum("tkd,k->td", G_B, a_A - a_B).square().mean()).sqrt())

    rls = RecursiveLeastSquares.from_prior(torch.zeros(6, dtype=F64), 1e-3, config)
    errors, changes = [], []
    for t in range(400):
        if bool(rls.update(features[t], y[t])):
            changes.append(t)
        errors.append(rel(rls.alpha, a_A if t < 200 else a_B))
    assert max(errors[150:200]) < 0.05  # before the switch it had found alpha_A
    tracked = next((t for t in range(200, 400) if max(errors[t:]) < 0.1), None)
    return (None if tracked is None else tracked - 199), changes


def test_forgetting_tracks_a_coefficient_switch(features):
    """Documented (docs/models.md): forgetting 0.95 tracks within 60 transitions (measured 48); without
    forgetting it does not within the 200 transitions after the switch."""
    steps, _ = _steps_to_track(features, RLSConfig(forgetting=0.95))
    assert steps is not None and steps <= 60
    assert _steps_to_track(features, RLSConfig(forgetting=1.0))[0] is None


def test_change_detection_resets_and_tracks_faster(features):
    """Documented: with the innovation test, forgetting 0.99 tracks within 15 transitions (measured 9; 10 s
    memory without the test: not within 200); the change is detected within 5 transitions, never before."""
    steps, changes = _steps_to_track(features, RLSConfig(forgetting=0.99, detect_changes=True))
    assert steps is not None and steps <= 15
    assert changes and 200 <= changes[0] <= 205 and len(changes) <= 3
    assert _steps_to_track(features, RLSConfig(forgetting=0.99))[0] is None


def test_innovation_threshold_is_the_chi_square_quantile():
    """Closed form for D = 2: the chi^2_2 tail is exp(-x / 2)."""
    rls = RecursiveLeastSquares.from_prior(torch.zeros(3, dtype=F64), 1e-3, RLSConfig(detect_changes=True,
                                                                                       change_p=0.01))
    rls.update(torch.ones(3, 2, dtype=F64), torch.zeros(2, dtype=F64))
    assert rls.threshold == pytest.approx(-2 * math.log(0.01), rel=1e-12)


def test_batched_problems_equal_separate_ones_and_invalid_ones_keep_their_state(features):
    _, _, y = _switch(features)
    cfg = RLSConfig(forgetting=0.97, detect_changes=True)
    G3 = torch.stack([features[:120], features[100:220], features[280:400]], 1)  # (T, 3, k, D)
    y3 = torch.stack([y[:120], y[100:220], y[280:400]], 1)
    valid = torch.ones(120, 3, dtype=torch.bool)
    valid[50:60, 1] = False
    batched = RecursiveLeastSquares.from_prior(torch.zeros(3, 6, dtype=F64), 1e-3, cfg)
    for t in range(120):
        if t == 50:
            held = batched.alpha[1].clone(), batched.covariance[1].clone()
        batched.update(G3[t], y3[t], valid[t])
        if t == 59:
            assert torch.equal(batched.alpha[1], held[0]) and torch.equal(batched.covariance[1], held[1])
    for p in range(3):
        single = RecursiveLeastSquares.from_prior(torch.zeros(6, dtype=F64), 1e-3, cfg)
        for t in range(120):
            single.update(G3[t, p], y3[t, p], valid[t, p])
        torch.testing.assert_close(batched.alpha[p], single.alpha, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(batched.covariance[p], single.covariance, rtol=1e-10, atol=1e-12)
        assert int(batched.changes[p]) == int(single.changes)


def _spd_run(dtype, updates, problems=3, k=12, seed=0):
    """Updates with persistent excitation broken by stretches of none (the vehicle standing: G = 0)."""
    g = torch.Generator().manual_seed(seed)
    truth = torch.randn(problems, k, generator=g, dtype=F64)
    cfg = RLSConfig(forgetting=0.98, detect_changes=True)
    rls = RecursiveLeastSquares.from_prior(torch.zeros(problems, k, dtype=dtype), 1e-3, cfg, dtype)
    chunk = 1000
    for start in range(0, updates, chunk):
        G = torch.randn(chunk, problems, k, 6, generator=g, dtype=F64)
        G *= torch.rand(chunk, problems, 1, 1, generator=g, dtype=F64) * 3  # excitation varies 0..3
        if (start // chunk) % 3 == 1:
            G[200:600] = 0.0  # 40 s standing still: forgetting winds the covariance up to the cap
        y = torch.einsum("tpkd,pk->tpd", G, truth) + 0.05 * torch.randn(chunk, problems, 6, generator=g,
                                                                         dtype=F64)
        for t in range(min(chunk, updates - start)):
            rls.update(G[t].to(dtype), y[t].to(dtype))
    return rls, truth, k / (cfg.prior_count * 1e-3)


def _assert_spd_and_finite(rls, truth, max_trace, alpha_tol):
    S = rls.sqrt_covariance.double()
    assert torch.isfinite(S).all() and torch.isfinite(rls.alpha).all()
    eig = torch.linalg.eigvalsh(S @ S.mT)
    assert (eig > 0).all() and (eig.sum(-1) <= max_trace * (1 + 1e-4)).all()
    assert (rls.alpha.double() - truth).abs().max() < alpha_tol  # still estimating, not just finite


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_covariance_stays_spd_and_finite(dtype):
    rls, truth, cap = _spd_run(dtype, 3000)
    _assert_spd_and_finite(rls, truth, cap, 0.05)


@pytest.mark.slow
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_covariance_stays_spd_and_finite_over_100k_updates(dtype):
    rls, truth, cap = _spd_run(dtype, 100_000)
    _assert_spd_and_finite(rls, truth, cap, 0.05)


def test_adapter_skips_non_finite_transitions_and_refuses_a_fixed_model(model6, drive, stats):
    adapter = RLSAdapter(model6, RLSConfig(forgetting=0.99))
    torch.testing.assert_close(adapter.predictor.alpha, model6.alpha_prior)
    bad = drive.embedding[0, 0].clone()
    bad[3] = float("inf")
    assert not adapter.observe(drive.pose[0, 0], drive.control[0, 0], bad, drive.next_pose[0, 0])
    assert adapter.skipped == 1
    torch.testing.assert_close(adapter.predictor.alpha, model6.alpha_prior)
    batched = RLSAdapter(model6, RLSConfig(), examples=Transitions(*(t[:, :20] for t in (
        drive.pose, drive.control, drive.embedding, drive.next_pose))))
    pose = drive.pose[:, 20].clone()
    pose[1, 0] = float("nan")
    before = batched.rls.alpha.clone()
    assert batched.observe(pose, drive.control[:, 20], drive.embedding[:, 20], drive.next_pose[:, 20])
    assert batched.skipped == 1 and torch.equal(batched.rls.alpha[1], before[1])
    assert not torch.equal(batched.rls.alpha[0], before[0]) and batched.predictor.alpha.shape == (2, 6)
    with pytest.raises(ConfigError):
        RLSAdapter(VA(VAConfig(k=2, hidden=8, embed_hidden=8, adaptive=False), stats))


def test_config_validation():
    for bad in ({"forgetting": 0.0}, {"forgetting": 1.5}, {"prior_samples": 0}, {"change_p": 1.0},
                {"change_count": 0}, {"noise_forgetting": 1.0}, {"warmup": 0}):
        with pytest.raises(ConfigError):
            RLSConfig(**bad)
    assert RLSConfig(forgetting=0.95).prior_count == pytest.approx(20.0)
    assert RLSConfig(forgetting=1.0).prior_count == 281


@pytest.mark.parametrize("towards_prior", [False, True])
def test_rls_starts_from_the_tuned_ridge_and_centre(stats, drive, towards_prior):
    """RLS (f = 1) on a tuned view continues the tuned VA* solve: buffer A with ridge lambda (towards the prior
    coefficients when tuned so), then B, equals the batch ridge solve on A + B with A's ridge term (numpy lstsq
    on the augmented system as the oracle)."""
    lam = 0.37
    torch.manual_seed(3)
    model = VA(VAConfig(k=6, hidden=16, embed_hidden=16), stats)
    tuned = model.with_adaptation(VAAdaptation(ridge=lam, centre="prior" if towards_prior else "zero"))
    with torch.no_grad():
        tuned.alpha_prior.copy_(torch.linspace(0.5, -0.25, 6))
    A = Transitions(*(t[1, :60] for t in (drive.pose, drive.control, drive.embedding, drive.next_pose)))
    B = Transitions(*(t[1, 60:100] for t in (drive.pose, drive.control, drive.embedding, drive.next_pose)))
    adapter = RLSAdapter(tuned, RLSConfig(forgetting=1.0), examples=A)
    torch.testing.assert_close(adapter.predictor.alpha, tuned.adapt(A).alpha)
    for t in range(len(B)):
        adapter.observe(B.pose[t], B.control[t], B.embedding[t], B.next_pose[t])
    with torch.no_grad():
        G = torch.cat([tuned.basis_increments(x.pose, x.control, x.embedding) for x in (A, B)]).double().numpy()
        y = torch.cat([tuned.conditioning.normalized_targets(x.pose, x.next_pose) for x in (A, B)]).double().numpy()
    centre = tuned.alpha_prior.double().numpy() if towards_prior else np.zeros(6)
    r = math.sqrt(len(A) * lam)  # sum ||y - G^T a||^2 + M lam ||a - centre||^2 as one stacked lstsq
    rows = np.concatenate([G.transpose(0, 2, 1).reshape(-1, 6), r * np.eye(6)])
    want = np.linalg.lstsq(rows, np.concatenate([y.reshape(-1), r * centre]), rcond=None)[0]
    np.testing.assert_allclose(adapter.rls.alpha.numpy(), want, rtol=0, atol=1e-6 * np.abs(want).max())
    untuned = RLSAdapter(model, RLSConfig(forgetting=1.0), examples=A)  # the training ridge differs
    assert not np.allclose(untuned.rls.alpha.numpy(), tuned.adapt(A).alpha.double().numpy(), rtol=0, atol=1e-4)


def test_rls_from_the_prior_uses_the_tuned_ridge(model6):
    lam = 0.25
    tuned = model6.with_adaptation(VAAdaptation(ridge=lam))
    cfg = RLSConfig(forgetting=1.0, prior_samples=10)
    adapter = RLSAdapter(tuned, cfg)
    k = 6
    torch.testing.assert_close(adapter.rls.covariance, torch.eye(k, dtype=F64) / (10 * lam))


@pytest.mark.parametrize("ridge,forgetting", [(None, 0.99), (0.3, 1.0)])
def test_rls_prior_information_is_n0_times_the_adaptation_ridge(model6, ridge, forgetting):
    """The prior's information is n_0 lambda I (closed form) for lambda the model's adaptation ridge, the
    mean-form one of the batch solve (None: the training ridge, 1e-3), n_0 = 1 / (1 - f), or 281 at f = 1."""
    view = model6.with_adaptation(VAAdaptation(ridge=ridge))
    lam = model6.config.ridge if ridge is None else ridge
    n0 = 281 if forgetting == 1.0 else 1 / (1 - forgetting)
    adapter = RLSAdapter(view, RLSConfig(forgetting=forgetting))
    np.testing.assert_allclose(adapter.rls.information[0], n0 * lam * np.eye(6), rtol=1e-12, atol=0)


def test_update_equals_the_forgetting_weighted_batch_solve_to_1e_10():
    """k = 12, forgetting 0.97, a prior (alpha_0, n_0 lambda I): after every transition alpha and P equal the batch
    solve of sum_t f^(n-t) ||y_t - G_t^T a||^2 + f^n n_0 lambda ||a - alpha_0||^2 (numpy) to 1e-10 relative."""
    g = np.random.default_rng(5)
    k, steps, ridge = 12, 120, 1e-3
    G, alpha0 = g.standard_normal((steps, k, 6)), g.standard_normal(k)
    y = np.einsum("tkd,k->td", G, g.standard_normal(k)) + 0.1 * g.standard_normal((steps, 6))
    cfg = RLSConfig(forgetting=0.97, prior_samples=30)
    rls = RecursiveLeastSquares.from_prior(torch.from_numpy(alpha0), ridge, cfg)
    for n in range(1, steps + 1):
        rls.update(torch.from_numpy(G[n - 1]), torch.from_numpy(y[n - 1]))
        weights = cfg.forgetting ** np.arange(n - 1, -1, -1)
        prior = cfg.forgetting ** n * 30 * ridge
        A = np.einsum("t,tid,tjd->ij", weights, G[:n], G[:n]) + prior * np.eye(k)
        want = np.linalg.solve(A, np.einsum("t,tid,td->i", weights, G[:n], y[:n]) + prior * alpha0)
        cov = np.linalg.inv(A)
        assert np.trace(cov) < k / (30 * ridge)  # the trace cap never binds: the minimiser is exact
        assert np.linalg.norm(rls.alpha.numpy() - want) <= 1e-10 * np.linalg.norm(want), n
        assert np.linalg.norm(rls.covariance.numpy() - cov) <= 1e-10 * np.linalg.norm(cov), n


def test_update_refuses_shapes_that_do_not_match_alpha():
    rls = RecursiveLeastSquares.from_prior(torch.zeros(4, dtype=F64), 1e-3, RLSConfig())
    rls.update(torch.ones(4, 6, dtype=F64), torch.zeros(6, dtype=F64))
    for G, y in ((torch.ones(5, 6, dtype=F64), torch.zeros(6, dtype=F64)),
                 (torch.ones(4, 6, dtype=F64), torch.zeros(5, dtype=F64)),
                 (torch.ones(2, 4, 6, dtype=F64), torch.zeros(2, 6, dtype=F64))):
        with pytest.raises(ValueError, match="do not match alpha"):
            rls.update(G, y)
    assert rls.updates == 1
