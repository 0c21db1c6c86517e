"""Plan with pytorch_mppi over an adapted run and its embedding field (docs/api.md, "Planning with your own MPPI").

    pip install pytorch-mppi
    python examples/plan_with_pytorch_mppi.py --run out/demo/runs/va-s0 --data out/demo/data.zarr --episode ID
        [--seconds 28.1] [--goal-m 8] [--samples 256] [--horizon 20] [--steps 10] [--spacing-m 0.5]
        [--yaw-bins 32] [--margin-m 6] [--device cpu|cuda]

Adapts the run on the episode's first seconds, builds the run's embedding field around the straight line from
the window's last pose to a goal ``--goal-m`` ahead, and plans ``--steps`` control steps towards it, each action
applied to the model itself (no simulator). Prints one JSON line: the field's lattice size and build time, the
distance to the goal before and after, the poses and actions, and the mean planning time per step.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import torch
from pytorch_mppi import MPPI

from vertiadaptor.control import SPEED_RANGE_MPS
from vertiadaptor.dataset.contract import COMMAND_HISTORY
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.models import api


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True)
    parser.add_argument("--data", required=True)
    parser.add_argument("--episode", required=True)
    parser.add_argument("--seconds", type=float, default=28.1)
    parser.add_argument("--goal-m", type=float, default=8.0)
    parser.add_argument("--samples", type=int, default=256)
    parser.add_argument("--horizon", type=int, default=20)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--spacing-m", type=float, default=0.5)
    parser.add_argument("--yaw-bins", type=int, default=32)
    parser.add_argument("--margin-m", type=float, default=6.0)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args(argv)

    run = api.load(args.run, args.device)
    predictor, record = api.adapt_episode(run, args.data, args.episode, seconds=args.seconds)
    store = DatasetStore(args.data)
    episode = store.episode(args.episode)
    world = store.world(episode.attrs["world"])
    now = record["window"]["start_step"] + record["window"]["steps"]  # the pose the window ends at
    pose = torch.as_tensor(episode.pose[now], dtype=torch.float32)
    before = torch.as_tensor(episode.pose[now - 1], dtype=torch.float32)
    commands = torch.zeros(COMMAND_HISTORY, 2)
    recent = torch.as_tensor(episode.control[max(now - COMMAND_HISTORY, 0):now], dtype=torch.float32)
    commands[COMMAND_HISTORY - len(recent):] = recent
    heading = float(pose[5])
    goal = pose[:2] + args.goal_m * torch.tensor([math.cos(heading), math.sin(heading)])
    h = world.half_m
    goal = goal.clamp(-h, h)

    xs, ys = sorted((float(pose[0]), float(goal[0]))), sorted((float(pose[1]), float(goal[1])))
    region = (max(-h, xs[0] - args.margin_m), min(h, xs[1] + args.margin_m),
              max(-h, ys[0] - args.margin_m), min(h, ys[1] + args.margin_m))
    started = time.perf_counter()
    field = api.terrain_field(run, world, api.FieldConfig(args.spacing_m, args.yaw_bins, region))
    build_s = time.perf_counter() - started

    dynamics = api.MPPIDynamics(predictor, field)
    target = goal.to(args.device)

    def running_cost(state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:  # (K, nx), (K, 2) -> (K,)
        return torch.linalg.vector_norm(dynamics.pose(state)[:, :2] - target, dim=-1)

    torch.manual_seed(0)  # pytorch_mppi samples from torch's global generator
    planner = MPPI(dynamics, running_cost, nx=dynamics.nx, noise_sigma=torch.diag(torch.tensor([0.25, 1.0])),
                   num_samples=args.samples, horizon=args.horizon, lambda_=1.0, device=args.device,
                   u_min=torch.tensor([-1.0, SPEED_RANGE_MPS[0]]), u_max=torch.tensor([1.0, SPEED_RANGE_MPS[1]]),
                   U_init=torch.zeros(args.horizon, 2))
    state = dynamics.state(pose, before, commands).to(args.device)
    poses, actions, planning_s = [pose.tolist()], [], 0.0
    for _ in range(args.steps):
        started = time.perf_counter()
        action = planner.command(state)
        planning_s += time.perf_counter() - started
        state = dynamics(state[None], action[None])[0]  # the model stands in for the robot
        poses.append(dynamics.pose(state).tolist())
        actions.append(action.tolist())
    distance = lambda p: math.dist(p[:2], goal.tolist())  # noqa: E731
    result = {"method": run.method, "nx": dynamics.nx,
              "field": {"poses": 0 if field is None else int(field.codes[..., 0].numel()), "region": region,
                        "build_s": build_s},
              "goal": goal.tolist(), "distance_m": [distance(poses[0]), distance(poses[-1])], "poses": poses,
              "actions": actions, "plan_s_per_step": planning_s / max(args.steps, 1)}
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
