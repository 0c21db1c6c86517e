"""A fixed planning budget: the MPPI sample count K sized so that a planning step takes about B ms on this machine.

``size_samples`` times ``steps`` planning steps (after one untimed warm-up) at the configured K and at a probe
size K / ``PROBE_DIVISOR`` and fits the medians with the affine cost m(K) = a + b K: a is what a step costs
whatever K (dispatch, the terrain lookups, the weighting), b the cost of one more sample. Then
K' = floor((B - a) / b), clamped to [``MIN_SAMPLES``, K], and K' is timed the same way, so the record says how
close to B it came. A cost proportional to K (a = 0) would be the simpler rule; measured on a busy 2-core CPU it
chose K = 62 of 512 for a 20 ms budget and took 91 ms, because a is most of a small step. When a alone exceeds B
no K meets the budget: K' is the minimum and the record says ``reachable: false``. K is the most: a method faster
than the budget keeps its configured K (more samples than the planner was set up for are not planned).

The benchmark sizes K once per method and output folder (``benchmark.size_budgets``) with the planner factory
of ``navigate``'s command, ``plan.MPPI`` at K samples.
"""

from __future__ import annotations

import math
import statistics
import time
from typing import Callable

import torch

from ..errors import ConfigError
from .trial import Planner

MIN_SAMPLES = 8
"""the fewest samples a budget sizes K to"""
PROBE_DIVISOR = 8
"""the second timed size is K / PROBE_DIVISOR (at least MIN_SAMPLES)"""


def time_steps(planner: Planner, pose: torch.Tensor, goal: torch.Tensor, steps: int,
               clock: Callable[[], float] = time.perf_counter) -> float:
    """Median wall ms of ``steps`` planning steps of ``planner`` from world pose ``(6,)`` towards goal ``(2,)``,
    after one untimed warm-up step (each step warm-starts from the one before, as in a trial)."""
    planner.reset()
    planner.act(pose, goal, previous_pose=pose)
    times = []
    for _ in range(steps):
        t0 = clock()
        planner.act(pose, goal, previous_pose=pose)
        times.append(1e3 * (clock() - t0))
    return statistics.median(times)


def size_samples(planner_at: Callable[[int], Planner], configured: int, budget_ms: float, pose: torch.Tensor,
                 goal: torch.Tensor, steps: int = 5, clock: Callable[[], float] = time.perf_counter) -> dict:
    """K for a planning step of about ``budget_ms`` (module docstring). ``planner_at(K)``: a fresh planner
    with K samples (``plan.MPPI`` over the method's predictor in the benchmark). Returns the record:
    ``budget_ms``, ``configured_samples`` and its median ``configured_ms``, ``probe_samples`` and
    ``probe_ms``, the fit's ``fixed_ms`` (a) and ``per_sample_ms`` (b), ``reachable``, the chosen ``samples``
    and their median ``ms``, ``steps`` timed each."""
    if configured < 1 or steps < 1 or not budget_ms > 0:
        raise ConfigError(f"sizing K needs configured K >= 1, steps >= 1, budget > 0; got {configured}, {steps}, "
                          f"{budget_ms}")
    floor_k = min(MIN_SAMPLES, configured)
    measured = time_steps(planner_at(configured), pose, goal, steps, clock)
    probe = max(configured // PROBE_DIVISOR, floor_k)
    probe_ms = measured if probe == configured else time_steps(planner_at(probe), pose, goal, steps, clock)
    per_sample = (measured - probe_ms) / (configured - probe) if configured > probe else 0.0
    per_sample = max(per_sample, 0.0)
    fixed = measured - per_sample * configured
    if measured <= budget_ms:
        samples = configured
    elif per_sample <= 0 or fixed >= budget_ms:
        samples = floor_k
    else:  # 1e-9: a ratio that is whole but for the clock's float subtraction counts as whole
        samples = max(min(math.floor((budget_ms - fixed) / per_sample + 1e-9), configured), floor_k)
    known = {configured: measured, probe: probe_ms}
    at_samples = known[samples] if samples in known else time_steps(planner_at(samples), pose, goal, steps, clock)
    return {"budget_ms": budget_ms, "configured_samples": configured, "configured_ms": measured,
            "probe_samples": probe, "probe_ms": probe_ms, "fixed_ms": fixed, "per_sample_ms": per_sample,
            "reachable": fixed < budget_ms or measured <= budget_ms, "samples": samples, "ms": at_samples,
            "steps": steps}
