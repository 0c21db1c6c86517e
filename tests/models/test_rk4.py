import math

import torch
from torchdiffeq import odeint

from vertiadaptor.models import VA, VAConfig
from vertiadaptor.models.rk4 import rk4_increment, rk4_integrate

A = torch.tensor([[-0.3, 2.0], [-2.0, -0.3]], dtype=torch.float64)
Y0 = torch.tensor([1.0, 0.5], dtype=torch.float64)


def _exact(t):
    return torch.linalg.matrix_exp(A * t) @ Y0


def test_fourth_order_on_linear_ode():
    f = lambda y: A @ y  # noqa: E731
    errs = []
    for dt in (0.2, 0.1, 0.05):
        n = round(2.0 / dt)
        errs.append(float((rk4_integrate(f, Y0, dt, n)[-1] - _exact(2.0)).norm()))
    r1, r2 = errs[0] / errs[1], errs[1] / errs[2]
    assert 14.0 < r1 < 18.5 and 14.0 < r2 < 18.5, (errs, r1, r2)


def test_matches_torchdiffeq_rk4():
    # torchdiffeq's 'rk4' is the 3/8 rule: identical to classic RK4 on linear autonomous ODEs
    t = torch.linspace(0, 1.0, 11, dtype=torch.float64)
    ref = odeint(lambda t, y: A @ y, Y0, t, method="rk4")
    ours = rk4_integrate(lambda y: A @ y, Y0, 0.1, 10)
    torch.testing.assert_close(ours, ref, atol=1e-13, rtol=0)
    # nonlinear: both are 4th order, they agree to O(dt^5) per step and both approach the exact solution
    f = lambda y: torch.stack([y[1], -torch.sin(y[0]) - 0.1 * y[1]])  # noqa: E731
    y0 = torch.tensor([1.0, 0.0], dtype=torch.float64)
    ref = odeint(lambda t, y: f(y), y0, torch.tensor([0.0, 0.1], dtype=torch.float64), method="rk4")[-1]
    fine = odeint(lambda t, y: f(y), y0, torch.tensor([0.0, 0.1], dtype=torch.float64), method="dopri5",
                  rtol=1e-12, atol=1e-12)[-1]
    ours = y0 + rk4_increment(f, y0, 0.1)
    assert (ours - ref).abs().max() < 1e-6
    assert (ours - fine).abs().max() < 1e-6


def test_va_increment_is_rk4_of_each_basis_separately(stats, batch):
    """Oracle: per basis and per sample, classic RK4 on the separate nn.Sequential network."""
    torch.manual_seed(4)
    model = VA(VAConfig(k=3, hidden=8, embed_hidden=8), stats).double()
    ex = batch.transitions()
    pose, u, e = ex.pose[0, :4].double(), ex.control[0, :4].double(), ex.embedding[0, :4].double()
    with torch.no_grad():
        G = model.basis_increments(pose, u, e) * model.delta_scale  # (4, k, 6) physical
        ctx = model.conditioning.held_inputs(u, e)
        nets = model.basis.to_sequentials()
        scale = model.delta_scale / 0.1
        for m in range(4):
            s0 = torch.zeros(6, dtype=torch.float64)
            s0[3:5] = pose[m, 3:5]
            for i, net in enumerate(nets):
                f = lambda s, i=i, m=m: net(torch.cat([s, ctx[m]])) * scale  # noqa: E731
                k1 = f(s0); k2 = f(s0 + 0.05 * k1); k3 = f(s0 + 0.05 * k2); k4 = f(s0 + 0.1 * k3)  # noqa: E702
                expect = 0.1 / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
                torch.testing.assert_close(G[m, i], expect, atol=1e-12, rtol=1e-10)
                ref = odeint(lambda t, s: f(s), s0, torch.tensor([0.0, 0.1], dtype=torch.float64),
                             method="rk4")[-1] - s0
                assert (G[m, i] - ref).abs().max() < 1e-3 * max(1.0, float(ref.abs().max()))
    assert math.isclose(float(model.config.dt_s), 0.1)
