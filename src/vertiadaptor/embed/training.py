"""Training an SWAE on patches cut on the fly at logged poses of a dataset.

``train(store, config, out_dir)``:

1. poses: every finite logged pose of the train-split worlds; validation
   worlds are the dataset's 'val' split, or (if empty) one train world held
   out (none when the dataset has one world: validation then reuses it and the
   result says so);
2. elevation only: the fixed input scale ``elevation_scale_m`` = RMS of
   centred heights over ``scale_samples`` random training patches;
3. each step draws ``batch`` poses uniformly over the resident worlds' poses
   (at most ``max_worlds_in_memory`` PatchCutters held; the resident set is
   redrawn every ``refresh_steps`` when there are more worlds), cuts the
   patches, and takes one Adam step on MSE + sw_weight * SW_2^2 (swae.py),
   learning rate cosine from ``lr`` to ``lr_min``;
4. every ``val_every`` steps: reconstruction MSE on fixed validation patches,
   also relative to the MSE of the mean validation patch (1.0 = no better
   than predicting the mean), and SW_2^2 of their codes to the prior;
5. TensorBoard scalars in ``out_dir/tb``; checkpoints every
   ``checkpoint_every`` steps and at the end, through ``vertiadaptor.checkpoints``
   (the Adam state and the train config in ``trainer-<step>.safetensors``
   first, the model's ``model.safetensors`` + ``model.json`` last; a resume
   checks that they belong together).

All randomness of step t comes from generators seeded with (seed, t), so a
resumed run (same ``out_dir``) continues exactly as the uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from pathlib import Path
from typing import Callable, Literal

import numpy as np
import torch

from .. import checkpoints
from ..dataset.patches import PatchConfig, PatchCutter
from ..dataset.store import DatasetStore
from ..devices import resolve_precision
from ..errors import DivergedError, InputError
from ..files import optimizer_from_flat, optimizer_to_flat
from .swae import FORMAT, SWAE, SWAEConfig, centre_height, swae_files, swae_loss


@dataclasses.dataclass
class TrainConfig:
    """SWAE training hyperparameters (``vertiadaptor embed train`` flags)."""

    modality: Literal["elevation", "semantic"] = "elevation"
    """input of this SWAE: elevation (height patches) or semantic (RGB patches)"""
    patch: PatchConfig = dataclasses.field(default_factory=PatchConfig)
    latent_dim: int = 64
    """size of the code per patch"""
    channels: tuple[int, ...] = (16, 32, 64, 128)
    """conv channels: c0 (stem) then one entry per stride-2 stage; extra entries are unused for small patches"""
    stem_stride: int = 4
    """kernel = stride of the first (patchify) conv; a power of two"""
    steps: int = 2000
    """total optimizer steps (raise it and re-run with the same --out to train further)"""
    batch: int = 64
    """patches per step"""
    lr: float = 1e-3
    """Adam learning rate at step 0 (cosine schedule down to --lr-min)"""
    lr_min: float = 1e-4
    """learning rate at the last step"""
    sw_weight: float = 1.0
    """weight of SW_2^2(codes, N(0, I)) against the per-pixel MSE"""
    num_projections: int = 128
    """random unit projections per sliced-Wasserstein estimate"""
    val_every: int = 100
    """steps between validation passes (also run at the last step)"""
    val_samples: int = 256
    """fixed validation patches"""
    checkpoint_every: int = 500
    """steps between checkpoints (also written at the last step)"""
    scale_samples: int = 1024
    """elevation only: random training patches for estimating elevation_scale_m"""
    max_worlds_in_memory: int = 8
    """at most this many worlds' patch cutters resident at once (bounds memory)"""
    refresh_steps: int = 200
    """steps between redraws of the resident worlds (when there are more than --max-worlds-in-memory)"""
    seed: int = 0
    """seed of the initial weights, the held-out validation world and every step's sampling"""
    precision: Literal["auto", "fp32", "bf16"] = "fp32"
    """bf16: the training loss's convolutions and matrix products in bfloat16 (autocast; weights, optimizer,
    validation and encoding stay fp32); auto: bf16 where the device multiplies it in hardware"""

    def model_config(self, elevation_scale_m: float = 1.0) -> SWAEConfig:
        return SWAEConfig(modality=self.modality, patch=self.patch, latent_dim=self.latent_dim,
                          channels=tuple(self.channels), stem_stride=self.stem_stride,
                          elevation_scale_m=elevation_scale_m)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["channels"] = list(self.channels)
        return d


