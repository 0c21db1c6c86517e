"""Simulator speed on low / medium / high worlds: physics steps per second and real-time factor.

Each level: one world (the procedural generator when importable, else a noisy
plane fallback), driven with the paper's sinusoid exploration for a fixed
simulated time per run (episodes restarted from the world's start points when
one ends early); the median over runs is reported. One core (the process is
single-threaded). Prints a table, then ONE JSON object as the last stdout line
with rtf_low / rtf_medium / rtf_high and steps_per_s_* (and writes it with --out).

    python benchmarks/sim_speed.py [--seconds 30] [--runs 3] [--size 129] [--kind mixed] [--cone elliptic]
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

from vertiadaptor.devices import describe_machine
from vertiadaptor.sim import SimConfig, SinusoidExploration, Simulator, drive
from vertiadaptor.worlds.synthetic import plane_world

NOISE_M = {"low": 0.05, "medium": 0.15, "high": 0.3}


def make_world(level: str, kind: str, size_m: float, seed: int):
    try:
        from vertiadaptor.worlds.generate import generate_world

        return generate_world(level, kind=kind, seed=seed, size_m=size_m), "generate_world"
    except ImportError:
        pass
    import dataclasses

    from scipy.ndimage import gaussian_filter

    w = plane_world(size_m, 0.1)
    rng = np.random.default_rng(seed)
    h = gaussian_filter(rng.standard_normal(w.heights.shape), 8.0)
    h = NOISE_M[level] * h / (h.std() + 1e-12)
    return dataclasses.replace(w, heights=(h - h.min()).astype(np.float32), level=level,
                               name=f"noisy-plane-{level}"), "plane+noise fallback"


def starts(world, k: int) -> list[tuple[float, float, float]]:
    if len(world.start_goal):
        out = []
        for (sx, sy, _), (gx, gy, _) in world.start_goal.tolist():
            out.append((sx, sy, float(np.arctan2(gy - sy, gx - sx))))
        return [out[i % len(out)] for i in range(k)]
    return [(0.0, 0.0, 0.0)] * k


def bench_level(level: str, args) -> dict:
    t0 = time.perf_counter()
    world, source = make_world(level, args.kind, args.size, args.seed)
    gen_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    cfg = SimConfig(cone=args.cone)
    sim = Simulator(world, cfg)
    build_s = time.perf_counter() - t0
    rng = np.random.default_rng(args.seed)
    start_list = starts(world, 1000)
    rtfs, sps, outcomes, si = [], [], [], 0
    for _ in range(args.runs):
        sim_s = wall_s = 0.0
        while sim_s < args.seconds - 1e-9:
            traj = drive(world, SinusoidExploration.sample(rng), args.seconds - sim_s, start=start_list[si], sim=sim)
            si += 1
            sim_s += traj.sim_seconds
            wall_s += traj.wall_s
            outcomes.append(traj.outcome)
            if traj.sim_seconds == 0:
                break
        rtfs.append(sim_s / wall_s)
        sps.append(sim_s / cfg.timestep_s / wall_s)
    return {"level": level, "world": world.name, "source": source, "n": world.n, "generate_s": gen_s,
            "build_s": build_s, "rtf": statistics.median(rtfs), "steps_per_s": statistics.median(sps),
            "rtf_runs": rtfs, "outcomes": {o: outcomes.count(o) for o in sorted(set(outcomes))}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=30.0, help="simulated seconds per run")
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--size", type=float, default=129.0, help="world size, m")
    p.add_argument("--kind", default="mixed", choices=["rigid", "deformable", "mixed"])
    p.add_argument("--cone", default="elliptic", choices=["elliptic", "pyramidal"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = p.parse_args(argv)
    rows = [bench_level(lv, args) for lv in ("low", "medium", "high")]
    print(f"{'level':8} {'world':28} {'n':>5} {'build s':>8} {'steps/s':>9} {'rtf':>6}  outcomes")
    for r in rows:
        print(f"{r['level']:8} {r['world'][:28]:28} {r['n']:5d} {r['build_s']:8.3f} {r['steps_per_s']:9.0f} "
              f"{r['rtf']:6.1f}  {r['outcomes']}")
    result = {"benchmark": "sim_speed", "machine": describe_machine(torch.device("cpu"))}
    result.update({f"rtf_{r['level']}": round(r["rtf"], 2) for r in rows})
    result.update({f"steps_per_s_{r['level']}": round(r["steps_per_s"]) for r in rows})
    result.update({"seconds": args.seconds, "runs": args.runs, "kind": args.kind, "cone": args.cone,
                   "size_m": args.size, "source": rows[0]["source"],
                   "outcomes": {r["level"]: r["outcomes"] for r in rows}})
    line = json.dumps(result)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(line + "\n")
    print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
