import dataclasses
import math

import numpy as np
import pytest
import torch

from vertiadaptor.dataset import NonFiniteDataError, Transitions
from vertiadaptor.errors import ConfigError, DegenerateDataError, VertiAdaptorError
from vertiadaptor.frames import compose_body_delta
from vertiadaptor.models import VA, FineTuneAdaptation, VAAdaptation, VAConfig
from vertiadaptor.models.adaptation.least_squares import (GramAccumulator, ridge_coefficients, solve_ridge,
                                                          solve_ridge_columns, windowed_solutions)
from vertiadaptor.models.predictor import adapting_view


def _problem(M=37, k=5, D=6, seed=0, lead=()):
    g = torch.Generator().manual_seed(seed)
    G = torch.randn(*lead, M, k, D, generator=g, dtype=torch.float64)
    y = torch.randn(*lead, M, D, generator=g, dtype=torch.float64)
    return G, y


@pytest.mark.parametrize("ridge", [1e-3, 0.5])
def test_matches_lstsq_on_augmented_system(ridge):
    G, y = _problem()
    M, k, D = G.shape
    # mean over samples: every residual row is scaled by 1/sqrt(M); ridge rows sqrt(lambda) I
    A = G.permute(0, 2, 1).reshape(M * D, k) / math.sqrt(M)
    b = y.reshape(M * D) / math.sqrt(M)
    A_aug = torch.cat([A, math.sqrt(ridge) * torch.eye(k, dtype=A.dtype)])
    b_aug = torch.cat([b, torch.zeros(k, dtype=b.dtype)])
    expect = torch.linalg.lstsq(A_aug, b_aug[:, None]).solution[:, 0]
    got = ridge_coefficients(G, y, ridge)
    torch.testing.assert_close(got, expect, atol=1e-5, rtol=0)
    assert (got - expect).abs().max() < 1e-10  # float64: far tighter than the required 1e-5


def test_batched_problems_are_independent():
    G, y = _problem(lead=(3,))
    got = ridge_coefficients(G, y, 1e-3)
    for f in range(3):
        torch.testing.assert_close(got[f], ridge_coefficients(G[f], y[f], 1e-3))


@pytest.mark.parametrize("chunk", [1, 7, 36, 256])
def test_minibatch_accumulation_equals_one_shot(chunk):
    G, y = _problem(M=300)
    torch.testing.assert_close(ridge_coefficients(G, y, 1e-3, batch_size=chunk),
                               ridge_coefficients(G, y, 1e-3, batch_size=None), atol=1e-12, rtol=0)


def test_recovers_coefficients_when_target_is_in_span():
    G, _ = _problem(M=50, k=6)
    alpha = torch.tensor([0.5, -1.0, 2.0, 0.0, 0.3, -0.7], dtype=torch.float64)
    y = torch.einsum("mkd,k->md", G, alpha)
    torch.testing.assert_close(ridge_coefficients(G, y, 1e-12), alpha, atol=1e-8, rtol=0)
    # the paper's ridge biases alpha by O(lambda / eigenvalue): still close
    torch.testing.assert_close(ridge_coefficients(G, y, 1e-3), alpha, atol=1e-2, rtol=0)


def test_va_adaptation_recovers_a_model_in_its_span(stats, batch):
    torch.manual_seed(1)
    model = VA(VAConfig(k=4, hidden=16, embed_hidden=16, ridge=1e-9), stats).double()
    ex = batch.transitions()
    pose, u, e = ex.pose[0].double(), ex.control[0].double(), ex.embedding[0].double()
    alpha = torch.tensor([0.9, -0.4, 1.3, 0.2], dtype=torch.float64)
    with torch.no_grad():
        nxt = compose_body_delta(pose, model.predict_delta(pose, u, e, alpha))
    adapted = model.adapt(Transitions(pose, u, e, nxt), batch_size=7)
    torch.testing.assert_close(adapted.alpha, alpha, atol=1e-6, rtol=0)
    torch.testing.assert_close(adapted.predict(pose, u, e), nxt, atol=1e-9, rtol=0)


