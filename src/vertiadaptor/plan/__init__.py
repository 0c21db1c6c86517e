"""Planning: a batched MPPI over any adapted predictor (docs/planning.md).

Public surface::

    MPPI(predictor, terrain, bounds, MPPIConfig(), device)   the planner
    planner.act(pose (6,), goal (2,)|(3,)) -> control (2,)   then planner.plan, .last_cost, .rollouts
    planner.reset(), planner.set_predictor(predictor)         new trial, re-adapted model
    MPPIConfig, CostConfig                                    sampling settings, cost weights
    cost_terms, trajectory_cost                               the cost, per term and in total
    RecoveringPlanner(planner, RecoveryConfig())              takes over from a planner when the car is stuck
"""

from .costs import TERMS, CostConfig, cost_terms, trajectory_cost
from .mppi import MPPI, MPPIConfig, smooth_noise
from .recovery import RecoveringPlanner, RecoveryConfig

__all__ = ["MPPI", "MPPIConfig", "CostConfig", "TERMS", "cost_terms", "trajectory_cost", "smooth_noise",
           "RecoveringPlanner", "RecoveryConfig"]
