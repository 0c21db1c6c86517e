"""Does adaptation identify the robot or the drive? Where VA's buffer coefficients vary.

For each VA-type run (``--runs``) and each problem of a dataset's worlds under the rotated other-drive protocol
(``evaluate.protocol.load_eval_worlds``: every long enough drive of a world is the buffer of one problem), the
coefficients adaptation fits on the buffer (``model.adapt``, the run's own adaptation settings). Reported per run,
by ``evaluate.ceiling.coefficient_spread`` (the ceiling study's diagnostic, without its costly sources): the
variance of the coefficients between the drives of one world (summed over the k coefficients, mean over worlds)
against the variance of the worlds' means (in a robot-family store each world has its own robot: between robots
and worlds; in a one-robot store: between worlds). A ratio near or above 1 says the coefficients follow the drive;
well below 1, the robot and the terrain. The variance of the means also holds the between-drive variance divided
by the drives a world has (about ``between_drives / drives_per_world``), which ``between_worlds_corrected``
subtracts.

Last stdout line: one JSON object (``machine`` says which CPU ran it).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from vertiadaptor.dataset.splits import held_out_worlds
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.devices import describe_machine
from vertiadaptor.evaluate.ceiling import coefficient_spread
from vertiadaptor.evaluate.protocol import EvalProtocol, load_eval_worlds
from vertiadaptor.models import load_run


def buffer_rows(run_dir: Path, problems: list, examples: int) -> list[dict]:
    """One row per problem: the run, the world's name and the coefficients ``alpha["buffer"]`` (k,) adaptation
    fits on the problem's buffer of ``examples`` transitions."""
    run = load_run(run_dir)
    model = run.model.eval()
    if not hasattr(model, "alpha_prior"):
        raise SystemExit(f"error: {run_dir}: not a VA-type run (method {run.method}): it has no coefficients")
    with torch.no_grad():
        return [{"run": str(run_dir), "world": w.name,
                 "alpha": {"buffer": model.adapt(w.buffer(examples)).alpha.tolist()}} for w in problems]


def main() -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--runs", type=Path, nargs="+", required=True, help="VA-type run directories")
    ap.add_argument("--data", type=Path, required=True, help="dataset store")
    ap.add_argument("--split", default="all", help="the split whose worlds are used (all: every world)")
    ap.add_argument("--examples", type=int, default=281, help="buffer transitions")
    args = ap.parse_args()
    torch.set_num_threads(1)
    store = DatasetStore(args.data)
    worlds = store.world_hashes() if args.split == "all" else list(held_out_worlds(store, (args.split,)).held)
    protocol = EvalProtocol(examples=args.examples, max_horizon=8)
    t0 = time.perf_counter()
    problems, skipped = load_eval_worlds(store, worlds, store.resolve_embedding_key("auto"), protocol)
    rows = [row for run_dir in args.runs for row in buffer_rows(run_dir, problems, protocol.examples)]
    spread = coefficient_spread(rows)
    if spread is not None:
        for entry in spread["per_run"].values():
            per_world = entry["drives"] / entry["worlds"]
            entry["between_worlds_corrected"] = entry["between_worlds"] - entry["between_drives"] / per_world
            entry["ratio"] = entry["between_drives"] / entry["between_worlds"] if entry["between_worlds"] > 0 else None
    return {"benchmark": "coefficient_spread", "machine": describe_machine(torch.device("cpu")),
            "data": str(args.data), "split": args.split, "examples": args.examples, "skipped": skipped,
            "spread": spread, "wall_s": time.perf_counter() - t0}


if __name__ == "__main__":
    print(json.dumps(main()))
