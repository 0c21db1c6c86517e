"""Planning: a batched MPPI over any adapted predictor (docs/planning.md).

Public surface::

    MPPI(predictor, terrain, bounds, MPPIConfig(), device)   the planner
    planner.act(pose (6,), goal (2,)|(3,)) -> control (2,)   then planner.plan, .last_cost, .rollouts
    planner.reset(), planner.set_predictor(predictor)         new trial, re-adapted model
    MPPIConfig, CostConfig                                    sampling settings, cost weights
    cost_terms, trajectory_cost                               the cost, per term and in total
"""

from .costs import TERMS, CostConfig, cost_terms, trajectory_cost
from .mppi import MPPI, MPPIConfig, smooth_noise

__all__ = ["MPPI", "MPPIConfig", "CostConfig", "TERMS", "cost_terms", "trajectory_cost", "smooth_noise"]
