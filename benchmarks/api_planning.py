"""The documented planner path beside ``benchmarks/mppi_speed.py``'s, at the same K, H and threads: ms per
planning step of ``plan.MPPI`` (medians of ``--repeats`` after one warm-up step).

Rows, in one run:

- ``mppi_speed``: what ``mppi_speed.py`` times: the demo VA (``VAConfig.preset("demo")``, random weights) over an
  embedding field of random codes;
- ``prior_random_field``: the shipped prior (``api.load("pretrained")``, the family-trained ``va-hist``) over the
  same random field: the model's own cost (its wider input: the previous step's motion and 2 commands);
- ``documented``: docs/api.md's path: the prior over ``api.terrain_field`` of a generated world (its SWAEs, a
  16 m x 16 m region at ``--field-spacing-m`` x ``--field-yaw-bins``), the previous pose and commands given.

``documented_vs_mppi_speed`` and ``documented_vs_prior_random_field`` are the ratios of the medians; the field's
build time is reported apart (``field_build_s``: done once per world, not per step). Last stdout line: one
JSON object.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from matmul_peak import times_s
from vertiadaptor.devices import describe_machine
from vertiadaptor.embed.field import EmbeddingField, FieldConfig
from vertiadaptor.models import VA, VAConfig, api
from vertiadaptor.plan import MPPI, MPPIConfig
from vertiadaptor.worlds import generate_world

REGION = (-8.0, 8.0, -8.0, 8.0)


def step_ms(predictor, field, samples: int, horizon: int, precision: str, repeats: int, **context) -> float:
    """Median wall ms of one ``MPPI.act`` from the region's centre towards a goal 6 m away (``context``: the
    previous pose and commands)."""
    pose, goal = torch.tensor([0.0, 0.0, 0.0, 0.05, -0.03, 0.2]), torch.tensor([6.0, 2.0])
    planner, short = (MPPI(predictor, field, REGION, MPPIConfig(samples=samples, horizon=h, precision=precision))
                      for h in (horizon, 1))
    wall, _ = times_s(lambda: planner.act(pose, goal, **context), repeats, torch.device("cpu"),
                      lambda: short.act(pose, goal, **context))
    return 1e3 * statistics.median(wall)


def main() -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--samples", type=int, default=256, help="K")
    ap.add_argument("--horizon", type=int, default=20, help="H")
    ap.add_argument("--repeats", type=int, default=3, help="timed planning steps per row")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--precision", default="fp32", choices=("auto", "fp32", "bf16"))
    ap.add_argument("--field-spacing-m", type=float, default=2.0)
    ap.add_argument("--field-yaw-bins", type=int, default=8)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    random_field = EmbeddingField(torch.randn(41, 41, 16, 128), -10.0, -10.0, 0.5)
    run = api.load("pretrained")
    prior = run.model.prior()
    world = generate_world("medium", "mixed", 0, size_m=24.0)
    field_config = FieldConfig(spacing_m=args.field_spacing_m, yaw_bins=args.field_yaw_bins, region=REGION)
    start = time.perf_counter()
    field = api.terrain_field(run, world, field_config)
    field_build_s = time.perf_counter() - start
    before = torch.tensor([-0.2, -0.05, 0.0, 0.05, -0.03, 0.2])
    commands = torch.tensor([[0.0, 1.0], [0.1, 1.2]])
    K, H, p, n = args.samples, args.horizon, args.precision, args.repeats
    rows = {"mppi_speed": step_ms(VA(VAConfig.preset("demo")).eval().prior(), random_field, K, H, p, n),
            "prior_random_field": step_ms(prior, random_field, K, H, p, n, previous_pose=before,
                                          previous_controls=commands),
            "documented": step_ms(prior, field, K, H, p, n, previous_pose=before, previous_controls=commands)}
    return {"benchmark": "api_planning", "machine": describe_machine(torch.device("cpu")),
            "threads": torch.get_num_threads(), "K": K, "H": H, "precision": p, "repeats": n,
            "model": run.method, "field_poses": int(field.codes[..., 0].numel()), "field_build_s": field_build_s,
            "ms_per_step": rows, "documented_vs_mppi_speed": rows["documented"] / rows["mppi_speed"],
            "documented_vs_prior_random_field": rows["documented"] / rows["prior_random_field"]}


if __name__ == "__main__":
    print(json.dumps(main()))