def test_gradient_flows_through_the_solve():
    G, y = _problem(M=6, k=3, D=2)
    G.requires_grad_(True)
    y.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda G, y: ridge_coefficients(G, y, 1e-2, batch_size=4), (G, y))


def test_gradient_through_va_coefficients(stats, batch):
    torch.manual_seed(2)
    model = VA(VAConfig(k=3, hidden=6, embed_hidden=4), stats).double()
    ex = batch.transitions()
    pose, u, nxt = ex.pose[0, :5].double(), ex.control[0, :5].double(), ex.next_pose[0, :5].double()
    emb = ex.embedding[0, :5].double()
    # through RK4 (roll/pitch enter the ODE state), the controls and the targets
    assert torch.autograd.gradcheck(
        lambda p, c, n: model.coefficients(Transitions(p, c, emb, n), batch_size=2),
        (pose.clone().requires_grad_(True), u.clone().requires_grad_(True), nxt.clone().requires_grad_(True)),
        atol=1e-6)
    # and every weight (bases and embedding compressors) receives a gradient
    model.coefficients(Transitions(pose, u, emb, nxt)).sum().backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0
               for p in model.parameters())


def test_degenerate_buffers(small_model, batch):
    ex = batch.transitions()
    one = ex.slice(slice(0, 1))
    one = Transitions(one.pose[0], one.control[0], one.embedding[0], one.next_pose[0])
    a1 = small_model.adapt(one)  # a single sample
    assert torch.isfinite(a1.alpha).all()
    same = Transitions(*(t.expand(50, -1) for t in (one.pose, one.control, one.embedding, one.next_pose)))
    a50 = small_model.adapt(same)  # all-identical samples: rank-1 Gram, ridge keeps it PD
    assert torch.isfinite(a50.alpha).all()
    torch.testing.assert_close(a50.alpha, a1.alpha, atol=1e-5, rtol=1e-4)  # same mean inner products


def test_non_finite_examples_raise_value_error(small_model, batch):
    ex = batch.transitions()
    emb = ex.embedding.clone()
    emb[1, 3, 7] = float("nan")
    with pytest.raises(ValueError, match="embedding"):
        small_model.adapt(Transitions(ex.pose, ex.control, emb, ex.next_pose))
    with pytest.raises(NonFiniteDataError, match="next_pose"):
        nxt = ex.next_pose.clone()
        nxt[0, 0, 0] = float("inf")
        small_model.adapt(Transitions(ex.pose, ex.control, ex.embedding, nxt))
    with pytest.raises(DegenerateDataError, match="at least one"):
        small_model.adapt(ex.slice(slice(0, 0)))


def test_singular_without_ridge_is_an_error_not_nan():
    G = torch.zeros(4, 3, 6, dtype=torch.float64)
    with pytest.raises(DegenerateDataError, match="positive definite.*larger ridge"):
        solve_ridge(torch.zeros(3, 3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64), 0.0)
    acc = GramAccumulator()
    acc.add(G, torch.zeros(4, 6, dtype=torch.float64))
    assert torch.equal(acc.solve(1e-3), torch.zeros(3, dtype=torch.float64))


def _ill_conditioned(M: int, k: int = 8, D: int = 6, seed: int = 0):
    """float32 G ``(M, k, D)`` whose k bases are nearly collinear (a shared offset and a shared
    per-sample part, plus 1% of independent noise): cond(<G, G> + 1e-3 I) ~ 3e5; y in their span
    (plus noise)."""
    g = torch.Generator().manual_seed(seed)
    shared = torch.randn(M, 1, D, generator=g, dtype=torch.float64)
    G = 3.0 + shared + 1e-2 * torch.randn(M, k, D, generator=g, dtype=torch.float64)
    alpha = torch.randn(k, generator=g, dtype=torch.float64)
    y = torch.einsum("mkd,k->md", G, alpha) + 1e-3 * torch.randn(M, D, generator=g, dtype=torch.float64)
    return G.float(), y.float()


