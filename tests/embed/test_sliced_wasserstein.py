import ot
import pytest
import torch

from vertiadaptor.embed.sliced_wasserstein import random_projections, sliced_wasserstein, wasserstein_1d


def _samples(n, m, d, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, d, generator=g, dtype=torch.float64), 0.5 + 2 * torch.rand(m, d, generator=g,
                                                                                     dtype=torch.float64)


@pytest.mark.parametrize("n,m", [(50, 50), (37, 61)])
@pytest.mark.parametrize("p", [1.0, 2.0])
def test_agrees_with_pot_on_fixed_projections(n, m, p):
    x, y = _samples(n, m, 5)
    proj = random_projections(5, 40, torch.Generator().manual_seed(1), dtype=torch.float64)
    ours = float(sliced_wasserstein(x, y, projections=proj, p=p))
    # POT returns SW_p = (mean_l W_p^p)^(1/p); ours is SW_p^p
    pot = ot.sliced.sliced_wasserstein_distance(x.numpy(), y.numpy(), projections=proj.numpy(), p=p)
    assert ours == pytest.approx(float(pot) ** p, rel=1e-9)


def test_one_dimensional_w2_known_value():
    # W_2^2 between uniform on {0, 1} and on {0, 1, 2, 3}: quantiles 0,0,1,1 vs 0,1,2,3 -> (0+1+1+4)/4
    u = torch.tensor([[0.0], [1.0]])
    v = torch.tensor([[0.0], [1.0], [2.0], [3.0]])
    assert float(wasserstein_1d(u, v)) == pytest.approx(1.5)
    assert float(wasserstein_1d(v, u)) == pytest.approx(1.5)


def test_zero_for_identical_samples_and_shift_closed_form():
    g = torch.Generator().manual_seed(3)
    x = torch.randn(200, 8, generator=g, dtype=torch.float64)
    proj = random_projections(8, 64, g, dtype=torch.float64)
    assert float(sliced_wasserstein(x, x.clone(), projections=proj)) == 0.0
    assert float(sliced_wasserstein(x, x[torch.randperm(200, generator=g)], projections=proj)) < 1e-24
    for d in (0.1, 0.5, 2.0):
        # shift d along every axis: every projected sample moves by d * sum(theta), so
        # SW_2^2 = d^2 * mean_l (1 . theta_l)^2 exactly, and d^2 in expectation over the sphere
        exact = d ** 2 * float((proj.sum(0) ** 2).mean())
        assert float(sliced_wasserstein(x, x + d, projections=proj)) == pytest.approx(exact, rel=1e-10)
    many = random_projections(8, 20000, torch.Generator().manual_seed(4), dtype=torch.float64)
    assert float(sliced_wasserstein(x, x + 0.5, projections=many)) == pytest.approx(0.25, rel=0.05)
    sw = [float(sliced_wasserstein(x, x + d, projections=proj)) for d in (0.0, 0.1, 0.2, 0.4)]
    assert sw == sorted(sw) and sw[0] == 0.0


def test_prior_samples_close_and_differentiable():
    g = torch.Generator().manual_seed(0)
    z = torch.randn(512, 16, generator=g, requires_grad=True)
    prior = torch.randn(512, 16, generator=g)
    sw = sliced_wasserstein(z, prior, num_projections=64, generator=g)
    far = sliced_wasserstein(z.detach() * 3 + 1, prior, num_projections=64, generator=g)
    assert float(sw.detach()) < 0.02 < float(far)
    sw.backward()
    assert z.grad is not None and torch.isfinite(z.grad).all() and z.grad.abs().sum() > 0


def test_unit_projections_and_shape_errors():
    proj = random_projections(7, 11, torch.Generator().manual_seed(0))
    assert proj.shape == (7, 11) and torch.allclose(proj.norm(dim=0), torch.ones(11))
    with pytest.raises(ValueError):
        sliced_wasserstein(torch.zeros(4, 3), torch.zeros(4, 2))
    with pytest.raises(ValueError):
        sliced_wasserstein(torch.zeros(4, 3), torch.zeros(4, 3), projections=torch.ones(2, 5))
