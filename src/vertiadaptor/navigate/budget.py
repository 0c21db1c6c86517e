"""A fixed planning budget: the MPPI sample count K sized so that a planning step takes about B ms on this machine.

``size_samples`` times ``steps`` planning steps (after one untimed warm-up) at the configured K, takes their
median m ms and sets K' = floor(K B / m), clamped to [``MIN_SAMPLES``, K]: a planning step's cost grows about in
proportion to K (K x H model steps), so K' takes about B ms. K is the most: a method faster than the budget
keeps its configured K (scaling up would extrapolate from a step whose fixed overhead is most of it, and plan
with more samples than the planner was set up for). Then K' is timed the same way, so the record says how
close to B it came (a step's fixed overhead does not shrink with K, so a scaled-down step can take longer than B).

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
    with K samples (``plan.MPPI`` over the method's predictor in the benchmark). Returns the record: ``budget_ms``,
    ``configured_samples`` and its median ``configured_ms``, the chosen ``samples`` and their median ``ms``,
    ``steps`` timed each."""
    if configured < 1 or steps < 1 or not budget_ms > 0:
        raise ConfigError(f"sizing K needs configured K >= 1, steps >= 1, budget > 0; got {configured}, {steps}, "
                          f"{budget_ms}")
    measured = time_steps(planner_at(configured), pose, goal, steps, clock)
    # 1e-9: a ratio that is whole but for the clock's float subtraction counts as whole
    scaled = math.floor(configured * budget_ms / measured + 1e-9) if measured > 0 else configured
    samples = max(min(scaled, configured), min(MIN_SAMPLES, configured))
    at_samples = measured if samples == configured else time_steps(planner_at(samples), pose, goal, steps, clock)
    return {"budget_ms": budget_ms, "configured_samples": configured, "configured_ms": measured,
            "samples": samples, "ms": at_samples, "steps": steps}

