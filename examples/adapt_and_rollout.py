"""Adapt a trained run on a drive and roll out candidate control sequences, as a planner would (docs/api.md).

    python examples/adapt_and_rollout.py --run RUN --data DATASET --episode ID [--seconds 28.1] [--out ADAPTED]
        [--device cpu|cuda] [--precision fp32|bf16|auto] [--samples 64] [--horizon 20]

Prints one JSON line: the window adapted on, the rollout's shape and its end poses' spread.
"""

from __future__ import annotations

import argparse
import json

import torch

from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.models import api


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True)
    parser.add_argument("--data", required=True)
    parser.add_argument("--episode", required=True)
    parser.add_argument("--seconds", type=float, default=28.1)
    parser.add_argument("--out", default=None, help="also save the adaptation here (an ADAPTED folder)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--precision", default="fp32")
    parser.add_argument("--samples", type=int, default=64)
    parser.add_argument("--horizon", type=int, default=20)
    args = parser.parse_args(argv)

    run = api.load(args.run, args.device)
    predictor, record = api.adapt_episode(run, args.data, args.episode, seconds=args.seconds, out=args.out)
    if args.out is not None:  # what a planner process would do: read the adaptation back
        _, predictor, _ = api.load_adapted(args.out, args.device)

    store = DatasetStore(args.data)
    episode = store.episode(args.episode)
    world = store.world(episode.attrs["world"])
    terrain = api.terrain_codes(run, world)  # the run's SWAEs on the episode's world
    start = torch.as_tensor(episode.pose[record["window"]["start_step"] + record["window"]["steps"]])
    generator = torch.Generator().manual_seed(0)
    controls = torch.stack([torch.rand(args.samples, args.horizon, generator=generator) * 2 - 1,
                            torch.rand(args.samples, args.horizon, generator=generator) * 2], -1)  # (K, H, 2)
    poses = api.rollout(predictor, start, controls, terrain, precision=args.precision)  # (K, H+1, 6)
    result = {"method": run.method, "window": record["window"], "poses": list(poses.shape),
              "end_xy_std_m": poses[:, -1, :2].std(0).tolist(), "finite": bool(torch.isfinite(poses).all())}
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
