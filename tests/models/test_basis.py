import pytest
import torch

from vertiadaptor.models import VA, VAConfig
from vertiadaptor.models.basis import StackedMLP


def test_stacked_equals_separate_linear_mlps():
    torch.manual_seed(0)
    st = StackedMLP(5, [24, 13, 13, 6])
    nets = st.to_sequentials()
    x = torch.randn(7, 24)
    out = st(x)
    assert out.shape == (5, 7, 6)
    for i, net in enumerate(nets):
        torch.testing.assert_close(out[i], net(x), atol=1e-6, rtol=1e-5)
    xs = torch.randn(5, 7, 24)  # a different input per network
    out = st(xs)
    for i, net in enumerate(nets):
        torch.testing.assert_close(out[i], net(xs[i]), atol=1e-6, rtol=1e-5)


def test_from_independent_sequentials_round_trip():
    torch.manual_seed(1)
    nets = [torch.nn.Sequential(torch.nn.Linear(4, 9), torch.nn.ReLU(), torch.nn.Linear(9, 2)) for _ in range(3)]
    st = StackedMLP.from_sequentials(nets)
    x = torch.randn(11, 4)
    for i, net in enumerate(nets):
        torch.testing.assert_close(st(x)[i], net(x))


def test_split_first_layer_equals_full_input():
    torch.manual_seed(2)
    st = StackedMLP(4, [24, 10, 6])
    s, ctx = torch.randn(4, 8, 6), torch.randn(8, 18)
    full = st(torch.cat([s, ctx.expand(4, 8, 18)], -1))
    split = st(s, first_pre=st.first_layer_partial(ctx, 6))
    torch.testing.assert_close(split, full, atol=1e-6, rtol=1e-5)


def test_paper_sizes_and_parameter_count():
    cfg = VAConfig()
    assert cfg.hidden_dim == 313 and cfg.layer_sizes == [24, 313, 313, 313, 313, 6]
    m = VA(cfg)
    per_net = 24 * 313 + 313 + 3 * (313 * 313 + 313) + 313 * 6 + 6
    comp = 64 * 64 + 64 + 64 * 64 + 64 + 64 * 8 + 8
    assert m.num_parameters() == 24 * per_net + 2 * comp
    assert VA(VAConfig(k=4, use_semantic=False)).num_parameters() == VA.expected_num_parameters(
        VAConfig(k=4, use_semantic=False))


def test_shape_errors():
    st = StackedMLP(3, [5, 4, 2])
    with pytest.raises(ValueError):
        st(torch.randn(2, 6))
    with pytest.raises(ValueError):
        st(torch.randn(4, 2, 5))


def test_tiled_inference_equals_untiled(monkeypatch):
    torch.manual_seed(3)
    st = StackedMLP(3, [24, 10, 6])
    x, s, ctx = torch.randn(23, 24), torch.randn(3, 23, 6), torch.randn(23, 18)
    with torch.enable_grad():
        ref, ref_split = st(x).detach(), st(s, first_pre=st.first_layer_partial(ctx, 6)).detach()
    monkeypatch.setattr(st, "inference_tile", 5)
    with torch.no_grad():
        torch.testing.assert_close(st(x), ref)
        torch.testing.assert_close(st(s, first_pre=st.first_layer_partial(ctx, 6)), ref_split)


@pytest.mark.parametrize("shared", [True, False])
def test_the_in_place_inference_path_equals_the_autograd_path_and_separate_mlps(shared):
    """Without gradients the bias and ReLU run in place on the product: the same outputs as the autograd path
    (baddbmm) and as k separate nn.Sequential MLPs, in fp32 and under bf16 autocast (there within bf16's
    rounding of the same sums), and the inputs are left untouched."""
    torch.manual_seed(4)
    st = StackedMLP(4, [24, 32, 32, 6])
    nets = st.to_sequentials()
    x = torch.randn(9, 24) if shared else torch.randn(4, 9, 24)
    before = x.clone()
    with torch.enable_grad():
        autograd = st(x).detach()
    with torch.no_grad():
        inference = st(x)
        separate = torch.stack([net(x if shared else x[i]) for i, net in enumerate(nets)])
        with torch.autocast("cpu", dtype=torch.bfloat16):
            bf16 = st(x)
    assert torch.equal(x, before)
    torch.testing.assert_close(inference, autograd, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(inference, separate, atol=1e-6, rtol=1e-5)
    assert bf16.dtype == torch.bfloat16
    torch.testing.assert_close(bf16.float(), inference, atol=0.05, rtol=0.05)
