"""Embedding quality check: do the terrain codes carry the terrain?

``probe_embeddings(store, encoder, config)``:

1. **Worlds.** The probe is fitted on the dataset's train-split worlds and
   scored on unseen worlds: the test split, else the val split, else one
   train world held out (preferring one the semantic SWAE did not train on;
   the result says which, and lists unseen worlds that either SWAE trained on).
2. **Samples.** ``config.samples`` logged poses (finite, all T+1 of each
   episode) drawn without replacement, uniform over the poses of the train
   worlds, and as many from the unseen worlds; deterministic in ``config.seed``.
3. **Labels.** The class under the vehicle is the centre cell of the semantic
   cutter's class patch (as ``embed show``). For deformable classes (mud, sand,
   snow) the hardness (hard / medium / soft) is that of the world patch under
   the same centre sample (``World.surface_at``); samples where the world's
   class there differs from the cutter's (the two grids disagree near patch
   borders) get no hardness label and are counted (``label_disagreements``).
4. **Codes and reconstructions.** Both patches are cut, normalised as the
   SWAE's input (swae.py), encoded and decoded in one pass.
5. **Linear probes** (``linear_probe.fit_linear_probe``): multinomial logistic regression on
   standardised codes (mean / sd of the probe's training samples), full-batch
   L-BFGS in float64 with an L2 penalty ``l2 * ||W||^2`` on the weights (not
   the biases). Four probes: semantic code -> class, semantic code ->
   hardness (deformable samples only), elevation code -> class (a reference:
   the elevation patch knows the layout of rocks and slopes, not colours),
   and the semantic patch itself -> class (its normalised RGB
   mean-pooled to ``RAW_POOL`` x ``RAW_POOL`` cells, 192 numbers): what a
   linear probe gets without the SWAE, so a gap to it is what the code loses.
   Each reports accuracy on the unseen worlds, on its own training samples,
   the majority-class accuracy (always predicting the most frequent training
   label), the balanced accuracy (mean per-class recall on the unseen worlds),
   a per-class and a per-world table and the confusion matrix. Unseen
   samples of a class the probe never saw count as errors: ``ceiling`` is the
   share of unseen samples whose class occurs in training (the best any probe
   can score) and ``accuracy_seen_labels`` the accuracy on those alone, which
   separates what the codes carry from what the split's worlds cover.
6. **Reconstruction error per class**: per-pixel mean squared error of the SWAE
   reconstruction in the model's normalised units (elevation: metres /
   ``elevation_scale_m`` after centring; semantic: RGB in [0, 1]), averaged
   per class under the vehicle, for both modalities, on the train and on the
   unseen worlds; ``mse_rel`` divides by the class's own per-pixel variance
   (1.0 = no better than that class's mean patch).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from .. import validate
from ..dataset.patches import PatchConfig
from ..dataset.splits import TEST, VALIDATION, HeldOut, held_out_worlds
from ..dataset.store import DatasetStore
from ..errors import ConfigError, InputError
from ..worlds.classes import CLASS_NAMES, IS_DEFORMABLE, NUM_CLASSES, Hardness
from .encoding import TerrainEncoder
from .linear_probe import probe_report
from .swae import SWAE

SCHEMA = "vertiadaptor.embed.probe/1"
HARDNESS_NAMES = {int(h): h.name.lower() for h in Hardness if h != Hardness.RIGID}  # 0 hard, 1 medium, 2 soft
RAW_POOL = 8
"""cells a side of the mean-pooled semantic patch the raw-pixel reference probe reads"""


@dataclasses.dataclass
class ProbeConfig:
    """Embedding quality check settings (``vertiadaptor embed probe`` flags)."""

    samples: int = 1500
    """logged poses drawn from the train-split worlds, and as many from the unseen worlds"""
    seed: int = 0
    """seed of the pose draw (and of the held-out world when the dataset has no val/test split)"""
    l2: float = 1e-3
    """L2 penalty on the probe weights (standardised inputs, mean cross-entropy loss)"""
    max_iter: int = 500
    """L-BFGS iterations of each probe fit"""

    def __post_init__(self):
        if self.samples < 2:
            raise ConfigError(f"samples must be >= 2, got {self.samples}", field="samples")
        if not (self.l2 >= 0 and np.isfinite(self.l2)):
            raise ConfigError(f"l2 must be finite and >= 0, got {self.l2}", field="l2")
        if self.max_iter < 1:
            raise ConfigError(f"max_iter must be >= 1, got {self.max_iter}", field="max_iter")
        with validate.of_field("seed"):
            validate.seed(self.seed, "seed")


# ---- reconstructions -----------------------------------------------------------------------------------
@torch.no_grad()
def encode_and_reconstruct(model: SWAE, patches: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Raw patches (see ``SWAE.preprocess``) -> (codes (B, latent) float32, per-sample mean squared
    reconstruction error (B,) float64 in normalised units, normalised input (B, C, S, S))."""
    x = model.preprocess(patches)
    recon, z = model(x)
    mse = ((recon.double() - x.double()) ** 2).mean(dim=(1, 2, 3))
    return z.float(), mse, x


