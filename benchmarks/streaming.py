"""Streaming accuracy on unseen worlds whose surface changes along the drive.

For each test world of a dataset, one logged episode (the evaluation
protocol's buffer episode, ``evaluate.protocol.load_eval_worlds``) is driven
through at 10 Hz with ``evaluate.streaming.stream_errors``: VA* adapted once on
the first ``--buffer`` transitions, VA-dagger (the last 5 s every 5 s) and
VA-double-dagger (RLS, ``--forgetting``, optional ``--detect-changes``), each
scored by the 8-step rollout MSE from every later step before it observes
that step. Class changes are the steps where the surface patch under the
vehicle changes class (``World.patch_class``). Reported per mode: the mean MSE
over all scored steps, over the ``--after`` steps following a class change,
and over the rest. ``--figure`` plots MSE over time per world with the
changes marked. Last stdout line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from vertiadaptor.dataset.splits import held_out_worlds
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.devices import describe_machine
from vertiadaptor.evaluate.protocol import EvalProtocol, load_eval_worlds
from vertiadaptor.evaluate.streaming import STREAM_MODES, stream_errors
from vertiadaptor.files import atomic_write
from vertiadaptor.models import RLSConfig, load_run


def class_changes(world, pose: np.ndarray) -> np.ndarray:
    """Steps t >= 1 where the surface class under pose t differs from that under pose t - 1."""
    pi, pj = world.patch_index(pose[:, :2])
    classes = world.patch_class[pi, pj]
    return np.flatnonzero(classes[1:] != classes[:-1]) + 1


def plot(rows: list[dict], run: str, out: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(rows), 1, figsize=(9, 2.4 * len(rows)), squeeze=False, sharex=True)
    for ax, row in zip(axes[:, 0], rows):
        t = (row["first_step"] + np.arange(len(row["series"]["rls"]))) * 0.1
        for mode in STREAM_MODES:
            ax.semilogy(t, row["series"][mode], label=mode, lw=1)
        for c in row["changes"]:
            ax.axvline(c * 0.1, color="k", ls=":", lw=0.8)
        ax.set_ylabel("8-step MSE [m², rad²]")
        ax.set_title(f"{row['world']} ({row['level']}); dotted: surface class changes", fontsize=9)
    axes[0, 0].legend(fontsize=8)
    axes[-1, 0].set_xlabel("time along the drive [s]")
    fig.suptitle(f"predict-then-update at 10 Hz: {run}", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.97))

    def write(path):
        fig.savefig(path, format="png", dpi=110)

    atomic_write(Path(out), write)
    plt.close(fig)


def main() -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--run", required=True, help="a trained va or va-vel run")
    ap.add_argument("--data", required=True)
    ap.add_argument("--embeddings", default="auto")
    ap.add_argument("--split", default="test")
    ap.add_argument("--buffer", type=int, default=50, help="transitions VA* (and RLS's start) is adapted on")
    ap.add_argument("--horizon", type=int, default=8)
    ap.add_argument("--max-steps", type=int, default=400, help="transitions of each drive used")
    ap.add_argument("--forgetting", type=float, default=0.98)
    ap.add_argument("--detect-changes", action="store_true")
    ap.add_argument("--after", type=int, default=20, help="steps after a class change counted as 'after'")
    ap.add_argument("--figure", default=None)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    store = DatasetStore(args.data)
    run = load_run(args.run)
    protocol = EvalProtocol(examples=args.buffer + args.horizon, max_horizon=args.horizon)
    worlds, skipped = load_eval_worlds(store, held_out_worlds(store, (args.split,)).held,
                                       store.resolve_embedding_key(args.embeddings), protocol)
    rls = RLSConfig(forgetting=args.forgetting, detect_changes=args.detect_changes)
    rows, t0 = [], time.perf_counter()
    for w in worlds:
        drive = w.buffer(None).slice(slice(0, args.max_steps))
        series = stream_errors(run.model, drive, args.buffer, args.horizon, rls)
        changes = class_changes(store.world(w.key), torch.cat([drive.pose, drive.next_pose[-1:]]).numpy())
        scored = args.buffer + np.arange(len(series["rls"]))
        near = np.zeros(len(scored), bool)
        for c in changes:
            near |= (scored >= c) & (scored < c + args.after)
        rows.append({"world": w.name, "level": w.level, "first_step": args.buffer, "changes": changes.tolist(),
                     "series": {m: s.tolist() for m, s in series.items()},
                     "mse": {m: float(s.mean()) for m, s in series.items()},
                     "mse_after_change": {m: float(s[near].mean()) if near.any() else None
                                          for m, s in series.items()},
                     "mse_elsewhere": {m: float(s[~near].mean()) if (~near).any() else None
                                       for m, s in series.items()}})
    if args.figure and rows:
        plot(rows, args.run, args.figure)

    def mean(key, mode):
        vals = [r[key][mode] for r in rows if r[key][mode] is not None]
        return float(np.mean(vals)) if vals else None

    summary = {key: {m: mean(key, m) for m in STREAM_MODES} for key in ("mse", "mse_after_change", "mse_elsewhere")}
    return {"benchmark": "streaming", "machine": describe_machine(torch.device("cpu")),
            "run": args.run, "method": run.method, "data": args.data,
            "buffer": args.buffer, "horizon": args.horizon, "forgetting": args.forgetting,
            "detect_changes": args.detect_changes, "worlds": [{k: v for k, v in r.items() if k != "series"}
                                                              for r in rows],
            "skipped": skipped, "wall_s": time.perf_counter() - t0, **summary}


if __name__ == "__main__":
    print(json.dumps(main()))
