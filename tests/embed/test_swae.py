import pytest
import torch

from vertiadaptor.dataset.patches import PatchConfig
from vertiadaptor.devices import has_fast_bf16
from vertiadaptor.embed.swae import SWAE, SWAEConfig, centre_height, checkpoint_hash, load_swae, save_swae
from vertiadaptor.embed.training import SWAETrainConfig, swae_metrics, train_on_batches
from vertiadaptor.errors import InputError

S = 32
EMULATED_BF16 = pytest.mark.slow if not has_fast_bf16(torch.device("cpu")) else ()
"""bf16 training on a CPU without bf16 hardware (emulated, about 4x the fp32 time) runs with the slow tests"""


def planes(n: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Elevation patches (n, S, S) in metres: class 0 slopes up forward (along columns),
    class 1 slopes up to the left (along rows); slope magnitude 0.1..0.4, offset random."""
    off = (torch.arange(S) - (S - 1) / 2) * 0.1
    label = torch.randint(0, 2, (n,), generator=g)
    mag = 0.1 + 0.3 * torch.rand(n, generator=g)
    other = 0.05 * (2 * torch.rand(n, generator=g) - 1)
    a = torch.where(label == 0, mag, other)  # forward slope (m/m)
    b = torch.where(label == 0, other, mag)  # left slope
    z = a[:, None, None] * off[None, None, :] + b[:, None, None] * off[None, :, None]
    return z + torch.randn(n, 1, 1, generator=g), label


def colours(n: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """RGB uint8 patches (n, S, S, 3): class 0 sandy, class 1 grassy, brightness and pixel noise."""
    label = torch.randint(0, 2, (n,), generator=g)
    base = torch.tensor([[200.0, 170.0, 110.0], [60.0, 150.0, 60.0]])[label]
    bright = 0.8 + 0.4 * torch.rand(n, 1, 1, 1, generator=g)
    img = base[:, None, None, :] * bright + 12 * torch.randn(n, S, S, 3, generator=g)
    return img.clamp(0, 255).round().to(torch.uint8), label


def linear_probe_accuracy(z: torch.Tensor, y: torch.Tensor) -> float:
    """Least-squares classifier (targets +-1, with bias) fit on half, scored on the other half."""
    n = len(z) // 2
    a = torch.cat([z, torch.ones(len(z), 1)], 1).double()
    t = (2.0 * y - 1).double()[:, None]
    w = torch.linalg.lstsq(a[:n], t[:n], rcond=None).solution
    return float(((a[n:] @ w).squeeze(1) > 0).eq(y[n:].bool()).double().mean())


@pytest.mark.parametrize("modality,make,precision", [("elevation", planes, "fp32"), ("semantic", colours, "fp32"),
                                                      pytest.param("semantic", colours, "bf16", marks=EMULATED_BF16)])
def test_small_swae_learns_synthetic_patches(modality, make, precision, tmp_path):
    cfg = SWAETrainConfig(swae=SWAEConfig(modality, PatchConfig(size=S), channels=(16, 32)), steps=300, batch_size=64,
                          lr=3e-3, num_projections=64, precision=precision, device="cpu", tensorboard=False)
    scale = 0.5 if modality == "elevation" else 1.0
    model = SWAE(cfg.model_config(scale), seed=0).to(memory_format=torch.channels_last)
    untrained = SWAE(cfg.model_config(scale), seed=0)
    val_raw, val_y = make(512, torch.Generator().manual_seed(99))
    val_x = model.preprocess(val_raw)

    def sample(step):
        return model.preprocess(make(cfg.batch_size, torch.Generator().manual_seed(step))[0])

    before = swae_metrics(untrained, val_x)
    result = train_on_batches(model, sample, cfg, tmp_path, val_x=val_x)
    after = result["val"]
    assert result["precision"] == precision
    # reconstruction clearly better than predicting the mean patch (recon_rel = MSE / MSE(mean patch))
    assert after["recon_rel"] < 0.25 < before["recon_rel"], (before, after)
    z = model.encode_patches(val_raw)
    assert z.shape == (512, 64) and torch.isfinite(z).all()
    acc = linear_probe_accuracy(z, val_y)
    assert acc > 0.9, acc
    # codes roughly follow the N(0, I) prior (SW term small compared to a unit shift)
    assert after["sw"] < 0.5


@pytest.mark.parametrize("size", [16, 32, 64, 128])
@pytest.mark.parametrize("modality", ["elevation", "semantic"])
def test_shapes_for_patch_sizes(size, modality):
    m = SWAE(SWAEConfig(modality=modality, patch=PatchConfig(size=size)))
    raw = torch.rand(3, size, size) if modality == "elevation" else torch.randint(0, 256, (3, size, size, 3),
                                                                                   dtype=torch.uint8)
    x = m.preprocess(raw)
    assert x.shape == (3, 1 if modality == "elevation" else 3, size, size)
    rec, z = m(x)
    assert rec.shape == x.shape and z.shape == (3, 64)
    assert m.postprocess(rec).shape == ((3, size, size) if modality == "elevation" else (3, size, size, 3))


def test_bad_configs_raise():
    for size in (24, 8, 100):
        with pytest.raises(InputError):
            SWAEConfig(patch=PatchConfig(size=size))
    with pytest.raises(InputError):
        SWAEConfig(modality="lidar")
    with pytest.raises(InputError):
        SWAEConfig(stem_stride=3)
    m = SWAE(SWAEConfig(patch=PatchConfig(size=32)))
    with pytest.raises(ValueError):
        m.preprocess(torch.zeros(2, 64, 64))


def test_elevation_code_independent_of_vehicle_z():
    m = SWAE(SWAEConfig(patch=PatchConfig(size=32), elevation_scale_m=0.3), seed=1)
    raw, _ = planes(8, torch.Generator().manual_seed(0))
    z0 = m.encode_patches(raw)
    z1 = m.encode_patches(raw - 1.7)  # a patch is terrain - vehicle z: another z shifts it
    assert torch.allclose(z0, z1, atol=1e-5)
    assert not torch.allclose(z0, m.encode_patches(raw * 2), atol=1e-3)
    assert torch.equal(centre_height(torch.arange(9.0).view(1, 3, 3)), torch.tensor([4.0]))
    assert torch.equal(centre_height(torch.arange(16.0).view(1, 4, 4)), torch.tensor([7.5]))


def test_checkpoint_round_trip_gives_identical_codes(tmp_path):
    for modality, make in (("elevation", planes), ("semantic", colours)):
        m = SWAE(SWAEConfig(modality=modality, patch=PatchConfig(size=32), elevation_scale_m=0.42), seed=5)
        raw, _ = make(10, torch.Generator().manual_seed(1))
        save_swae(m, tmp_path / modality, step=7)
        back = load_swae(tmp_path / modality)
        assert back.config == m.config and back.step == 7
        assert torch.equal(m.eval().encode_patches(raw), back.encode_patches(raw))
        h = checkpoint_hash(tmp_path / modality)
        save_swae(m, tmp_path / (modality + "2"), step=7)
        assert checkpoint_hash(tmp_path / (modality + "2")) == h
    assert not list(tmp_path.rglob("*.tmp"))


def test_load_rejects_bad_checkpoints(tmp_path):
    with pytest.raises(InputError, match="no such checkpoint"):
        load_swae(tmp_path / "missing")
    m = SWAE(SWAEConfig(patch=PatchConfig(size=32)))
    save_swae(m, tmp_path / "c", step=3)
    (tmp_path / "c" / "model.json").write_text("{trunc")
    with pytest.raises(InputError, match="JSON"):
        load_swae(tmp_path / "c")
    save_swae(m, tmp_path / "d", step=3)
    save_swae(SWAE(SWAEConfig(patch=PatchConfig(size=32))), tmp_path / "e", step=4)
    (tmp_path / "d" / "model.safetensors").write_bytes((tmp_path / "e" / "model.safetensors").read_bytes())
    with pytest.raises(InputError, match="step"):
        load_swae(tmp_path / "d")


def test_bf16_codes_close_to_fp32():
    m = SWAE(SWAEConfig(modality="semantic", patch=PatchConfig(size=32)), seed=2).eval()
    raw, _ = colours(32, torch.Generator().manual_seed(0))
    a, b = m.encode_patches(raw), m.encode_patches(raw, precision="bf16")
    assert b.dtype == torch.float32
    rel = float((a - b).norm() / a.norm())
    assert 0 < rel < 0.05, rel