class ClassStats:
    """Running per-class sums: reconstruction MSE, and per-pixel sums of x and x^2 (for the
    within-class variance that ``mse_rel`` divides by)."""

    def __init__(self):
        self.n = np.zeros(NUM_CLASSES, np.int64)
        self.mse = np.zeros(NUM_CLASSES)
        self.sx: dict[int, np.ndarray] = {}
        self.sxx: dict[int, np.ndarray] = {}

    def add(self, labels: np.ndarray, mse: np.ndarray, x: np.ndarray) -> None:
        """labels (B,), per-sample mse (B,), normalised input x (B, C, S, S)."""
        for c in np.unique(labels):
            m = labels == c
            xc = x[m].astype(np.float64)
            self.n[c] += int(m.sum())
            self.mse[c] += float(mse[m].sum())
            self.sx[c] = self.sx.get(c, 0.0) + xc.sum(0)
            self.sxx[c] = self.sxx.get(c, 0.0) + (xc ** 2).sum(0)

    def table(self) -> dict:
        """{class name: {n, mse, mse_rel}} for the classes seen, then ``all``."""
        out = {}
        for c in np.flatnonzero(self.n):
            out[CLASS_NAMES[c]] = {"n": int(self.n[c]), "mse": float(self.mse[c] / self.n[c]),
                                   "mse_rel": _rel(self.mse[c] / self.n[c], self.sx[c], self.sxx[c], self.n[c])}
        total = int(self.n.sum())
        if total:
            sx = sum(self.sx.values())
            sxx = sum(self.sxx.values())
            out["all"] = {"n": total, "mse": float(self.mse.sum() / total),
                          "mse_rel": _rel(float(self.mse.sum() / total), sx, sxx, total)}
        return out


def _rel(mse: float, sx: np.ndarray, sxx: np.ndarray, n: int) -> float | None:
    var = float(np.mean(np.maximum(sxx / n - (sx / n) ** 2, 0.0)))
    return float(mse / var) if var > 1e-12 else None


def reconstruction_by_class(model: SWAE, patches: torch.Tensor, labels) -> dict:
    """Per-class reconstruction error of ``model`` on raw ``patches`` with class ids ``labels`` (B,):
    {class name: {n, mse, mse_rel}} and ``all`` (ClassStats.table)."""
    stats = ClassStats()
    _, mse, x = encode_and_reconstruct(model, patches)
    stats.add(np.asarray(labels).astype(np.int64), mse.cpu().numpy(), x.float().cpu().numpy())
    return stats.table()


# ---- worlds, poses and labels --------------------------------------------------------------------------
def _checkpoint_worlds(encoder: TerrainEncoder) -> dict[str, list[str]]:
    out = {}
    for name, path in (("elevation", encoder.elevation_ckpt), ("semantic", encoder.semantic_ckpt)):
        try:
            meta = json.loads((path / "model.json").read_text())
        except (OSError, ValueError):
            meta = {}
        out[name] = list(meta.get("train_worlds", []))
    return out


def probe_worlds(store: DatasetStore, seed: int = 0, avoid: Sequence[str] = ()) -> HeldOut:
    """(probe train worlds, unseen worlds, where the unseen ones come from): ``dataset.splits.held_out_worlds``
    preferring the test split, then the val split, else one train world held out (drawn with ``seed`` among
    those not in ``avoid`` when there are any); InputError for a dataset of one world."""
    split = held_out_worlds(store, (TEST, VALIDATION), seed, avoid)
    if not split.unseen:
        raise InputError("the probe needs unseen worlds: a test or val split, or at least two train worlds",
                         store.path)
    return split


