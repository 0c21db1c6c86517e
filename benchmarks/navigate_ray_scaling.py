"""Wall time of `navigate`'s routes as Ray tasks on a local Ray of 1 and then 2 CPUs.

The slow test's benchmark (tests/navigate/test_navigate_workers.py): one flat rigid 20 m world, the bicycle
only, ``--routes`` routes, K = 16, H = 6, ``--timing wait``. The Ray workers import the package before the
clock starts, so the time is the driving (each task loading its inputs included) and the parent reading the
trials back. Prints one JSON object as the last stdout line.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import ray
import torch

from vertiadaptor import cli
from vertiadaptor.devices import describe_machine
from vertiadaptor.worlds.world import World


def flat_world(size_m: float = 20.0, cell_m: float = 0.1) -> World:
    """A flat concrete world of ``size_m``, as tests/navigate/conftest.py draws it."""
    n, p = int(round(size_m / cell_m)) + 1, max(1, int(np.ceil(size_m / 8.0)))
    return World(heights=np.zeros((n, n), np.float32), patch_class=np.ones((p, p), np.uint8),
                 patch_friction=np.full((p, p), 0.85, np.float32), patch_hardness=np.full((p, p), -1, np.int8),
                 level="low", seed=3, name="flat", kind="rigid", cell_m=cell_m)


def _import_package() -> None:
    import vertiadaptor.navigate.commands  # noqa: F401


def drive_on_ray(worlds: Path, out: Path, routes: int, cpus: int) -> float:
    """Seconds of one `navigate --executor ray` of ``routes`` routes on a fresh local Ray of ``cpus`` CPUs."""
    ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False)
    try:
        ray.get([ray.remote(_import_package).remote() for _ in range(cpus)])
        argv = ["navigate", "--worlds", str(worlds), "--out", str(out), "--levels", "low", "--explore-s", "2",
                "--timeout-s", "12", "--timing", "wait", "--mppi.samples", "16", "--mppi.horizon", "6",
                "--no-figures", "--json", "--no-progress", "--trials", str(routes), "--executor", "ray"]
        t0 = time.perf_counter()
        if cli.main(argv) != 0:
            raise SystemExit("navigate failed")
        return time.perf_counter() - t0
    finally:
        ray.shutdown()


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--routes", type=int, default=2)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        flat_world().save(root / "worlds" / "flat")
        res: dict = {"benchmark": "navigate_ray_scaling", "machine": describe_machine(torch.device("cpu")),
                     "routes": args.routes}
        for cpus in (1, 2):
            res[f"wall_s_{cpus}_cpus"] = round(drive_on_ray(root / "worlds", root / f"ray{cpus}", args.routes, cpus), 1)
    res["speedup_2_cpus"] = round(res["wall_s_1_cpus"] / res["wall_s_2_cpus"], 2)
    print(json.dumps(res))
    return res


if __name__ == "__main__":
    main(sys.argv[1:])