def _step_rngs(seed: int, step: int) -> tuple[np.random.Generator, torch.Generator]:
    return np.random.default_rng([seed, step]), torch.Generator().manual_seed(seed * 1_000_003 + step)


def lr_at(cfg: TrainConfig, step: int) -> float:
    """Cosine from lr (step 0) to lr_min (last step)."""
    t = step / max(cfg.steps - 1, 1)
    return cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1 + math.cos(math.pi * min(t, 1.0)))


# ---- poses and patches ------------------------------------------------------------------------------
class PoseSource:
    """All finite logged poses of some worlds, with patch cutting at random ones."""

    def __init__(self, store: DatasetStore, worlds: list[str], patch: PatchConfig, modality: str,
                 device: torch.device, max_worlds: int = 8):
        self.store, self.patch, self.modality, self.device = store, patch, modality, device
        self.max_worlds = max(1, int(max_worlds))
        poses: dict[str, list[np.ndarray]] = {w: [] for w in worlds}
        for eid, attrs in store.episode_attrs().items():
            if attrs["world"] in poses:
                p = store.episode(eid).pose
                poses[attrs["world"]].append(p[np.isfinite(p).all(-1)])
        self.poses = {w: np.concatenate(v) for w, v in poses.items() if v and sum(map(len, v))}
        self.worlds = sorted(self.poses)
        if not self.worlds:
            raise InputError(f"no logged poses in worlds {worlds}", store.path)
        self._cutters: dict[str, PatchCutter] = {}

    @property
    def num_poses(self) -> int:
        return sum(len(p) for p in self.poses.values())

    def cutter(self, world: str) -> PatchCutter:
        if world not in self._cutters:
            while len(self._cutters) >= self.max_worlds:
                self._cutters.pop(next(iter(self._cutters)))
            self._cutters[world] = PatchCutter(self.store.world(world), self.patch, self.device)
        return self._cutters[world]

    def resident(self, epoch: int, seed: int) -> list[str]:
        if len(self.worlds) <= self.max_worlds:
            return self.worlds
        rng = np.random.default_rng([seed, epoch, 7])
        return sorted(rng.choice(self.worlds, self.max_worlds, replace=False).tolist())

    def sample(self, n: int, rng: np.random.Generator, worlds: list[str] | None = None) -> torch.Tensor:
        """Raw patches at ``n`` random poses of ``worlds`` (default: all), uniform over poses."""
        worlds = worlds or self.worlds
        counts = np.array([len(self.poses[w]) for w in worlds], dtype=np.float64)
        which = rng.choice(len(worlds), size=n, p=counts / counts.sum())
        out = []
        for k in np.unique(which):
            w = worlds[k]
            idx = rng.integers(0, len(self.poses[w]), int((which == k).sum()))
            cut = self.cutter(w)
            out.append(cut.elevation(self.poses[w][idx]) if self.modality == "elevation"
                       else cut.semantic(self.poses[w][idx]))
        return torch.cat(out)


def split_worlds(store: DatasetStore, seed: int = 0) -> tuple[list[str], list[str], str]:
    """(train worlds, validation worlds, how validation was chosen)."""
    splits = store.splits()
    train, val = list(splits.get("train", [])), list(splits.get("val", []))
    if not train:
        raise InputError("the dataset's train split has no worlds", store.path)
    if val:
        return train, val, "val split"
    if len(train) == 1:
        return train, train, "train world (dataset has one world; no held-out validation)"
    held = train[int(np.random.default_rng(seed).integers(len(train)))]
    return [w for w in train if w != held], [held], "one train world held out"


