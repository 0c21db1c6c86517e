"""Adaptation time of VA on 281 transitions, its FLOP rate against the matmul peak, and one evaluation of
the integrated bases, in fp32 and (where the CPU multiplies it in hardware) bf16.

Per VA configuration (``demo``: k = 12, h = 221, the demo's training preset; ``paper``: k = 24, h = 313):
va_adapt_s: ``VA.adapt(examples)`` (finite checks, chunked Gram accumulation in balanced chunks of at most
256 transitions, 141 + 140 for 281, Cholesky solve), fp32. basis_forward_s: ``VA.basis_increments`` on
the same samples at once (the RK4 step of all k networks, nothing else). Untrained weights (timing only).
cv_adapt_s / rollout_adapt_s: the same adaptation with the ridge chosen on the buffer by
cross-validation, and with ``ROLLOUT_STEPS`` Levenberg-Marquardt iterations on the buffer's rollout MSE after
the solve (``*_to_adapt_ratio``: against va_adapt_s). Medians over interleaved repeats; the ratio is of the
two medians of this run.

``gauss_newton``: one Levenberg-Marquardt iteration of the rollout fit (``models/adaptation/rollout_fit.py``: the
damped k x k solve and the trial rollout with its Jacobian; the first step's increments, at the logged
poses, computed once beforehand as the fit does), on two buffers of the same size: ``trajectories`` (the
timed buffer above: 29 trajectories of 10 transitions, so few windows of ``adaptation.rollout_horizon`` steps) and
``drive`` (one contiguous drive: floor(281 / T) windows). ``gflop``: the bases on the rollouts' states (W
windows x (T - 1) steps x the bases' FLOPs a sample); ``peak_fraction`` against the fp32 matmul peak at the
rollout's own shapes (every layer at W rows), bounded as above. Target: ``GAUSS_NEWTON_TARGET_S``.

``basis_gflop``: the bases' work over the buffer (``matmul_peak.basis_flops_per_sample`` x samples: 4
RK4 stages x k networks x 2 sum(in x out)); ``achieved_gflops = basis_gflop / va_adapt_s``;
``peak_fraction`` against the fp32 matmul peak over the adaptation's own shapes (every layer at the
chunks' rows, ``matmul_peak.py``), timed before and after, the best of both, raised to the achieved rate
where that was faster (``peak_raised``), so no fraction exceeds 1; the same in process CPU time
(``*_cpu_time``: with more than one thread it sums the threads).

``bf16`` (per model; skipped with the reason in ``bf16_skipped`` where the CPU only emulates bf16, unless
``--force-bf16``): the same adaptation with ``adaptation.precision = "bf16"`` (the bases' products in bf16, the
sums and solve float64), its forward, its Gauss-Newton steps, their rates against the bf16 peak at the same
shapes and ``speedup`` over fp32 (ratio of this run's medians); ``meets_target``: the demo VA's adaptation
within ``BF16_TARGET_S``. ``--quick``: 5 repeats. Last stdout line: one JSON object.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys

import torch
from matmul_peak import MODELS, basis_flops_per_sample, best_of, bounded_peak, layer_shapes, matmul_peak, times_s

from vertiadaptor.dataset import SyntheticFamily
from vertiadaptor.devices import describe_machine, emulated_bf16_reason
from vertiadaptor.models import VA
from vertiadaptor.models.adaptation.rollout_fit import (INITIAL_DAMPING, RolloutWindows, damped_step, first_increments,
                                                        linearise)
from vertiadaptor.models.basis import StackedMLP
from vertiadaptor.models.normalization import estimate_stats
from vertiadaptor.models.tuning_grids import ROLLOUT_STEPS

TARGET_RATIO = 1.3
"""va_adapt_s at most this times basis_forward_s"""
GAUSS_NEWTON_TARGET_S = 0.05
"""seconds of one Levenberg-Marquardt iteration of the rollout fit at most this"""
BF16_TARGET_S = 0.010
"""seconds of one demo-VA adaptation in bf16 on 2 cores of a CPU with AMX or Zen 5's AVX512-BF16 at most this
(0.025 on Zen 4, whose bf16 units are half as wide)"""
VARIANTS = {"cv": {"rule": "cv"}, "rollout": {"rollout_steps": ROLLOUT_STEPS}}
"""the adaptation options beside the paper's solve, timed the same way (``*_adapt_s``, ``*_to_adapt_ratio``)"""


