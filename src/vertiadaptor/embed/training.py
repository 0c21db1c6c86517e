"""Training an SWAE on patches cut on the fly at logged poses of a dataset: a task of the one training loop
(``vertiadaptor.trainer``).

``train_swae(store, config, out_dir)``:

1. poses: every finite logged pose of the train-split worlds; validation
   worlds are the dataset's 'val' split, or (if empty) one train world held
   out (none when the dataset has one world: validation then reuses it and the
   result says so);
2. elevation only: the fixed input scale ``elevation_scale_m`` = RMS of
   centred heights over ``scale_samples`` random training patches;
3. each step draws ``batch_size`` poses uniformly over the resident worlds'
   poses (at most ``max_worlds_in_memory`` PatchCutters held; the resident set
   is redrawn every ``refresh_steps`` when there are more worlds), cuts the
   patches, and takes one Adam step on MSE + sw_weight * SW_2^2 (swae.py);
4. every ``validate_every`` steps: reconstruction MSE on fixed validation
   patches, also relative to the MSE of the mean validation patch (1.0 = no
   better than predicting the mean), and SW_2^2 of their codes to the prior.

The schedule, precision, checkpoints (``model.safetensors`` + ``model.json``
last), resume, TensorBoard (``out_dir/tensorboard``) and progress are the
shared trainer's. All randomness of step t comes from generators seeded with
(seed, t), so a resumed run (same ``out_dir``, same configuration) continues
exactly as the uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Annotated, Callable

import numpy as np
import torch
import tyro

from .. import checkpoints, trainer, validate
from ..checkpoints import Checkpoint
from ..dataset.patches import PatchConfig, PatchCutter
from ..dataset.splits import held_out_worlds
from ..dataset.store import DatasetStore
from ..errors import ConfigError, InputError
from ..files import recorded_path
from .swae import FORMAT, SWAE, SWAEConfig, build_swae, centre_height, swae_files, swae_loss


@dataclasses.dataclass
class SWAETrainConfig(trainer.LoopConfig):
    """SWAE training: the loop's options, the network and its patches (``vertiadaptor embed train`` flags)."""

    steps: int = 2000
    """optimizer steps (raise it and run the same command again to train further)"""
    lr_min: float = 1e-4
    """learning rate at the end of the cosine schedule"""
    checkpoint_every: int = 500
    """optimizer steps between checkpoints (also written at the end)"""
    swae: Annotated[SWAEConfig, tyro.conf.arg(name="")] = dataclasses.field(default_factory=SWAEConfig)
    """the network and its patches; its ``elevation_scale_m`` is estimated from the training patches"""
    batch_size: int = 64
    """patches per step"""
    sw_weight: float = 1.0
    """weight of SW_2^2(codes, N(0, I)) against the per-pixel MSE"""
    num_projections: int = 128
    """random unit projections per sliced-Wasserstein estimate"""
    val_samples: int = 256
    """fixed validation patches"""
    scale_samples: int = 1024
    """elevation only: random training patches for estimating elevation_scale_m"""
    max_worlds_in_memory: int = 8
    """at most this many worlds' patch cutters resident at once (bounds memory)"""
    refresh_steps: int = 200
    """steps between redraws of the resident worlds (when there are more than --max-worlds-in-memory)"""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.swae.elevation_scale_m != SWAEConfig.elevation_scale_m:
            raise ConfigError("swae.elevation_scale_m is estimated from the training patches (scale_samples), "
                              "not given")

    def model_config(self, elevation_scale_m: float) -> SWAEConfig:
        """The network of this training with the input scale ``elevation_scale_m`` (m)."""
        return dataclasses.replace(self.swae, elevation_scale_m=elevation_scale_m)

    def to_dict(self) -> dict:
        """The run's record: every field, the network's but the estimated ``elevation_scale_m`` (the model's)."""
        network = self.swae.to_dict()
        del network["elevation_scale_m"]
        return {**dataclasses.asdict(self), "swae": network}


FLAT_NETWORK_FIELDS = ("modality", "patch", "latent_dim", "channels", "stem_stride")
"""the network fields a run recorded at the top level before they were :class:`SWAETrainConfig`'s ``swae``"""


def current_record(recorded: dict) -> dict:
    """A run's recorded configuration in the layout of :meth:`SWAETrainConfig.to_dict`: one recorded with the
    network fields at the top level (:data:`FLAT_NETWORK_FIELDS`) gets them under ``swae``, with the
    ``final_size`` 4 every such run was built with."""
    if "swae" in recorded:
        return recorded
    network = {k: recorded[k] for k in FLAT_NETWORK_FIELDS if k in recorded}
    rest = {k: v for k, v in recorded.items() if k not in network}
    return {**rest, "swae": {**network, "final_size": 4}}


def _step_rngs(seed: int, step: int) -> tuple[np.random.Generator, torch.Generator]:
    return np.random.default_rng([seed, step]), torch.Generator().manual_seed(seed * 1_000_003 + step)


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