def _fp64_oracle(G: torch.Tensor, y: torch.Tensor, ridge: float) -> torch.Tensor:
    """The ridge solution of the float32 data, computed entirely in float64 (LU solve, no chunks)."""
    Gd, yd, M, k = G.double(), y.double(), G.shape[-3], G.shape[-2]
    A = torch.einsum("mid,mjd->ij", Gd, Gd) / M + ridge * torch.eye(k, dtype=torch.float64)
    return torch.linalg.solve(A, torch.einsum("mid,md->i", Gd, yd) / M)


def test_float64_accumulation_keeps_the_digits_float32_loses():
    G, y = _ill_conditioned(M=20000)
    ridge, M, k = 1e-3, G.shape[0], G.shape[1]
    oracle = _fp64_oracle(G, y, ridge)
    # what float32 accumulation and solve give (chunks of 256, as the model does)
    gram, cross = torch.zeros(k, k), torch.zeros(k)
    for s in range(0, M, 256):
        gram += torch.einsum("mid,mjd->ij", G[s:s + 256], G[s:s + 256])
        cross += torch.einsum("mid,md->i", G[s:s + 256], y[s:s + 256])
    chol = torch.linalg.cholesky(gram / M + ridge * torch.eye(k))
    fp32 = torch.cholesky_solve((cross / M)[:, None], chol)[:, 0]
    assert (fp32.double() - oracle).abs().max() > 1e-3  # visibly wrong in float32
    got = ridge_coefficients(G, y, ridge, batch_size=256)
    assert got.dtype == torch.float32  # alpha in the dtype of the inputs
    assert (got.double() - oracle).abs().max() < 1e-6  # float32 rounding of the float64 answer
    acc = GramAccumulator()
    acc.add(G, y)
    assert acc.gram.dtype == acc.cross.dtype == torch.float64
    # solve_ridge alone also factorises in float64 and answers in its inputs' dtype
    alpha = solve_ridge((acc.gram / M).float(), (acc.cross / M).float(), ridge)
    assert alpha.dtype == torch.float32