def estimate_elevation_scale(source: PoseSource, n: int, seed: int) -> float:
    """RMS (m) of centred heights over ``n`` random patches (floor 1 cm)."""
    rng = np.random.default_rng([seed, 99])
    sq, count = 0.0, 0
    for chunk in range(0, n, 256):
        x = source.sample(min(256, n - chunk), rng)
        x = x - centre_height(x)[:, None, None]
        sq += float((x.double() ** 2).sum())
        count += x.numel()
    return max(math.sqrt(sq / max(count, 1)), 0.01)


# ---- the loop -------------------------------------------------------------------------------------------
@torch.no_grad()
def evaluate(model: SWAE, x: torch.Tensor, num_projections: int = 128, chunk: int = 128) -> dict[str, float]:
    """Validation metrics on normalised patches x (N, C, S, S): recon (MSE), recon_rel
    (MSE / MSE of the mean patch), sw (SW_2^2 of the codes to N(0, I), fixed seed)."""
    from .sliced_wasserstein import sliced_wasserstein

    was = model.training
    model.eval()
    rec, zs = 0.0, []
    for part in torch.split(x, chunk):
        r, z = model(part)
        rec += float(((r - part) ** 2).sum())
        zs.append(z)
    model.train(was)
    z = torch.cat(zs)
    g = torch.Generator().manual_seed(12345)
    prior = torch.randn(z.shape, generator=g).to(z.device)
    base = float(((x - x.mean(0, keepdim=True)) ** 2).sum())
    sw = float(sliced_wasserstein(z, prior, num_projections=num_projections, generator=g))
    return {"recon": rec / x.numel(), "recon_rel": rec / max(base, 1e-12), "sw": sw}


def fit(model: SWAE, sample: Callable[[int], torch.Tensor], cfg: TrainConfig, out_dir: Path | None = None,
        val_x: torch.Tensor | None = None, progress: bool = False, extra_meta: dict | None = None,
        log: Callable[[str, float, int], None] | None = None) -> dict:
    """Train ``model`` with batches ``sample(step)`` -> normalised (B, C, S, S).

    With ``out_dir``: resumes from its trainer state if present, writes
    checkpoints there. Returns the last train losses, validation metrics,
    steps run and wall time.
    """
    from tqdm import tqdm

    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    device = next(model.parameters()).device
    precision = resolve_precision(cfg.precision, device)
    start = 0
    if out_dir is not None and checkpoints.exists(out_dir):
        start = _resume(model, opt, out_dir)
    model.train()
    last: dict[str, float] = {}
    val: dict[str, float] = {}
    t0 = time.perf_counter()
    bar = tqdm(range(start, cfg.steps), initial=start, total=cfg.steps, disable=not progress, file=sys.stderr,
               desc=f"embed train {cfg.modality}", unit="step")
    for step in bar:
        for group in opt.param_groups:
            group["lr"] = lr_at(cfg, step)
        x = sample(step)
        _, gen = _step_rngs(cfg.seed, step)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16"):
            losses = swae_loss(model, x, cfg.sw_weight, cfg.num_projections, gen)
        opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        opt.step()
        last = {k: float(v.detach()) for k, v in losses.items()}
        if not all(map(math.isfinite, last.values())):
            raise DivergedError(f"non-finite loss at step {step}: {last}")
        done = step + 1
        if log is not None:
            for k, v in last.items():
                log(f"train/{k}", v, done)
            log("train/lr", lr_at(cfg, step), done)
        if val_x is not None and (done % cfg.val_every == 0 or done == cfg.steps):
            val = evaluate(model, val_x, cfg.num_projections)
            if log is not None:
                for k, v in val.items():
                    log(f"val/{k}", v, done)
            bar.set_postfix(recon=f"{last['recon']:.4f}", sw=f"{last['sw']:.4f}", val_rel=f"{val['recon_rel']:.3f}")
        elif done % 10 == 0:
            bar.set_postfix(recon=f"{last['recon']:.4f}", sw=f"{last['sw']:.4f}")
        if out_dir is not None and (done % cfg.checkpoint_every == 0 or done == cfg.steps):
            save_checkpoint(model, opt, out_dir, done, cfg, extra_meta)
    bar.close()
    model.eval()
    return {"steps": cfg.steps, "resumed_from": start, "precision": precision, "train": last, "val": val,
            "wall_s": time.perf_counter() - t0}


