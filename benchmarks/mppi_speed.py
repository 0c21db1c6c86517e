"""Planning speed of the batched MPPI with VA dynamics: ms per planning step, and FLOP/s against the
machine's batched-matmul peak measured in the same run.

Configurations: K in {256, 512} samples x H in {16, 20} steps x VA at k = 24 / h = 313 (the paper's)
and k = 12 / h = 221 (the demo's, ``VAConfig.preset("demo")``) x fp32 and bf16 (autocast; skipped, with
the reason in ``bf16_skipped``, where the hardware only emulates bf16, unless ``--force-bf16``). ``--quick``:
K = 256, H = 16 only. Each planning step (``MPPI.act``) rolls out K samples plus the optimised nominal
plan over H steps, with terrain codes looked up at the predicted poses in an embedding field of random
codes (the lookup is part of the time). The models are untrained (random weights): speed does not
depend on the weights' values.

FLOPs count the bases only (``matmul_peak.basis_flops_per_sample``: 4 RK4 stages x k networks x 2
sum(in x out), the first layer at its full 24 inputs), times (K + 1) H model steps; the embedding
compressors, the pose composition, the field lookup and the costs are not counted. ``achieved_gflops =
flops / median time``; ``peak_fraction = achieved / peak`` of the same dtype, the peak being the fastest
``torch.bmm`` over the planner's own matmul shapes (every layer of both VAs at the rows it runs: tiles of
at most 256 samples and the 1-row nominal plan; ``matmul_peak.py``), timed before and after the planning
steps, the best of both; where a configuration still ran faster than that (timing noise on a shared
machine) its rate is the peak and ``peak_raised`` says so, so no fraction exceeds 1. ``peak_fraction``
at the top level is the best configuration's. Planning steps: medians of ``--repeats`` after one
warm-up step with the same K and one step of horizon (every model step has the same shapes). Beside
the wall clock, every time is also taken in process CPU time
(``cpu_ms_per_step``, ``peak_fraction_cpu_time`` against the peak in the same clock): on a shared
machine that is what the work costs when the process does not get a whole core (with one thread; with
more it sums the threads). Last stdout line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys

import torch

from matmul_peak import MODELS, basis_flops_per_sample, best_of, bounded_peak, layer_shapes, matmul_peak, times_s
from vertiadaptor.devices import describe_machine, emulated_bf16_reason, select_device
from vertiadaptor.embed.field import EmbeddingField
from vertiadaptor.models import VA
from vertiadaptor.models.basis import StackedMLP
from vertiadaptor.plan import MPPI, MPPIConfig

def planner_rows(samples: int) -> set[int]:
    """Rows of the planner's matmuls: the samples in tiles of at most ``StackedMLP.inference_tile``, and the
    nominal plan's 1-row rollout."""
    tile = StackedMLP.inference_tile
    return {min(samples, tile), 1} | ({samples % tile} if samples > tile and samples % tile else set())


def main() -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="K = 256, H = 16 only")
    ap.add_argument("--repeats", type=int, default=3, help="timed planning steps per configuration")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto")
    ap.add_argument("--force-bf16", action="store_true", help="measure bf16 even where it is emulated")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = select_device(args.device)
    torch.manual_seed(0)
    samples, horizons = ((256,), (16,)) if args.quick else ((256, 512), (16, 20))
    bf16_skipped = None if args.force_bf16 else emulated_bf16_reason(device)
    dtypes = {"fp32": torch.float32} | ({} if bf16_skipped else {"bf16": torch.bfloat16})
    if bf16_skipped:
        print(f"skipping bf16: {bf16_skipped} (--force-bf16 measures it anyway)", file=sys.stderr)
    shapes = layer_shapes(MODELS.values(), set().union(*map(planner_rows, samples)))
    before = {tag: matmul_peak(shapes, dtype, device, 10) for tag, dtype in dtypes.items()}
    field = EmbeddingField(torch.randn(41, 41, 16, 128, device=device), -10.0, -10.0, 0.5)
    pose = torch.tensor([0.0, 0.0, 0.0, 0.05, -0.03, 0.2])
    goal = torch.tensor([8.0, 3.0])
    rows = []
    for name, va_config in MODELS.items():
        model = VA(va_config).to(device).eval()
        flops = basis_flops_per_sample(va_config)
        for tag in dtypes:
            predictor = model.prior()
            for K in samples:
                for H in horizons:
                    planner, short = (MPPI(predictor, field, (-10.0, 10.0, -10.0, 10.0),
                                           MPPIConfig(samples=K, horizon=h, precision=tag), device) for h in (H, 1))
                    seconds, cpu_seconds = map(statistics.median, times_s(
                        lambda: planner.act(pose, goal), args.repeats, device, lambda: short.act(pose, goal)))
                    gflop = flops * (K + 1) * H / 1e9
                    rows.append({"model": name, "k": va_config.k, "hidden": va_config.hidden_dim, "dtype": tag,
                                 "K": K, "H": H, "ms_per_step": 1e3 * seconds, "hz": 1.0 / seconds,
                                 "cpu_ms_per_step": 1e3 * cpu_seconds, "gflop_per_step": gflop,
                                 "achieved_gflops": gflop / seconds,
                                 "achieved_gflops_cpu_time": gflop / cpu_seconds})
    peaks = {tag: best_of(before[tag], matmul_peak(shapes, dtype, device, 10)) for tag, dtype in dtypes.items()}
    raised = {}
    for tag in dtypes:
        mine = [r for r in rows if r["dtype"] == tag]
        for key, rate, fraction in (("gflops", "achieved_gflops", "peak_fraction"),
                                    ("gflops_cpu_time", "achieved_gflops_cpu_time", "peak_fraction_cpu_time")):
            peaks[tag][key], raised[f"{tag}_{key}"] = bounded_peak(peaks[tag], (r[rate] for r in mine), key)
            for r in mine:
                r[fraction] = r[rate] / peaks[tag][key]
    best = max(rows, key=lambda r: r["peak_fraction"])
    best_cpu = max(rows, key=lambda r: r["peak_fraction_cpu_time"])
    return {"benchmark": "mppi_speed", "machine": describe_machine(device), "device": str(device),
            "threads": torch.get_num_threads(), "quick": args.quick, "repeats": args.repeats,
            "bf16_skipped": bf16_skipped,
            "flops_counted": "bases only: 4 RK4 stages x k networks x 2 sum(in*out), first layer at 24 inputs, "
                             "x (K+1) H model steps (K samples + the nominal plan's rollout)",
            "peak_gflops": {tag: p["gflops"] for tag, p in peaks.items()},
            "peak_gflops_cpu_time": {tag: p["gflops_cpu_time"] for tag, p in peaks.items()},
            "peak_by_shape": {tag: p["by_shape"] for tag, p in peaks.items()},
            "peak_passes": {tag: p["passes"] for tag, p in peaks.items()}, "peak_raised": raised,
            "peak_fraction": best["peak_fraction"], "best": best,
            "peak_fraction_cpu_time": best_cpu["peak_fraction_cpu_time"], "best_cpu_time": best_cpu,
            "target_peak_fraction": 0.5,
            "best_hz_at_K512_H20": max((r["hz"] for r in rows if (r["K"], r["H"]) == (512, 20)), default=None),
            "configs": rows}


if __name__ == "__main__":
    print(json.dumps(main()))
