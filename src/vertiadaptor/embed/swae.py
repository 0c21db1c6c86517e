"""Sliced-Wasserstein autoencoder (Kolouri et al., 2018) for terrain patches.

One instance per modality:

- ``elevation``: 1 channel. Input = the cutter's patch (terrain height minus
  the vehicle z, metres) minus its own centre height (the mean of the 1 or
  2 x 2 samples at the patch centre), divided by a fixed per-dataset scale
  ``elevation_scale_m`` (estimated from training patches, stored in the
  checkpoint). The centring makes the code independent of the vehicle z (the
  patch is relative to z, so subtracting any patch value cancels z exactly);
  the fixed scale keeps slope magnitudes (docs/embeddings.md).
- ``semantic``: 3 channels, RGB uint8 / 255 -> [0, 1].

Architecture (CPU-light, fully convolutional down to ``final_size`` x
``final_size``)::

    encoder: Conv(C, c0, k=s, stride=s)  [stem, s = stem_stride]  LeakyReLU
             Conv(c_i, c_{i+1}, 3, stride 2, pad 1) LeakyReLU      until final_size
             flatten -> Linear(c_last * f * f, latent_dim)
    decoder: Linear(latent_dim, c_last * f * f) LeakyReLU -> reshape
             ConvTranspose(c_{i+1}, c_i, 4, 2, 1) LeakyReLU        (mirror of the stages)
             ConvTranspose(4, 2, 1) x log2(s), channels halving, last -> C, no activation

Loss = MSE(reconstruction, input) + ``sw_weight`` * SW_2^2(codes, N(0, I)
samples) over ``num_projections`` random unit projections (sliced_wasserstein.py).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from pathlib import Path
from typing import Annotated, Literal

import torch
import tyro
from torch import nn

from .. import validate
from ..dataset.patches import PatchConfig
from ..devices import Precision, precision_autocast, resolve_precision
from ..errors import InputError
from ..worlds.world import MAX_HEIGHT_M
from .sliced_wasserstein import sliced_wasserstein

MODALITIES = ("elevation", "semantic")
Modality = Literal["elevation", "semantic"]


@dataclasses.dataclass(frozen=True)
class SWAEConfig:
    """Network + input normalisation of one SWAE (serialised into the checkpoint JSON; the network flags of
    ``vertiadaptor embed train``)."""

    modality: Modality = "elevation"
    """input of this SWAE: elevation (height patches) or semantic (RGB patches)"""
    patch: PatchConfig = dataclasses.field(default_factory=PatchConfig)
    latent_dim: int = 64
    """size of the code per patch"""
    channels: tuple[int, ...] = (16, 32, 64, 128)
    """conv channels: c0 (stem) then one entry per stride-2 stage; extra entries are unused for small patches"""
    stem_stride: int = 4
    """kernel = stride of the first (patchify) conv; a power of two"""
    final_size: int = 4
    """spatial size of the last feature map before the linear layer"""
    elevation_scale_m: Annotated[float, tyro.conf.Suppress] = 1.0
    """elevation only: metres per unit of network input (fixed per dataset; training estimates it from its
    patches, so it is no flag)"""

    def __post_init__(self):
        if self.modality not in MODALITIES:
            raise InputError(f"modality must be one of {MODALITIES}, got {self.modality!r}")
        s, stem, f = self.patch.size, self.stem_stride, self.final_size
        if stem < 1 or stem & (stem - 1):
            raise InputError(f"stem_stride must be a power of two, got {stem}")
        ratio = s / (stem * f)
        if ratio < 1 or ratio != int(ratio) or int(ratio) & (int(ratio) - 1):
            raise InputError(f"patch size {s} must be stem_stride ({stem}) x final_size ({f}) x a power of two")
        if len(self.channels) < 1 + self.num_stages:
            raise InputError(f"patch size {s} needs {1 + self.num_stages} channel entries, got {self.channels}")
        validate.number(self.elevation_scale_m, "elevation_scale_m", above=0, at_most=MAX_HEIGHT_M)

    @property
    def in_channels(self) -> int:
        return 1 if self.modality == "elevation" else 3

    @property
    def num_stages(self) -> int:
        return int(round(math.log2(self.patch.size // (self.stem_stride * self.final_size))))

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["channels"] = list(self.channels)
        return d

    @classmethod
    def from_dict(cls, d: dict, path: Path | None = None) -> "SWAEConfig":
        """The config of a checkpoint's ``config`` object; InputError naming ``path`` and the field if a value
        has the wrong type, is not finite or out of range."""
        return validate.config(cls, d, "config", path)


def _act() -> nn.Module:
    return nn.LeakyReLU(0.1, inplace=True)


class SWAE(nn.Module):
    """Encoder/decoder pair; ``encode_patches`` takes raw cutter output.

    The convolution weights are channels-last from construction on (as are the
    inputs, see :meth:`preprocess`), so a trained, a loaded and a new model all
    run the same kernels.
    """

    def __init__(self, config: SWAEConfig, seed: int = 0):
        super().__init__()
        self.config = config
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self._build(config)
        self.to(memory_format=torch.channels_last)

    def _build(self, config: SWAEConfig) -> None:
        c_in, f, stem = config.in_channels, config.final_size, config.stem_stride
        ch = list(config.channels[: 1 + config.num_stages])
        enc: list[nn.Module] = [nn.Conv2d(c_in, ch[0], stem, stem), _act()]
        for a, b in zip(ch[:-1], ch[1:]):
            enc += [nn.Conv2d(a, b, 3, 2, 1), _act()]
        self.encoder = nn.Sequential(*enc, nn.Flatten(), nn.Linear(ch[-1] * f * f, config.latent_dim))
        dec: list[nn.Module] = []
        for a, b in zip(ch[::-1][:-1], ch[::-1][1:]):
            dec += [nn.ConvTranspose2d(a, b, 4, 2, 1), _act()]
        c = ch[0]
        ups = int(round(math.log2(stem)))
        for k in range(ups):
            out = c_in if k == ups - 1 else max(c // 2, 4)
            dec += [nn.ConvTranspose2d(c, out, 4, 2, 1)] + ([] if k == ups - 1 else [_act()])
            c = out
        if ups == 0:
            dec += [nn.Conv2d(c, c_in, 1)]
        self.decoder_in = nn.Sequential(nn.Linear(config.latent_dim, ch[-1] * f * f), _act())
        self.decoder = nn.Sequential(*dec)
        self._shape = (ch[-1], f, f)

    @property
    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    # ---- normalised tensors -------------------------------------------------
    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised input (B, C, S, S) -> codes (B, latent_dim)."""
        return self.encoder(x)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Codes (B, latent_dim) -> normalised reconstruction (B, C, S, S)."""
        return self.decoder(self.decoder_in(z).view(-1, *self._shape))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        z = self.encode(x)
        return self.decode(z), z

    # ---- raw patches ----------------------------------------------------------
    def preprocess(self, patches: torch.Tensor) -> torch.Tensor:
        """Raw cutter output -> normalised (B, C, S, S) float32, channels-last.

        elevation: (B, S, S) float32 metres (height minus vehicle z);
        semantic: (B, S, S, 3) uint8 RGB.
        """
        s = self.config.patch.size
        if self.config.modality == "elevation":
            if patches.ndim != 3 or patches.shape[1:] != (s, s):
                raise ValueError(f"elevation patches must be (B, {s}, {s}), got {tuple(patches.shape)}")
            x = patches.to(torch.float32)
            x = (x - centre_height(x)[:, None, None]) / self.config.elevation_scale_m
            return x.unsqueeze(1).contiguous(memory_format=torch.channels_last)
        if patches.ndim != 4 or patches.shape[1:] != (s, s, 3):
            raise ValueError(f"semantic patches must be (B, {s}, {s}, 3) uint8, got {tuple(patches.shape)}")
        # (B, S, S, 3) is already channels-last memory: permute is a free view
        return patches.permute(0, 3, 1, 2).to(torch.float32).div_(255.0)

    def postprocess(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised (B, C, S, S) -> elevation (B, S, S) metres relative to the centre
        height, or RGB (B, S, S, 3) float in [0, 1] (clipped)."""
        if self.config.modality == "elevation":
            return x[:, 0] * self.config.elevation_scale_m
        return x.permute(0, 2, 3, 1).clamp(0, 1)

    @torch.no_grad()
    def encode_patches(self, patches: torch.Tensor, precision: Precision = "fp32") -> torch.Tensor:
        """Raw patches (see ``preprocess``) -> codes (B, latent_dim) float32.
        ``precision`` (``devices.resolve_precision`` on the patches' device): bf16 runs the network under
        bfloat16 autocast (faster on AMX CPUs)."""
        x = self.preprocess(patches)
        with precision_autocast(resolve_precision(precision, x.device), x.device):
            z = self.encode(x)
        return z.float()