def save_checkpoint(model: SWAE, opt: torch.optim.Optimizer, out_dir: Path, step: int, cfg: TrainConfig,
                    extra_meta: dict | None = None) -> None:
    """Trainer state first, then the model (``vertiadaptor.checkpoints``)."""
    tensors, rest = optimizer_to_flat(opt)
    checkpoints.save(out_dir, step, *swae_files(model, {"training": {"step": step, **cfg.to_dict()},
                                                        **(extra_meta or {})}),
                     tensors, {"train": cfg.to_dict(), "optimizer": rest}, FORMAT)


def _resume(model: SWAE, opt: torch.optim.Optimizer, out_dir: Path) -> int:
    ckpt = checkpoints.load_latest(out_dir)
    try:
        model.load_state_dict(ckpt.model_tensors)
    except RuntimeError as e:
        raise InputError(f"cannot resume: weights do not match the config ({e})",
                         out_dir / checkpoints.MODEL_WEIGHTS) from e
    optimizer_from_flat(opt, ckpt.trainer_tensors, ckpt.trainer_state["optimizer"])
    return ckpt.step


def train(store: DatasetStore, cfg: TrainConfig, out_dir: str | Path, progress: bool = False,
          device: str | torch.device = "cpu", tensorboard: bool = True) -> dict:
    """Train one SWAE on ``store`` (module docstring); checkpoint in ``out_dir``."""
    out_dir = Path(out_dir)
    device = torch.device(device)
    train_w, val_w, val_how = split_worlds(store, cfg.seed)
    src = PoseSource(store, train_w, cfg.patch, cfg.modality, device, cfg.max_worlds_in_memory)
    val_src = PoseSource(store, val_w, cfg.patch, cfg.modality, device, 2)

    scale = 1.0
    if checkpoints.exists(out_dir):  # resuming: the config must match, the scale is the saved one
        ckpt = checkpoints.load_latest(out_dir)
        saved = ckpt.trainer_state["train"]
        mine = cfg.to_dict()
        diff = {k for k in mine if k not in ("steps", "val_every", "checkpoint_every", "precision")
                and saved.get(k) != mine[k]}
        if diff:
            raise InputError(f"cannot resume: options {sorted(diff)} differ from the saved run "
                             f"(use a new --out)", out_dir)
        scale = ckpt.model_meta["config"]["elevation_scale_m"]
    elif cfg.modality == "elevation":
        scale = estimate_elevation_scale(src, cfg.scale_samples, cfg.seed)
    model = SWAE(cfg.model_config(scale), seed=cfg.seed).to(device)

    val_x = model.preprocess(val_src.sample(cfg.val_samples, np.random.default_rng([cfg.seed, 5])))
    val_src._cutters.clear()

    def sample(step: int) -> torch.Tensor:
        rng, _ = _step_rngs(cfg.seed, step)
        return model.preprocess(src.sample(cfg.batch, rng, src.resident(step // cfg.refresh_steps, cfg.seed)))

    writer = None
    if tensorboard:
        from torch.utils.tensorboard import SummaryWriter
        writer = SummaryWriter(str(out_dir / "tb"))
    extra = {"dataset": str(store.path), "train_worlds": train_w, "val_worlds": val_w, "validation": val_how}
    try:
        result = fit(model, sample, cfg, out_dir, val_x, progress, extra,
                     log=None if writer is None else writer.add_scalar)
    finally:
        if writer is not None:
            writer.close()
    return {"checkpoint": str(out_dir), "modality": cfg.modality, "patch_size": cfg.patch.size,
            "elevation_scale_m": scale if cfg.modality == "elevation" else None,
            "parameters": model.num_parameters, "train_worlds": len(train_w), "val_worlds": len(val_w),
            "train_poses": src.num_poses, "validation": val_how, **result}
