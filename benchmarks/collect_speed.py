"""Collection throughput (simulated s per wall s, 1 and 2 workers) and patch rate.

Generates a few full-size worlds (129 m, one per level), collects the same
episode plan into fresh stores with 1 and then 2 local worker processes, and
reports the median over repeats; then the patch extraction rate of
``patch_speed.patch_rate``. Prints one JSON object as the last stdout line.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

from patch_speed import patch_rate  # a sibling script: benchmarks/ is sys.path[0] when run

from vertiadaptor.collect.collector import CollectConfig, collect
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.devices import describe_machine
from vertiadaptor.parallel import LocalExecutor
from vertiadaptor.worlds import World, generate_world


def throughput(worlds: list[tuple[Path, World]], cfg: CollectConfig, workers: int, root: Path, tag: str) -> float:
    """Simulated seconds per wall second of one collection into a fresh store (world writing included)."""
    store = DatasetStore(root / f"{tag}.zarr", create=True)
    t0 = time.perf_counter()
    last = None
    for last in collect(store, worlds, cfg, LocalExecutor(workers)):
        pass
    return last["sim_s"] / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes-per-world", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--size-m", type=float, default=129.0)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        worlds = []
        for level in ("low", "medium", "high"):
            w = generate_world(level, "mixed", 0, size_m=args.size_m)
            worlds.append((w.save(root / level), w))
        res: dict = {"benchmark": "collect_speed", "machine": describe_machine(torch.device("cpu")),
                     "worlds": len(worlds), "episodes": len(worlds) * args.episodes_per_world,
                     "seconds_per_episode": args.seconds, "repeats": args.repeats}
        for workers in (1, 2):
            rates = [throughput(worlds, CollectConfig(args.episodes_per_world, args.seconds, seed=r), workers, root,
                                f"w{workers}-r{r}") for r in range(args.repeats)]
            res[f"sim_s_per_wall_s_{workers}"] = round(statistics.median(rates), 1)
            res[f"sim_s_per_wall_s_{workers}_runs"] = [round(r, 1) for r in rates]
        res["speedup_2_workers"] = round(res["sim_s_per_wall_s_2"] / res["sim_s_per_wall_s_1"], 2)
        res["patches_per_s"] = round(patch_rate(worlds[1][1]), 1)
        hours_100_worlds = 100 * 10 * 60 / res["sim_s_per_wall_s_2"] / 3600
        res["paper_scale_wall_h_2_workers"] = round(hours_100_worlds, 2)
    print(f"collection: {res['sim_s_per_wall_s_1']} sim-s/s (1 worker), {res['sim_s_per_wall_s_2']} (2 workers); "
          f"patches: {res['patches_per_s']}/s; 100 worlds x 10 min: {res['paper_scale_wall_h_2_workers']} h")
    print(json.dumps(res))
    return res


if __name__ == "__main__":
    main(sys.argv[1:])