# ---- the task -------------------------------------------------------------------------------------------
@torch.no_grad()
def swae_metrics(model: SWAE, x: torch.Tensor, num_projections: int = 128, chunk: int = 128) -> dict[str, float]:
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


class SWAETask(trainer.Task):
    """One SWAE on batches ``sample(step)`` -> normalised ``(B, C, S, S)``, validated on ``val_x``
    ``(N, C, S, S)`` (none: no validation metrics)."""

    weights_format = FORMAT

    def __init__(self, model: SWAE, sample: Callable[[int], torch.Tensor], cfg: SWAETrainConfig,
                 val_x: torch.Tensor | None = None, extra_meta: dict | None = None, summary: dict | None = None):
        self.model, self.sample, self.cfg, self.val_x = model, sample, cfg, val_x
        self.extra_meta, self._summary = extra_meta or {}, summary or {}

    def loss(self, step: int) -> tuple[torch.Tensor, dict[str, float]]:
        x = self.sample(step)
        _, gen = _step_rngs(self.cfg.seed, step)
        losses = swae_loss(self.model, x, self.cfg.sw_weight, self.cfg.num_projections, gen)
        return losses["loss"], {k: float(v.detach()) for k, v in losses.items() if k != "loss"}

    def validate(self) -> dict:
        return {} if self.val_x is None else swae_metrics(self.model, self.val_x, self.cfg.num_projections)

    def model_files(self) -> tuple[dict[str, torch.Tensor], dict]:
        return swae_files(self.model, {"training": self.cfg.to_dict(), **self.extra_meta})

    def summary(self) -> dict:
        return self._summary


def train_on_batches(model: SWAE, sample: Callable[[int], torch.Tensor], cfg: SWAETrainConfig, out_dir: str | Path,
                     val_x: torch.Tensor | None = None, progress: bool = False) -> dict:
    """Train ``model`` (on ``cfg.device``) with batches ``sample(step)`` -> normalised (B, C, S, S) in
    ``out_dir`` (``trainer.fit``); returns the run's summary."""
    return trainer.fit(out_dir, cfg, cfg.to_dict(), lambda ckpt, device: SWAETask(model.to(device), sample, cfg, val_x),
                       progress=progress, desc=f"embed train {model.config.modality}",
                       upgrade_record=current_record)


def train_swae(store: DatasetStore, cfg: SWAETrainConfig, out_dir: str | Path, resume: bool = True,
          progress: bool = False) -> dict:
    """Train one SWAE on ``store`` (module docstring) in ``out_dir``: a run of the same configuration there is
    resumed (``resume=False``: started again)."""
    out_dir = Path(out_dir)
    net = cfg.swae
    train_w, val_w, val_how = held_out_worlds(store, seed=cfg.seed)

    def build(ckpt: Checkpoint | None, device: torch.device) -> SWAETask:
        src = PoseSource(store, train_w, net.patch, net.modality, device, cfg.max_worlds_in_memory)
        val_src = PoseSource(store, val_w, net.patch, net.modality, device, 2)
        if ckpt is not None:
            state_file = checkpoints.trainer_file(out_dir, ckpt.step)
            validate.has_keys(ckpt.model_meta, ("config",), "metadata model_json", state_file)
            scale = SWAEConfig.from_dict(ckpt.model_meta["config"], state_file).elevation_scale_m
        else:
            scale = estimate_elevation_scale(src, cfg.scale_samples, cfg.seed) if net.modality == "elevation" \
                else net.elevation_scale_m
        model = build_swae(cfg.model_config(scale), cfg.seed).to(device)
        if ckpt is not None:
            try:
                model.load_state_dict(ckpt.model_tensors)
            except RuntimeError as e:
                raise InputError(f"cannot resume: weights do not match the config ({e})", out_dir) from e
        val_x = model.preprocess(val_src.sample(cfg.val_samples, np.random.default_rng([cfg.seed, 5])))
        val_src._cutters.clear()

        def sample(step: int) -> torch.Tensor:
            rng, _ = _step_rngs(cfg.seed, step)
            return model.preprocess(src.sample(cfg.batch_size, rng, src.resident(step // cfg.refresh_steps,
                                                                                  cfg.seed)))

        extra = {"dataset": recorded_path(store.path, out_dir), "train_worlds": train_w, "val_worlds": val_w,
                 "validation": val_how}
        summary = {"modality": net.modality, "patch_size": net.patch.size,
                   "elevation_scale_m": scale if net.modality == "elevation" else None,
                   "parameters": model.num_parameters, "train_worlds": len(train_w), "val_worlds": len(val_w),
                   "train_poses": src.num_poses, "validation": val_how}
        return SWAETask(model, sample, cfg, val_x, extra, summary)

    record = {**cfg.to_dict(), "train_worlds": train_w, "val_worlds": val_w}
    return trainer.fit(out_dir, cfg, record, build, resume=resume, progress=progress,
                       desc=f"embed train {net.modality}", upgrade_record=current_record)