def centre_height(patches: torch.Tensor) -> torch.Tensor:
    """(B, S, S) -> (B,) mean of the centre sample (odd S) or of the 2 x 2 centre samples (even S)."""
    s = patches.shape[-1]
    a, b = (s - 1) // 2, s // 2 + 1
    return patches[:, a:b, a:b].mean(dim=(-1, -2))


def swae_loss(model: SWAE, x: torch.Tensor, sw_weight: float, num_projections: int,
              generator: torch.Generator) -> dict[str, torch.Tensor]:
    """Loss on a normalised batch x (B, C, S, S): ``{"loss", "recon", "sw"}`` scalars.

    recon = mean squared error per pixel; sw = SW_2^2(codes, B samples of N(0, I)).
    """
    recon, z = model(x)
    rec = torch.mean((recon - x) ** 2)
    prior = torch.randn(z.shape, generator=generator, dtype=z.dtype).to(z.device)
    sw = sliced_wasserstein(z, prior, num_projections=num_projections, p=2.0, generator=generator)
    return {"loss": rec + sw_weight * sw, "recon": rec, "sw": sw}


# ---- checkpoints: safetensors weights + JSON config, never pickle -------------------------------------
FORMAT = "vertiadaptor.swae"
VERSION = 1
WEIGHTS, META = "model.safetensors", "model.json"