def sample_poses(store: DatasetStore, worlds: Sequence[str], n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """World -> poses (k, 6): ``n`` finite logged poses drawn without replacement, uniform over all
    finite poses of ``worlds`` (all of them when there are fewer)."""
    pools: dict[str, list[np.ndarray]] = {w: [] for w in worlds}
    for eid, a in sorted(store.episode_attrs().items()):
        if a["world"] in pools:
            p = store.episode(eid).pose
            pools[a["world"]].append(p[np.isfinite(p).all(-1)])
    names = sorted(w for w in pools if pools[w])
    if not names:
        raise InputError(f"no logged poses in worlds {sorted(worlds)}", store.path)
    flat = [np.concatenate(pools[w]) for w in names]
    sizes = np.array([len(f) for f in flat])
    total = int(sizes.sum())
    pick = np.sort(rng.choice(total, size=min(n, total), replace=False))
    which = np.searchsorted(np.cumsum(sizes), pick, side="right")
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    return {names[k]: flat[k][pick[which == k] - starts[k]] for k in np.unique(which)}


def centre_xy(poses: np.ndarray, patch: PatchConfig) -> np.ndarray:
    """World xy (B, 2) of the patch sample ``[S // 2, S // 2]`` (the centre cell ``embed show`` labels)."""
    o = (patch.size // 2 - (patch.size - 1) / 2) * patch.cell_m
    c, s = np.cos(poses[:, 5]), np.sin(poses[:, 5])
    return np.stack([poses[:, 0] + (c - s) * o, poses[:, 1] + (s + c) * o], -1)


@torch.no_grad()
def collect_samples(store: DatasetStore, encoder: TerrainEncoder, poses_by_world: dict[str, np.ndarray]) -> dict:
    """Codes, labels and per-class reconstruction statistics at the given poses.

    Returns {"elevation" (N, 64), "semantic" (N, 64) float32 codes, "raw" (N, 3 RAW_POOL^2) the
    mean-pooled normalised semantic patch, "cls" (N,) class under the
    vehicle, "hardness" (N,) (-1: rigid or no label), "world" (N,) world names, "disagreements"
    (samples whose world patch class differs from the cutter's centre class), "recon":
    {"elevation": ClassStats, "semantic": ClassStats}}.
    """
    out = {"elevation": [], "semantic": [], "raw": [], "cls": [], "hardness": [], "world": []}
    stats = {"elevation": ClassStats(), "semantic": ClassStats()}
    disagreements = 0
    sem_patch = encoder.semantic.config.patch
    for key in sorted(poses_by_world):
        world = store.world(key)
        poses_all = poses_by_world[key]
        name = store.world_meta(key).get("name", key)
        for start in range(0, len(poses_all), encoder.batch_size):
            poses = poses_all[start:start + encoder.batch_size]
            elev, rgb = encoder.patches(world, torch.from_numpy(poses))
            ce, cs = encoder.cutters(world)
            lab = (cs or ce).classes(poses)
            c = lab.shape[-1] // 2
            cls = lab[:, c, c].cpu().numpy().astype(np.int64)
            phys_cls, _, hard = world.surface_at(centre_xy(poses, sem_patch))
            agree = phys_cls.astype(np.int64) == cls
            disagreements += int((~agree).sum())
            hard = np.where(agree & IS_DEFORMABLE[cls], hard.astype(np.int64), -1)
            for modality, model, patches in (("elevation", encoder.elevation, elev),
                                             ("semantic", encoder.semantic, rgb)):
                z, mse, x = encode_and_reconstruct(model, patches.to(encoder.device))
                out[modality].append(z.cpu().numpy())
                stats[modality].add(cls, mse.cpu().numpy(), x.float().cpu().numpy())
                if modality == "semantic":
                    out["raw"].append(F.adaptive_avg_pool2d(x.float(), RAW_POOL).flatten(1).cpu().numpy())
            out["cls"].append(cls)
            out["hardness"].append(hard)
            out["world"].append(np.array([name] * len(poses)))
        encoder._cutters.clear()  # one world's maps in memory at a time
    res: dict = {k: np.concatenate(v) for k, v in out.items()}
    res["disagreements"] = disagreements
    res["recon"] = stats
    return res


def _class_counts(cls: np.ndarray) -> dict[str, int]:
    return {CLASS_NAMES[c]: int(n) for c, n in enumerate(np.bincount(cls, minlength=NUM_CLASSES)) if n}


def probe_embeddings(store: DatasetStore, encoder: TerrainEncoder, config: ProbeConfig | None = None,
                     train_worlds: Sequence[str] | None = None, unseen_worlds: Sequence[str] | None = None) -> dict:
    """The quality check of the module docstring; a JSON-able dict.

    ``train_worlds`` / ``unseen_worlds`` (world hashes) override the split layout. Over 60 lines: it is the
    docstring's six steps in order, most of its length the result's fields.
    """
    config = config or ProbeConfig()
    swae_worlds = _checkpoint_worlds(encoder)
    if train_worlds is not None and unseen_worlds is not None:
        train_w, unseen_w, how = list(train_worlds), list(unseen_worlds), "given"
    else:
        train_w, unseen_w, how = probe_worlds(store, config.seed, swae_worlds["semantic"])
        if train_worlds is not None or unseen_worlds is not None:
            train_w, unseen_w = list(train_worlds or train_w), list(unseen_worlds or unseen_w)
            how += " (partly given)"
    if set(train_w) & set(unseen_w):
        raise InputError(f"probe train and unseen worlds overlap: {sorted(set(train_w) & set(unseen_w))}", store.path)
    rng = np.random.default_rng([config.seed, 2024])
    train = collect_samples(store, encoder, sample_poses(store, train_w, config.samples, rng))
    unseen = collect_samples(store, encoder, sample_poses(store, unseen_w, config.samples, rng))
    names = dict(enumerate(CLASS_NAMES))
    kw = {"l2": config.l2, "max_iter": config.max_iter, "test_groups": unseen["world"]}
    sem_class = probe_report(train["semantic"], train["cls"], unseen["semantic"], unseen["cls"], names, **kw)
    elev_class = probe_report(train["elevation"], train["cls"], unseen["elevation"], unseen["cls"], names, **kw)
    raw_class = probe_report(train["raw"], train["cls"], unseen["raw"], unseen["cls"], names, **kw)
    mt, mu = train["hardness"] >= 0, unseen["hardness"] >= 0
    if not mt.any():
        sem_hard = {"skipped": "no deformable samples with a hardness label on the train worlds"}
    elif not mu.any():
        sem_hard = {"skipped": "no deformable samples with a hardness label on the unseen worlds"}
    else:
        sem_hard = probe_report(train["semantic"][mt], train["hardness"][mt], unseen["semantic"][mu],
                                unseen["hardness"][mu], HARDNESS_NAMES, config.l2, config.max_iter,
                                unseen["world"][mu])

    def world_names(keys):
        return [store.world_meta(k).get("name", k) for k in sorted(keys)]

    seen_by_swae = sorted(set(unseen_w) & (set(swae_worlds["elevation"]) | set(swae_worlds["semantic"])))
    return {
        "schema": SCHEMA,
        "dataset": str(store.path),
        "semantic_class_accuracy": sem_class["accuracy"],
        "semantic_class_accuracy_seen_classes": sem_class["accuracy_seen_labels"],
        "semantic_class_ceiling": sem_class["ceiling"],
        "semantic_class_majority": sem_class["majority_accuracy"],
        "semantic_hardness_accuracy": sem_hard.get("accuracy"),
        "raw_pixel_class_accuracy": raw_class["accuracy"],
        "elevation_class_accuracy": elev_class["accuracy"],
        "elevation_class_accuracy_seen_classes": elev_class["accuracy_seen_labels"],
        "samples_train": len(train["cls"]),
        "samples_unseen": len(unseen["cls"]),
        "checkpoints": {m: {"path": str(getattr(encoder, f"{m}_ckpt")), "step": int(getattr(encoder, m).step),
                            "sha256": encoder.hashes[m]} for m in ("elevation", "semantic")},
        "worlds": {"train": world_names(train_w), "unseen": world_names(unseen_w), "unseen_from": how,
                   "unseen_in_swae_training": world_names(seen_by_swae)},
        "samples": {"train": len(train["cls"]), "unseen": len(unseen["cls"]),
                    "train_per_class": _class_counts(train["cls"]), "unseen_per_class": _class_counts(unseen["cls"]),
                    "hardness_train": int(mt.sum()), "hardness_unseen": int(mu.sum()),
                    "label_disagreements": {"train": train["disagreements"], "unseen": unseen["disagreements"]}},
        "config": dataclasses.asdict(config),
        "probes": {"semantic_class": sem_class, "semantic_hardness": sem_hard, "elevation_class": elev_class,
                   "raw_pixel_class": raw_class},
        "reconstruction": {
            "units": "per-pixel MSE of the SWAE reconstruction in normalised units (elevation: "
                     "(height - centre height) / elevation_scale_m; semantic: RGB / 255); mse_rel = MSE / "
                     "the class's own per-pixel variance",
            "elevation_scale_m": float(encoder.elevation.config.elevation_scale_m),
            "unseen": {m: unseen["recon"][m].table() for m in ("elevation", "semantic")},
            "train": {m: train["recon"][m].table() for m in ("elevation", "semantic")}},
    }
