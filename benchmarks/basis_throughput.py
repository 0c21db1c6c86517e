"""Throughput (samples x bases / s) of the stacked-weight basis vs a Python loop over k nn.Sequential MLPs.

Both evaluate the k = 24 networks [24, 313, 313, 313, 313, 6] on the same
(B, 24) input (one vector-field evaluation), fp32 and under
``torch.autocast('cpu', dtype=torch.bfloat16)``. Medians over repeats, for
several batch sizes; the headline keys are for ``--batch`` (default 256, the
adaptation mini-batch). bf16_max_rel_error: max |bf16 - fp32| over all outputs
divided by max |fp32| (relative to the output scale, since element-wise
relative errors are meaningless near zero). bf16 is skipped (the reason in
``bf16_skipped``) where the CPU only emulates it, unless ``--force-bf16``.
Last stdout line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import torch

from vertiadaptor.devices import describe_machine, emulated_bf16_reason
from vertiadaptor.models.basis import StackedMLP


def _time(fn, repeats: int) -> float:
    for _ in range(2):
        fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def main() -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--k", type=int, default=24)
    ap.add_argument("--hidden", type=int, default=313)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--batches", type=int, nargs="*", default=[1, 16, 256, 2048])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--force-bf16", action="store_true", help="measure bf16 even where it is emulated")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cpu = torch.device("cpu")
    bf16_skipped = None if args.force_bf16 else emulated_bf16_reason(cpu)
    if bf16_skipped:
        print(f"skipping bf16: {bf16_skipped} (--force-bf16 measures it anyway)", file=sys.stderr)
    precisions = (("fp32", False),) + (() if bf16_skipped else (("bf16", True),))
    torch.manual_seed(0)
    stacked = StackedMLP(args.k, [24] + [args.hidden] * 4 + [6]).eval()
    loop = stacked.to_sequentials()
    rows = {}
    rel_err = 0.0
    for B in sorted(set(args.batches + [args.batch])):
        x = torch.randn(B, 24)
        reps = max(3, args.repeats if B <= 256 else args.repeats // 2)
        row = {}
        for tag, bf16 in precisions:
            def run_stacked():
                with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                    return stacked(x)

            def run_loop():
                with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                    return [net(x) for net in loop]

            ts, tl = _time(run_stacked, reps), _time(run_loop, reps)
            row[f"stacked_{tag}_per_s"] = B * args.k / ts
            row[f"loop_{tag}_per_s"] = B * args.k / tl
            row[f"speedup_vs_loop_{tag}"] = tl / ts
        with torch.no_grad():
            ref = stacked(x)
            for i, net in enumerate(loop[:3]):  # the two implementations agree
                assert torch.allclose(net(x), ref[i], atol=1e-4, rtol=1e-4)
            if not bf16_skipped:
                with torch.autocast("cpu", dtype=torch.bfloat16):
                    low = stacked(x).float()
                rel_err = max(rel_err, float((low - ref).abs().max() / ref.abs().max()))
                row["stacked_bf16_vs_fp32"] = row["stacked_bf16_per_s"] / row["stacked_fp32_per_s"]
        rows[B] = row
    head = rows[args.batch]
    return {"benchmark": "basis_throughput", "machine": describe_machine(cpu), "k": args.k, "hidden": args.hidden,
            "batch": args.batch, "threads": torch.get_num_threads(), "bf16_skipped": bf16_skipped,
            "speedup_vs_loop_fp32": head["speedup_vs_loop_fp32"],
            "speedup_vs_loop_bf16": head.get("speedup_vs_loop_bf16"),
            "bf16_max_rel_error": None if bf16_skipped else rel_err,
            "stacked_fp32_samples_bases_per_s": head["stacked_fp32_per_s"],
            "stacked_bf16_samples_bases_per_s": head.get("stacked_bf16_per_s"),
            "target_speedup": 10.0, "by_batch": rows}


if __name__ == "__main__":
    print(json.dumps(main()))