def swae_files(model: SWAE, extra: dict | None = None) -> tuple[dict[str, torch.Tensor], dict]:
    """The tensors and the JSON (without step and hash) of a checkpoint of ``model``."""
    c = model.config
    meta = {"format": FORMAT, "version": VERSION, "modality": c.modality, "latent_dim": c.latent_dim,
            "patch": c.patch.to_dict(), "normalization": normalization_info(c), "architecture": {
                "channels": list(c.channels[: 1 + c.num_stages]), "stem_stride": c.stem_stride,
                "final_size": c.final_size, "parameters": model.num_parameters},
            "config": c.to_dict(), **(extra or {})}
    return {k: v.contiguous() for k, v in model.state_dict().items()}, meta


def save_swae(model: SWAE, ckpt_dir: str | Path, step: int = 0, extra: dict | None = None) -> Path:
    """Write ``ckpt_dir/model.safetensors`` then ``ckpt_dir/model.json`` (a model alone; training
    checkpoints go through ``vertiadaptor.checkpoints.save``)."""
    from ..checkpoints import tensors_digest
    from ..files import write_json, write_tensors

    ckpt_dir = Path(ckpt_dir)
    state, meta = swae_files(model, extra)
    digest = tensors_digest(state)
    write_tensors(ckpt_dir / WEIGHTS, state, {"step": str(step), "sha256": digest, "format": FORMAT})
    write_json(ckpt_dir / META, {**meta, "step": int(step), "sha256": digest})
    return ckpt_dir


def normalization_info(c: SWAEConfig) -> dict:
    if c.modality == "elevation":
        return {"kind": "centre-height-fixed-scale", "scale_m": c.elevation_scale_m,
                "formula": "(patch - centre_height(patch)) / scale_m; patch = terrain height - vehicle z"}
    return {"kind": "rgb-unit", "formula": "uint8 / 255"}


def build_swae(config: SWAEConfig, seed: int = 0, path: str | Path | None = None) -> SWAE:
    """``SWAE(config, seed)``, its parameter count (the model built on the meta device first: nothing allocated)
    checked against :data:`validate.MAX_PARAMETERS`; InputError naming ``path`` (the config's file) if over."""
    try:
        with torch.device("meta"):
            count = sum(p.numel() for p in SWAE(config, seed).parameters())
    except RuntimeError as e:  # a shape whose size overflows int64
        raise InputError(f"config asks for a network too large to build ({e})", path) from None
    validate.size((count,), "config", path, at_most=validate.MAX_PARAMETERS, what="parameters")
    return SWAE(config, seed)


def load_swae(ckpt_dir: str | Path, map_location: str | torch.device = "cpu") -> SWAE:
    """The SWAE of a checkpoint directory written by :func:`save_swae` (eval mode); its weights' sha256 must be
    model.json's (``checkpoints.check_weights``)."""
    from ..checkpoints import check_weights
    from ..files import read_json, read_tensors

    ckpt_dir = Path(ckpt_dir)
    if not ckpt_dir.is_dir():
        raise InputError("no such checkpoint directory (train one with `vertiadaptor embed train`)", ckpt_dir)
    meta = validate.mapping(read_json(ckpt_dir / META), "model.json", ckpt_dir / META)
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise InputError(f"not a {FORMAT} v{VERSION} checkpoint (format {meta.get('format')!r}, "
                         f"version {meta.get('version')!r})", ckpt_dir / META)
    validate.has_keys(meta, ("config", "step"), "model.json", ckpt_dir / META)
    validate.integer(meta["step"], "step", ckpt_dir / META, at_least=0)
    model = build_swae(SWAEConfig.from_dict(meta["config"], ckpt_dir / META), path=ckpt_dir / META)
    state = read_tensors(ckpt_dir / WEIGHTS, meta["step"])
    check_weights(meta.get("sha256"), state, ckpt_dir / WEIGHTS)
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        raise InputError(f"weights do not match the config ({e})", ckpt_dir / WEIGHTS) from e
    model.step = int(meta["step"])
    return model.to(map_location).eval()


def checkpoint_hash(ckpt_dir: str | Path) -> str:
    """sha256 (hex) over the bytes of model.json and the tensors of model.safetensors
    (names, dtypes, shapes and data in name order)."""
    from safetensors import safe_open

    ckpt_dir = Path(ckpt_dir)
    h = hashlib.sha256()
    try:
        h.update((ckpt_dir / META).read_bytes())
        with safe_open(str(ckpt_dir / WEIGHTS), framework="pt") as f:
            for name in sorted(f.keys()):
                t = f.get_tensor(name).contiguous()
                h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
                h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    except FileNotFoundError as e:
        raise InputError("missing checkpoint file", Path(e.filename or ckpt_dir)) from None
    except Exception as e:  # safetensors raises its own error types
        raise InputError(f"cannot hash the checkpoint ({e})", ckpt_dir) from None
    return h.hexdigest()