def test_float32_inputs_stay_differentiable_through_the_float64_solve():
    G, y = _ill_conditioned(M=40, k=4, D=3, seed=1)
    G.requires_grad_(True)
    y.requires_grad_(True)
    alpha = ridge_coefficients(G, y, 1e-2, batch_size=16)
    w = torch.arange(1.0, 5.0)
    (alpha * w).sum().backward()
    assert G.grad.dtype == torch.float32 and y.grad.dtype == torch.float32
    # the same gradient in float64 end to end
    G64, y64 = G.detach().double().requires_grad_(True), y.detach().double().requires_grad_(True)
    (ridge_coefficients(G64, y64, 1e-2, batch_size=16) * w.double()).sum().backward()
    torch.testing.assert_close(G.grad.double(), G64.grad, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(y.grad.double(), y64.grad, atol=1e-4, rtol=1e-4)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_float64_accumulation_on_cuda():
    G, y = _ill_conditioned(M=4096)
    oracle = _fp64_oracle(G, y, 1e-3)
    acc = GramAccumulator()
    for s in range(0, 4096, 256):
        acc.add(G[s:s + 256].cuda(), y[s:s + 256].cuda())
    assert acc.gram.device.type == "cuda" and acc.gram.dtype == torch.float64
    alpha = acc.solve(1e-3)
    assert alpha.device.type == "cuda" and alpha.dtype == torch.float32
    assert (alpha.double().cpu() - oracle).abs().max() < 1e-6
    with torch.autocast("cuda", dtype=torch.bfloat16):  # autocast never lowers float64 sums
        assert (ridge_coefficients(G.cuda(), y.cuda(), 1e-3).double().cpu() - oracle).abs().max() < 1e-6


@pytest.mark.parametrize("ridge", [1e-3, 0.5, 50.0])
def test_ridge_towards_a_center_matches_lstsq_on_the_shifted_augmented_system(ridge):
    G, y = _problem()
    M, k, D = G.shape
    center = torch.linspace(-1.0, 2.0, k, dtype=torch.float64)
    A = G.permute(0, 2, 1).reshape(M * D, k) / math.sqrt(M)
    b = y.reshape(M * D) / math.sqrt(M)
    A_aug = torch.cat([A, math.sqrt(ridge) * torch.eye(k, dtype=A.dtype)])
    b_aug = torch.cat([b, math.sqrt(ridge) * center])  # ridge rows pull alpha towards center
    expect = torch.linalg.lstsq(A_aug, b_aug[:, None]).solution[:, 0]
    acc = GramAccumulator()
    acc.add(G, y)
    torch.testing.assert_close(acc.solve(ridge, center), expect, atol=1e-10, rtol=0)


def test_va_adapting_towards_its_prior_shares_weights_and_tends_to_the_prior(small_model, batch):
    ex = batch.transitions()
    ex = Transitions(ex.pose[0], ex.control[0], ex.embedding[0], ex.next_pose[0])
    with torch.no_grad():
        small_model.alpha_prior.copy_(torch.linspace(0.1, 0.9, small_model.config.k))
    paper = small_model.adapt(ex).alpha
    same = small_model.with_adaptation(VAAdaptation(ridge=None))
    torch.testing.assert_close(same.adapt(ex).alpha, paper)
    assert same.basis is small_model.basis and same.alpha_prior is small_model.alpha_prior
    strong = small_model.with_adaptation(VAAdaptation(centre="prior", ridge=1e8))
    torch.testing.assert_close(strong.adapt(ex).alpha, small_model.alpha_prior, atol=1e-5, rtol=0)
    weak = small_model.with_adaptation(VAAdaptation(centre="prior"))
    torch.testing.assert_close(weak.adapt(ex).alpha, paper, atol=5e-2, rtol=0)  # lambda 1e-3: barely pulled
    assert strong.config == dataclasses.replace(small_model.config, adaptation=VAAdaptation(centre="prior", ridge=1e8))


def test_with_adaptation_changes_the_adaptation_field_only(small_model):
    with pytest.raises(ConfigError, match="adaptation settings only, not k"):
        adapting_view(small_model, dataclasses.replace(small_model.config, k=small_model.config.k + 1))
    with pytest.raises(ConfigError, match="adaptation must be a VAAdaptation, got FineTuneAdaptation"):
        small_model.with_adaptation(FineTuneAdaptation())
    assert small_model.config.adaptation == VAAdaptation()  # the model itself is unchanged


def test_the_adaptation_ridge_is_the_training_ridge_unless_set():
    assert VAConfig(ridge=0.25).adaptation_ridge == 0.25
    assert VAConfig(ridge=0.25, adaptation=VAAdaptation(ridge=4.0)).adaptation_ridge == 4.0
    assert VAConfig(ridge=0.25, adaptation=VAAdaptation(ridge=0.0)).adaptation_ridge == 0.0
    for bad, field in (({"ridge": -1.0}, "adaptation.ridge"), ({"ridge": float("nan")}, "adaptation.ridge"),
                       ({"centre": "one"}, "adaptation.centre"), ({"rule": "gcv"}, "adaptation.rule")):
        with pytest.raises(ConfigError, match=field) as caught:
            VAAdaptation(**bad)
        assert caught.value.field == field


def test_a_degenerate_gram_is_a_user_error_naming_the_cause_and_the_remedy(stats, batch):
    """Constant examples with a zero ridge leave <G, G> of k = 8 bases with rank <= D = 6: DegenerateDataError
    (a VertiAdaptorError, so the CLI prints one ``error:`` line), never a NaN or a bare ValueError."""
    assert issubclass(DegenerateDataError, VertiAdaptorError) and not issubclass(DegenerateDataError, ValueError)
    torch.manual_seed(0)
    model = VA(VAConfig(k=8, hidden=16, embed_hidden=8, adaptation=VAAdaptation(ridge=0.0)), stats)
    one = batch.transitions().slice(slice(0, 1))
    same = Transitions(*(t[0].expand(40, -1) for t in (one.pose, one.control, one.embedding, one.next_pose)))
    assert torch.isfinite(model.with_adaptation(VAAdaptation()).adapt(same).alpha).all()
    zero = model
    with pytest.raises(DegenerateDataError, match="singular.*more.*adaptation data or a larger ridge"):
        zero.adapt(same)
    G = torch.ones(10, 3, 6, dtype=torch.float64)  # three identical bases
    acc = GramAccumulator()
    acc.add(G, torch.ones(10, 6, dtype=torch.float64))
    with pytest.raises(DegenerateDataError, match="singular"):
        acc.solve(0.0)
    gram = torch.full((3, 3), float("nan"), dtype=torch.float64)
    with pytest.raises(DegenerateDataError, match="non-finite"):
        solve_ridge(gram, torch.zeros(3, dtype=torch.float64), 1e-3)
    with pytest.raises(DegenerateDataError, match="at least one sample"):
        GramAccumulator().solve(1e-3)


def test_solve_ridge_columns_is_the_augmented_least_squares_per_column():
    """Oracle: numpy lstsq on ``[F; sqrt(M lam) I] W = [Y; sqrt(M lam) W0]``."""
    g = torch.Generator().manual_seed(4)
    M, d, o, lam = 30, 7, 4, 0.2
    F = torch.randn(M, d, generator=g, dtype=torch.float64)
    Y = torch.randn(M, o, generator=g, dtype=torch.float64)
    W0 = torch.randn(d, o, generator=g, dtype=torch.float64)
    r = math.sqrt(M * lam)
    want = np.linalg.lstsq(np.concatenate([F.numpy(), r * np.eye(d)]), np.concatenate([Y.numpy(), r * W0.numpy()]),
                           rcond=None)[0]
    got = solve_ridge_columns(F.T @ F / M, F.T @ Y / M, lam, W0)
    np.testing.assert_allclose(got.numpy(), want, rtol=0, atol=1e-10 * np.abs(want).max())
    one = solve_ridge(F.T @ F / M, (F.T @ Y / M)[:, 1], lam, W0[:, 1])
    np.testing.assert_allclose(one.numpy(), want[:, 1], rtol=0, atol=1e-10 * np.abs(want).max())


@pytest.mark.parametrize("centred", [False, True])
def test_windowed_solutions_equal_each_windows_own_solve(centred):
    """Running-sum differences give every window the accumulator's solve on that window alone (float64)."""
    G, y = _problem(M=40)
    center = torch.linspace(-1, 1, G.shape[1], dtype=torch.float64) if centred else None
    windows = [(0, 40), (3, 10), (5, 6), (20, 40), (3, 10), (39, 40)]
    got = windowed_solutions(G, y, torch.tensor(windows), 0.05, center)
    for (lo, hi), alpha in zip(windows, got):
        acc = GramAccumulator()
        acc.add(G[lo:hi], y[lo:hi])
        torch.testing.assert_close(alpha, acc.solve(0.05, center), rtol=1e-10, atol=1e-12)
    for bad in ([(3, 3)], [(-1, 4)], [(0, 41)]):
        with pytest.raises(ValueError, match="0 <= lo < hi <= 40"):
            windowed_solutions(G, y, torch.tensor(bad), 0.05)