def adaptation_rows(samples: int, chunk_cap: int) -> set[int]:
    """Rows of the matmuls of one adaptation (``VA.inner_products``' balanced chunks) and of the all-at-once
    forward (tiles of ``StackedMLP.inference_tile``)."""
    chunks = -(-samples // chunk_cap)
    step = -(-samples // chunks)
    tile = StackedMLP.inference_tile
    return {step, samples - (chunks - 1) * step, min(samples, tile)} | (
        {samples % tile} if samples > tile and samples % tile else set())


def gauss_newton_step(model: VA, buffer):
    """One Levenberg-Marquardt iteration on ``buffer``'s rollout windows from the least-squares coefficients
    (a closure, the bases in the model's ``adaptation.precision`` as ``VA.adapt`` runs them), and the windows."""
    windows = RolloutWindows.of(buffer, model.config.adaptation.rollout_horizon, model.config.reads_history)
    with torch.no_grad(), model.adaptation_autocast():
        alpha = model.adapt(buffer).alpha
        first = first_increments(model.pose_increments, windows)
        current = linearise(model.pose_increments, alpha, windows, first)

    def step():
        with torch.no_grad(), model.adaptation_autocast():
            return linearise(model.pose_increments, alpha + damped_step(current, INITIAL_DAMPING), windows, first)
    return step, windows


def timed(fns: dict, repeats: int, device: torch.device) -> dict[str, list[float]]:
    """Wall seconds of each of ``fns`` (name -> closure), ``repeats`` interleaved rounds after 3 warm-up ones."""
    for _ in range(3):
        for fn in fns.values():
            fn()
    out = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            out[name].append(times_s(fn, 1, device, warmup=lambda: None)[0][0])
    return out


def gauss_newton_row(step_times: list[float], windows, config, dtype: torch.dtype, device) -> dict:
    """One Gauss-Newton step's row: its median time over ``step_times`` on ``windows``, the bases' GFLOP and
    their rate against the ``dtype`` peak at the rollout's shapes (every layer at W rows), bounded as above."""
    W, T = windows.control.shape[:2]
    step_s, gflop = statistics.median(step_times), basis_flops_per_sample(config) * W * (T - 1) / 1e9
    peak, _ = bounded_peak(matmul_peak(layer_shapes([config], {W}), dtype, device, 10), [gflop / step_s])
    tag = "bf16" if dtype == torch.bfloat16 else "fp32"
    return {"windows": W, "horizon": T, "step_s": step_s, "step_min_s": min(step_times), "gflop": gflop,
            "gflops": gflop / step_s, f"peak_gflops_{tag}": peak, "peak_fraction": gflop / step_s / peak,
            "meets_target": step_s <= GAUSS_NEWTON_TARGET_S}


def precision_row(model: VA, config, ex, steps: dict, shapes, samples: int, repeats: int, device) -> dict:
    """The bf16 adaptation of ``model``: its times, rates against the bf16 peak at ``shapes`` and Gauss-Newton
    steps (``steps``: buffer -> (step, windows) of the bf16 view)."""
    def forward():
        with torch.no_grad(), model.adaptation_autocast():
            return model.basis_increments(ex.pose, ex.control, ex.embedding)

    t = timed({"adapt": lambda: model.adapt(ex).alpha, "forward": forward,
               **{buffer: step for buffer, (step, _) in steps.items()}}, repeats, device)
    ad, fwd = statistics.median(t["adapt"]), statistics.median(t["forward"])
    gflop = basis_flops_per_sample(config) * samples / 1e9
    peak, raised = bounded_peak(matmul_peak(shapes, torch.bfloat16, device, 10), [gflop / ad])
    row = {"va_adapt_s": ad, "va_adapt_min_s": min(t["adapt"]), "basis_forward_s": fwd, "achieved_gflops": gflop / ad,
           "peak_gflops_bf16": peak, "peak_raised": raised, "peak_fraction": gflop / ad / peak,
           "gauss_newton": {buffer: gauss_newton_row(t[buffer], windows, config, torch.bfloat16, device)
                            for buffer, (_, windows) in steps.items()}}
    return row


def main() -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--samples", type=int, default=281)
    ap.add_argument("--models", default="demo,paper", help="comma-separated: demo, paper")
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--quick", action="store_true", help="5 repeats")
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--force-bf16", action="store_true", help="measure bf16 even where it is emulated")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    repeats = 5 if args.quick else args.repeats
    fam = SyntheticFamily(seed=0)
    train, _ = fam.splits(16, 4)
    stats = estimate_stats(train, torch.Generator().manual_seed(0), num_batches=1)
    b = train.sample(1, 29, 10, torch.Generator().manual_seed(1)).transitions()
    ex = b.slice(slice(0, args.samples))
    ex = type(ex)(ex.pose[0], ex.control[0], ex.embedding[0], ex.next_pose[0])
    assert len(ex) == args.samples, len(ex)
    drive = train.sample(1, 1, args.samples, torch.Generator().manual_seed(2)).transitions()
    drive = type(drive)(drive.pose[0], drive.control[0], drive.embedding[0], drive.next_pose[0])
    buffers = {"trajectories": ex, "drive": drive}
    device = torch.device("cpu")
    bf16_skipped = None if args.force_bf16 else emulated_bf16_reason(device)
    if bf16_skipped:
        print(f"skipping bf16: {bf16_skipped} (--force-bf16 measures it anyway)", file=sys.stderr)
    configs = {name: MODELS[name] for name in args.models.split(",")}
    shapes = {name: layer_shapes([c], adaptation_rows(args.samples, c.example_batch_size))
              for name, c in configs.items()}
    before = {name: matmul_peak(s, torch.float32, device, 10) for name, s in shapes.items()}
    rows = {}
    for name, config in configs.items():
        model = VA(config, stats).eval()

        def forward():
            with torch.no_grad():
                return model.basis_increments(ex.pose, ex.control, ex.embedding)

        def adapt():
            return model.adapt(ex).alpha

        variants = {rule: model.with_adaptation(dataclasses.replace(model.config.adaptation, **setting))
                    for rule, setting in VARIANTS.items()}
        steps = {buffer: gauss_newton_step(model, data) for buffer, data in buffers.items()}
        for _ in range(3):  # warm-up
            forward(), adapt(), *(v.adapt(ex) for v in variants.values()), *(s() for s, _ in steps.values())
        t_fwd, t_ad, cpu_ad, t_var = [], [], [], {rule: [] for rule in variants}
        t_gn = {buffer: [] for buffer in steps}
        for _ in range(repeats):
            t_fwd.append(times_s(forward, 1, device, warmup=lambda: None)[0][0])
            wall, cpu = times_s(adapt, 1, device, warmup=lambda: None)
            t_ad.append(wall[0]), cpu_ad.append(cpu[0])
            for rule, v in variants.items():
                t_var[rule].append(times_s(lambda v=v: v.adapt(ex).alpha, 1, device, warmup=lambda: None)[0][0])
            for buffer, (step, _) in steps.items():
                t_gn[buffer].append(times_s(step, 1, device, warmup=lambda: None)[0][0])
        fwd, ad, ad_cpu = statistics.median(t_fwd), statistics.median(t_ad), statistics.median(cpu_ad)
        gflop = basis_flops_per_sample(config) * args.samples / 1e9
        rows[name] = {"k": config.k, "hidden": config.hidden_dim, "layers": config.hidden_layers,
                      "va_adapt_s": ad, "va_adapt_cpu_s": ad_cpu, "basis_forward_s": fwd,
                      "va_to_forward_ratio": ad / fwd, "va_adapt_min_s": min(t_ad), "basis_forward_min_s": min(t_fwd),
                      "basis_gflop": gflop, "achieved_gflops": gflop / ad, "achieved_gflops_cpu_time": gflop / ad_cpu,
                      "meets_target": ad / fwd <= TARGET_RATIO,
                      **{f"{rule}_adapt_s": statistics.median(t) for rule, t in t_var.items()},
                      **{f"{rule}_to_adapt_ratio": statistics.median(t) / ad for rule, t in t_var.items()}}
        rows[name]["gauss_newton"] = {buffer: gauss_newton_row(t_gn[buffer], windows, config, torch.float32, device)
                                      for buffer, (_, windows) in steps.items()}
        if not bf16_skipped:
            low = model.with_adaptation(dataclasses.replace(model.config.adaptation, precision="bf16"))
            row = precision_row(low, config, ex, {buffer: gauss_newton_step(low, data) for buffer, data in
                                                  buffers.items()}, shapes[name], args.samples, repeats, device)
            row["speedup"] = ad / row["va_adapt_s"]
            row["meets_target"] = row["va_adapt_s"] <= BF16_TARGET_S if name == "demo" else None
            rows[name]["bf16"] = row
    for name, row in rows.items():
        peak = best_of(before[name], matmul_peak(shapes[name], torch.float32, device, 10))
        row["peak_gflops_fp32"], row["peak_raised"] = bounded_peak(peak, [row["achieved_gflops"]])
        row["peak_fraction"] = row["achieved_gflops"] / row["peak_gflops_fp32"]
        row["peak_gflops_fp32_cpu_time"], row["peak_raised_cpu_time"] = bounded_peak(
            peak, [row["achieved_gflops_cpu_time"]], "gflops_cpu_time")
        row["peak_fraction_cpu_time"] = row["achieved_gflops_cpu_time"] / row["peak_gflops_fp32_cpu_time"]
        row["peak_by_shape"], row["peak_passes"] = peak["by_shape"], peak["passes"]
    return {"benchmark": "adaptation", "machine": describe_machine(device), "load_average": os.getloadavg(),
            "samples": args.samples, "threads": torch.get_num_threads(), "repeats": repeats,
            "precisions": ["fp32"] + ([] if bf16_skipped else ["bf16"]), "bf16_skipped": bf16_skipped,
            "target_ratio": TARGET_RATIO, "gauss_newton_target_s": GAUSS_NEWTON_TARGET_S,
            "bf16_target_s": BF16_TARGET_S,
            "flops_counted": "bases only: 4 RK4 stages x k networks x 2 sum(in*out), first layer at its full "
                             "inputs, x samples", "models": rows}


if __name__ == "__main__":
    result = main()
    for name, r in result["models"].items():
        print(f"{name} (k {r['k']}, h {r['hidden']}): adapt {1e3 * r['va_adapt_s']:.1f} ms, forward "
              f"{1e3 * r['basis_forward_s']:.1f} ms, {r['basis_gflop']:.2f} GFLOP, {r['achieved_gflops']:.1f} GFLOP/s "
              f"= {r['peak_fraction']:.2f} of the fp32 peak {r['peak_gflops_fp32']:.1f} (CPU time: "
              f"{r['peak_fraction_cpu_time']:.2f}); cv {r['cv_to_adapt_ratio']:.1f}x, rollout fit "
              f"{r['rollout_to_adapt_ratio']:.1f}x the solve")
        for buffer, g in r["gauss_newton"].items():
            print(f"  one Gauss-Newton step, {buffer} ({g['windows']} windows x {g['horizon']}): "
                  f"{1e3 * g['step_s']:.1f} ms (target {1e3 * GAUSS_NEWTON_TARGET_S:.0f}), {g['gflop']:.2f} GFLOP, "
                  f"{g['gflops']:.1f} GFLOP/s = {g['peak_fraction']:.2f} of the peak at its shapes "
                  f"{g['peak_gflops_fp32']:.1f}")
        if "bf16" in r:
            low = r["bf16"]
            print(f"  bf16: adapt {1e3 * low['va_adapt_s']:.1f} ms ({low['speedup']:.1f}x fp32), "
                  f"{low['achieved_gflops']:.1f} GFLOP/s = {low['peak_fraction']:.2f} of the bf16 peak "
                  f"{low['peak_gflops_bf16']:.1f}; Gauss-Newton step " + ", ".join(
                      f"{buffer} {1e3 * g['step_s']:.1f} ms" for buffer, g in low["gauss_newton"].items()))
    print(json.dumps(result))
