"""Patch-cutting throughput (patches per second) on a default-size world.

Run: ``python benchmarks/patch_speed.py [--batch 256] [--repeats 7] [--device cpu]
[--out results.json]``. Prints a table and, as the LAST stdout line, one JSON
object with ``patches_per_s`` (elevation + RGB) and ``patches_per_s_elevation``.
Other benchmarks import :func:`patch_rate` and :func:`random_world` from here.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from scipy.ndimage import gaussian_filter

from vertiadaptor.dataset.patches import PatchConfig, PatchCutter
from vertiadaptor.devices import describe_machine
from vertiadaptor.worlds.classes import IS_DEFORMABLE, NUM_CLASSES, Hardness
from vertiadaptor.worlds.world import World


def random_world(n: int = 1291, cell_m: float = 0.1, patch_m: float = 8.0, seed: int = 0) -> World:
    """A random mixed world of n x n cells: smoothed-noise hills (~2 m), random
    class per patch, random hardness on deformable patches. No generator needed."""
    rng = np.random.default_rng(seed)
    h = gaussian_filter(rng.standard_normal((n, n)), 30.0, mode="reflect")
    h = (2.0 * h / h.std()).astype(np.float32)
    p = max(1, int((n - 1) * cell_m // patch_m))
    cls = rng.integers(0, NUM_CLASSES, (p, p))
    hard = np.where(IS_DEFORMABLE[cls], rng.integers(0, 3, (p, p)), int(Hardness.RIGID))
    return World(heights=h, patch_class=cls, patch_friction=np.full((p, p), 0.6), patch_hardness=hard,
                 level="medium", seed=seed, name=f"random-{n}-{seed}", kind="mixed", cell_m=cell_m,
                 patch_m=patch_m, source="synthetic")


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def patch_rate(world: World, config: PatchConfig | None = None, batch: int = 256, repeats: int = 7,
               modality: str = "both", device: str = "cpu", seed: int = 0) -> float:
    """Median patches per second cutting ``batch`` random poses inside ``world``
    (``modality``: "both", "elevation" or "semantic"), after one warm-up batch.
    The cutter (world tensors) is built once, outside the timing."""
    cutter = PatchCutter(world, config, device=device, max_batch=max(batch, 1))
    fn = {"both": cutter.both, "elevation": cutter.elevation, "semantic": cutter.semantic}[modality]
    rng = np.random.default_rng(seed)
    lim = world.half_m * 0.9
    poses = np.zeros((repeats + 1, batch, 6))
    poses[..., :2] = rng.uniform(-lim, lim, (repeats + 1, batch, 2))
    poses[..., 2] = rng.uniform(-1, 1, (repeats + 1, batch))
    poses[..., 5] = rng.uniform(-np.pi, np.pi, (repeats + 1, batch))
    poses = torch.from_numpy(poses).to(cutter.device)
    times = []
    for k in range(repeats + 1):
        _sync(cutter.device)
        t0 = time.perf_counter()
        fn(poses[k])
        _sync(cutter.device)
        if k:  # k = 0 is the warm-up
            times.append(time.perf_counter() - t0)
    return batch / statistics.median(times)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--cell-m", type=float, default=0.1)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON result here")
    args = ap.parse_args(argv)
    world = random_world()
    config = PatchConfig(size=args.size, cell_m=args.cell_m)
    res = {"benchmark": "patch_speed", "machine": describe_machine(torch.device("cpu")),
           "batch": args.batch, "size": args.size, "cell_m": args.cell_m, "world_n": world.n,
           "device": args.device, "torch_threads": torch.get_num_threads(), "repeats": args.repeats}
    for key, modality in (("patches_per_s", "both"), ("patches_per_s_elevation", "elevation"),
                          ("patches_per_s_semantic", "semantic")):
        res[key] = round(patch_rate(world, config, args.batch, args.repeats, modality, args.device), 1)
    for key in ("patches_per_s", "patches_per_s_elevation", "patches_per_s_semantic"):
        print(f"{key:26s} {res[key]:10.1f}  ({1e3 * args.batch / res[key]:.1f} ms per batch of {args.batch})")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps(res))
    return res


if __name__ == "__main__":
    main(sys.argv[1:])
