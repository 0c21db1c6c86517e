"""Terrain-encoding throughput (patches per second): cut + encode both modalities.

Run: ``python benchmarks/encode_speed.py [--batch 256] [--repeats 7] [--patch-size 128]
[--elevation CKPT --semantic CKPT] [--threads N] [--out results.json]``.

Without checkpoints, freshly initialised default SWAEs are timed (speed does not
depend on the weights; the bf16 error is then that of random weights — pass
trained checkpoints for the real accuracy cost). Measures, median of
``repeats`` batches after one warm-up, on a default-size (1291^2) random world:

- ``patches_per_s``: ``TerrainEncoder.encode_poses`` (cut both + encode both), fp32
- ``patches_per_s_bf16``: the same under bfloat16 autocast
- ``encode_only_per_s`` / ``encode_only_per_s_bf16``: both networks on pre-cut patches
- ``cut_only_per_s``: ``PatchCutter.both``
- ``bf16_rel_error``: ||codes_bf16 - codes_fp32|| / ||codes_fp32|| (Frobenius)

(the bf16 keys are skipped, the reason in ``bf16_skipped``, where the CPU only
emulates bf16, unless ``--force-bf16``)

and the estimated wall time to encode a paper-scale dataset (600k samples).
Prints a table and, as the LAST stdout line, one JSON object.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from patch_speed import random_world  # noqa: E402

from vertiadaptor.dataset.patches import PatchConfig  # noqa: E402
from vertiadaptor.devices import describe_machine, emulated_bf16_reason  # noqa: E402
from vertiadaptor.embed.encoding import TerrainEncoder  # noqa: E402
from vertiadaptor.embed.swae import SWAE, SWAEConfig, save_swae  # noqa: E402

PAPER_SAMPLES = 600_000


def _median_rate(fn, batches, repeats: int, n: int) -> float:
    """``n`` items per call / median seconds of ``fn(batches[1 + k])`` after a warm-up call."""
    fn(batches[0])
    times = []
    for k in range(repeats):
        t = time.perf_counter()
        fn(batches[1 + k])
        times.append(time.perf_counter() - t)
    return n / statistics.median(times)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--patch-size", type=int, default=128)
    ap.add_argument("--elevation", type=Path)
    ap.add_argument("--semantic", type=Path)
    ap.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch default)")
    ap.add_argument("--out", type=Path)
    ap.add_argument("--force-bf16", action="store_true", help="measure bf16 even where it is emulated")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    cpu = torch.device("cpu")
    bf16_skipped = None if args.force_bf16 else emulated_bf16_reason(cpu)
    if bf16_skipped:
        print(f"skipping bf16: {bf16_skipped} (--force-bf16 measures it anyway)", file=sys.stderr)

    tmp = None
    if args.elevation is None or args.semantic is None:
        tmp = tempfile.TemporaryDirectory()
        patch = PatchConfig(size=args.patch_size)
        args.elevation = save_swae(SWAE(SWAEConfig("elevation", patch, elevation_scale_m=1.0)), Path(tmp.name) / "e")
        args.semantic = save_swae(SWAE(SWAEConfig("semantic", patch)), Path(tmp.name) / "s")
    world = random_world()
    rng = np.random.default_rng(0)
    lim = world.half_m * 0.9
    poses = np.zeros((args.repeats + 1, args.batch, 6))
    poses[..., :2] = rng.uniform(-lim, lim, poses.shape[:2] + (2,))
    poses[..., 2] = rng.uniform(-1, 1, poses.shape[:2])
    poses[..., 5] = rng.uniform(-np.pi, np.pi, poses.shape[:2])
    batches = list(torch.from_numpy(poses))

    res: dict = {"benchmark": "encode_speed", "machine": describe_machine(cpu), "batch": args.batch,
                 "patch_size": args.patch_size, "threads": torch.get_num_threads(), "repeats": args.repeats,
                 "trained_weights": tmp is None, "bf16_skipped": bf16_skipped}
    for precision in ("fp32",) if bf16_skipped else ("fp32", "bf16"):
        enc = TerrainEncoder(args.elevation, args.semantic, precision=precision, batch_size=args.batch)
        sfx = "_bf16" if precision == "bf16" else ""
        res["patches_per_s" + sfx] = _median_rate(lambda p: enc.encode_poses(world, p), batches, args.repeats,
                                                  args.batch)
        pre = [enc.patches(world, p) for p in batches]
        res["encode_only_per_s" + sfx] = _median_rate(lambda ab: enc.encode_patches(*ab), pre, args.repeats,
                                                      args.batch)
        if precision == "fp32":
            cutter = enc.cutters(world)[0]
            res["cut_only_per_s"] = _median_rate(cutter.both, batches, args.repeats, args.batch)
            fp32_codes = enc.encode_patches(*pre[0])
        else:
            bf_codes = enc.encode_patches(*pre[0])
            res["bf16_rel_error"] = float((bf_codes - fp32_codes).norm() / fp32_codes.norm())
            res["bf16_max_abs_error"] = float((bf_codes - fp32_codes).abs().max())
    res["paper_samples"] = PAPER_SAMPLES
    res["paper_encode_min"] = PAPER_SAMPLES / res["patches_per_s"] / 60
    if not bf16_skipped:
        res["paper_encode_min_bf16"] = PAPER_SAMPLES / res["patches_per_s_bf16"] / 60
    if tmp is not None:
        tmp.cleanup()

    print(f"encode speed, B = {args.batch}, {args.patch_size}x{args.patch_size}, {res['threads']} threads, "
          f"median of {args.repeats}")
    bf16 = (lambda key, fmt: "" if bf16_skipped else format(res[key], fmt))
    print(f"{'':28}{'fp32':>10}{'bf16':>10}   patches/s")
    print(f"{'cut + encode (both)':28}{res['patches_per_s']:>10.0f}{bf16('patches_per_s_bf16', '>10.0f')}")
    print(f"{'encode only (both nets)':28}{res['encode_only_per_s']:>10.0f}{bf16('encode_only_per_s_bf16', '>10.0f')}")
    print(f"{'cut only (both)':28}{res['cut_only_per_s']:>10.0f}")
    print(f"600k samples: {res['paper_encode_min']:.1f} min fp32" + ("" if bf16_skipped else
          f", {res['paper_encode_min_bf16']:.1f} min bf16; bf16 relative code error {res['bf16_rel_error']:.2e}"))
    line = json.dumps(res)
    if args.out is not None:
        args.out.write_text(line + "\n")
    print(line)
    return res


if __name__ == "__main__":
    main()
