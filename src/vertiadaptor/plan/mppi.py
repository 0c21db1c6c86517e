"""Batched MPPI (model predictive path integral control) over any predictor of the shared interface.

One planning step (:meth:`MPPI.act`), K samples x H steps, all samples at once:

1. nominal plan U ``(H, 2)``: the previous optimised plan shifted by the control steps since it was made
   (``elapsed_steps``, 1 when the planner plans every step), its last control repeated (after
   :meth:`MPPI.reset`: zeros clamped to the control bounds);
2. noise eps ``(K, H, 2)``: standard normal, optionally low-passed along the horizon
   (:func:`smooth_noise`), times the per-channel sigma; sample 0 gets no noise, so the nominal plan
   is always one of the candidates;
3. controls v_k = clamp(U + eps_k, control_min, control_max);
4. rollout: poses_{t+1} = predictor.predict(poses_t, v_t, terrain(poses_t), poses_{t-1}), the
   terrain codes looked up at the *predicted* poses, poses_{-1} the ``previous_pose`` given to ``act``
   (velocity-aware models read the motion from it; pose-only ones ignore it), and the commands before
   step t the ``previous_controls`` given to ``act`` followed by v_0 .. v_{t-1} (models with a command
   history read the last n of them; the others ignore them). Without terrain: the
   predictor's own ``rollout`` with zero codes, so a model that carries state across steps, like the
   bicycle's speed lag, keeps it. The predictors compose their body-frame deltas into world poses
   (``frames.compose_body_delta``);
5. costs c_k (``costs.trajectory_cost``), weights w_k = exp(-(c_k - min c) / lambda) / sum;
6. new plan = sum_k w_k v_k (a convex combination, so inside the bounds); apply its first control.

The information-theoretic control term of Williams et al. (lambda U^T Sigma^-1 eps) is not used
(gamma = 0); control effort and smoothness are explicit cost terms instead. ``precision``
(``devices.Precision``, resolved once on the planner's device into ``MPPI.precision``): bf16 runs the
rollouts under bfloat16 autocast (world poses and costs stay float32). A planning step runs under
``torch.no_grad``, not ``torch.inference_mode``: autocast caches the bf16 copies of the weights for
the whole rollout only outside inference mode (measured: ~1.35x less CPU time for bf16 VA rollouts;
no difference in fp32).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import torch

from ..control import SPEED_RANGE_MPS
from ..dataset.contract import COMMAND_HISTORY, RAW_EMBED_DIM
from ..devices import Precision, precision_autocast, resolve_precision
from ..errors import ConfigError, DivergedError
from ..models.metrics import lookup_rollout
from ..models.predictor import Predictor
from .costs import CostConfig, trajectory_cost

Terrain = Callable[[torch.Tensor], torch.Tensor]
"""poses ``(..., 6)`` -> terrain codes ``(..., E)`` (e.g. ``embed.field.EmbeddingField``)"""


@dataclasses.dataclass(frozen=True)
class MPPIConfig:
    """Sampling and optimisation settings; controls are ``[steer, speed]`` (steer in [-1, 1], m/s)."""

    samples: int = 512
    """K, candidate control sequences per planning step (one of them the unperturbed nominal)"""
    horizon: int = 20
    """H, steps of dt = 0.1 s each"""
    noise_sigma: tuple[float, float] = (0.5, 1.0)
    """standard deviation of the control noise, [steer, speed (m/s)]"""
    temperature: float = 1.0
    """lambda: the cost difference (cost units) that makes a sample e times less likely"""
    control_min: tuple[float, float] = (-1.0, SPEED_RANGE_MPS[0])
    """lower control bounds [steer, speed]; default the simulator's"""
    control_max: tuple[float, float] = (1.0, SPEED_RANGE_MPS[1])
    """upper control bounds [steer, speed]; default the simulator's"""
    smoothing: float = 0.8
    """in [0, 1): AR(1) correlation of the noise between consecutive steps (0: white noise, with which the
    smoothness cost of the samples drowned the goal term on medium routes; docs/planning.md)"""
    precision: Precision = "fp32"
    """bf16: the rollouts under bfloat16 autocast (poses and costs stay float32); auto: bf16 where the device
    multiplies bf16 in hardware, else fp32"""
    seed: int = 0
    """seed of the noise generator (re-seeded by ``reset``)"""
    costs: CostConfig = dataclasses.field(default_factory=CostConfig)

    def __post_init__(self) -> None:
        if self.samples < 1 or self.horizon < 1:
            raise ConfigError(f"MPPI needs samples >= 1 and horizon >= 1, got {self.samples}, {self.horizon}")
        if len(self.noise_sigma) != 2 or not all(math.isfinite(s) and s >= 0 for s in self.noise_sigma):
            raise ConfigError(f"noise_sigma must be two finite values >= 0, got {self.noise_sigma}")
        if not (math.isfinite(self.temperature) and self.temperature > 0):
            raise ConfigError(f"temperature must be finite and > 0, got {self.temperature}")
        if len(self.control_min) != 2 or len(self.control_max) != 2 \
                or not all(lo <= hi for lo, hi in zip(self.control_min, self.control_max)):
            raise ConfigError(f"control bounds must be two values each with min <= max, got "
                              f"{self.control_min}, {self.control_max}")
        if not 0 <= self.smoothing < 1:
            raise ConfigError(f"smoothing must be in [0, 1), got {self.smoothing}")


def smooth_noise(noise: torch.Tensor, smoothing: float) -> torch.Tensor:
    """AR(1) low-pass of white noise ``(..., H, C)`` along H: n_0 = e_0, n_t = s n_{t-1} + sqrt(1 - s^2) e_t.

    Each step keeps unit variance for unit-variance input, and consecutive steps correlate by s."""
    if smoothing == 0:
        return noise
    gain = math.sqrt(1 - smoothing * smoothing)
    steps = [noise[..., 0, :]]
    for t in range(1, noise.shape[-2]):
        steps.append(smoothing * steps[-1] + gain * noise[..., t, :])
    return torch.stack(steps, -2)


class MPPI:
    """The planner (module docstring). ``act(pose, goal)`` returns the control to apply now and leaves
    ``plan`` ``(H, 2)`` (the optimised nominal sequence), ``last_cost`` (its cost, a float) and
    ``rollouts`` ``(H+1, 6)`` (its predicted poses) for inspection; those two are computed on first access
    after the step (with the predictor and the state of that step), so a control loop that never reads them
    does not pay the plan's own rollout (at K = 64 a 1-row rollout of H steps costs about a fifth of the K
    samples' one: its matmuls stream every weight for one row).

    predictor: any ``models.predictor.Predictor``; terrain: poses ``(..., 6)`` -> codes ``(..., E)``, or
    None for models that ignore the terrain (zeros of width ``RAW_EMBED_DIM`` are passed); bounds:
    ``(x_min, x_max, y_min, y_max)`` of the map in metres."""

    def __init__(self, predictor: Predictor, terrain: Terrain | None, bounds: tuple[float, float, float, float],
                 config: MPPIConfig = MPPIConfig(), device: str | torch.device = "cpu"):
        if len(bounds) != 4 or not (bounds[0] < bounds[1] and bounds[2] < bounds[3]):
            raise ConfigError(f"bounds must be (x_min, x_max, y_min, y_max) with min < max, got {bounds}")
        self.config, self.device = config, torch.device(device)
        self.precision = resolve_precision(config.precision, self.device)
        """the precision the rollouts run in, fp32 or bf16"""
        self.predictor, self.terrain = predictor, terrain
        self.bounds = tuple(float(b) for b in bounds)
        self._sigma = torch.tensor(config.noise_sigma, device=self.device)
        self._min = torch.tensor(config.control_min, device=self.device)
        self._max = torch.tensor(config.control_max, device=self.device)
        self._generator = torch.Generator(device=self.device)
        self.reset()

    def reset(self) -> None:
        """Forget the warm start and the last control, and restart the noise stream from the seed."""
        self._generator.manual_seed(self.config.seed)
        self._previous_control: torch.Tensor | None = None
        self.plan = torch.zeros(self.config.horizon, 2, device=self.device).clamp(self._min, self._max)
        self._planned: tuple | None = None
        self._rollouts: torch.Tensor | None = None
        self._last_cost = math.nan

    @property
    def rollouts(self) -> torch.Tensor | None:
        """The last plan's predicted poses ``(H+1, 6)`` (None before the first step)."""
        self._roll_out_plan()
        return self._rollouts

    @property
    def last_cost(self) -> float:
        """The last plan's cost (nan before the first step)."""
        self._roll_out_plan()
        return self._last_cost

    def _roll_out_plan(self) -> None:
        """Roll the last step's plan out and cost it, once, as that step would have (its predictor, start, goal
        and previous control)."""
        if self._planned is None:
            return
        predictor, x0, plan, before, commands, target, previous = self._planned
        self._planned = None
        with torch.no_grad():
            path = self._rollout(x0[None], plan[None], before, commands, predictor)
            cost = trajectory_cost(path, plan[None], target, self.bounds, self.config.costs, previous)[0]
        self._rollouts, self._last_cost = path[0], float(cost)

    def set_predictor(self, predictor: Predictor) -> None:
        """Plan with ``predictor`` from now on (e.g. re-adapted); the warm start is kept."""
        self.predictor = predictor

    def sample_noise(self) -> torch.Tensor:
        """Control noise ``(K, H, 2)`` from the planner's generator: smoothed, times sigma."""
        c = self.config
        white = torch.randn(c.samples, c.horizon, 2, generator=self._generator, device=self.device)
        return smooth_noise(white, c.smoothing) * self._sigma

    def act(self, pose: torch.Tensor, goal: torch.Tensor, noise: torch.Tensor | None = None,
            previous_pose: torch.Tensor | None = None,
            previous_controls: torch.Tensor | None = None, elapsed_steps: int = 1) -> torch.Tensor:
        """One planning step from world pose ``(6,)`` towards goal ``(2,)`` or ``(3,)`` (world xy(z), m):
        the control ``(2,)`` [steer, speed] to apply now, on the CPU. ``noise`` ``(K, H, 2)`` replaces the
        sampled noise (its sample 0 is ignored: that one is the nominal). ``previous_pose`` ``(6,)``: the
        world pose one control step before ``pose``, for velocity-aware predictors (None: at rest).
        ``previous_controls`` ``(n, 2)``: the commands applied before ``pose``, oldest first, for predictors
        with a command history (None: ``COMMAND_HISTORY`` zeros, at rest under a zero command); its last row is
        the control the smoothness cost starts from (None: the first control of the last plan).
        ``elapsed_steps``: control steps since the last call (the warm start moves on by as many).
        Raises ``DivergedError`` when every candidate's cost is non-finite."""
        c = self.config
        with torch.no_grad():
            x0 = torch.as_tensor(pose, dtype=torch.float32).to(self.device).reshape(-1)
            target = torch.as_tensor(goal, dtype=torch.float32).to(self.device).reshape(-1)
            before = None if previous_pose is None else \
                torch.as_tensor(previous_pose, dtype=torch.float32).to(self.device).reshape(-1)
            commands = torch.zeros(COMMAND_HISTORY, 2, device=self.device) if previous_controls is None else \
                torch.as_tensor(previous_controls, dtype=torch.float32).to(self.device)
            if x0.shape != (6,) or target.shape not in ((2,), (3,)) or (before is not None and before.shape != (6,)) \
                    or commands.dim() != 2 or commands.shape[-1] != 2:
                raise ValueError(f"act expects pose (6,), goal (2,) or (3,), previous_pose (6,) and previous_controls "
                                 f"(n, 2), got {tuple(x0.shape)}, {tuple(target.shape)}, "
                                 f"{None if before is None else tuple(before.shape)}, {tuple(commands.shape)}")
            eps = self.sample_noise() if noise is None else noise.to(self.device, torch.float32).clone()
            if eps.shape != (c.samples, c.horizon, 2):
                raise ValueError(f"noise must be (K, H, 2) = ({c.samples}, {c.horizon}, 2), got {tuple(eps.shape)}")
            if elapsed_steps < 1:
                raise ValueError(f"elapsed_steps must be >= 1, got {elapsed_steps}")
            shift = min(elapsed_steps, c.horizon)
            nominal = torch.cat([self.plan[shift:], self.plan[-1:].expand(shift, 2)])
            if previous_controls is not None:
                self._previous_control = commands[-1].clone()
            eps[0] = 0
            controls = (nominal + eps).clamp(self._min, self._max)
            poses = self._rollout(x0.expand(c.samples, 6), controls, before, commands)
            cost = self._cost(poses, controls, target)
            cost = torch.where(torch.isfinite(cost), cost, torch.full_like(cost, math.inf))
            best = cost.min()
            if not torch.isfinite(best):
                raise DivergedError("every MPPI candidate has a non-finite cost (the predictor diverged)")
            weights = torch.exp(-(cost - best) / c.temperature)
            plan = torch.einsum("k,khc->hc", weights / weights.sum(), controls)
        self.plan = plan.clone()
        self._planned = (self.predictor, x0, self.plan, before, commands, target, self._previous_control)
        self._previous_control = self.plan[0].clone()
        return self.plan[0].cpu().clone()

    def _cost(self, poses: torch.Tensor, controls: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return trajectory_cost(poses, controls, goal, self.bounds, self.config.costs, self._previous_control)

    def _rollout(self, x0: torch.Tensor, controls: torch.Tensor, previous_pose: torch.Tensor | None,
                 previous_controls: torch.Tensor, predictor: Predictor | None = None) -> torch.Tensor:
        """World poses ``(B, H+1, 6)`` (float32) from ``x0`` ``(B, 6)`` under controls ``(B, H, 2)``;
        ``previous_pose`` ``(6,)`` or None: the pose one step before ``x0``; ``previous_controls`` ``(n, 2)``:
        the commands before ``x0``; ``predictor``: the planner's (None) or the one a past step planned with."""
        predictor = self.predictor if predictor is None else predictor
        before = None if previous_pose is None else previous_pose.expand_as(x0)
        history = previous_controls.expand(x0.shape[0], *previous_controls.shape)
        with precision_autocast(self.precision, self.device):
            if self.terrain is None:
                codes = torch.zeros(*controls.shape[:-1], RAW_EMBED_DIM, device=self.device)
                return predictor.rollout(x0, controls, codes, before, history).float()
            # the rollout of models.api.rollout; world poses stay float32 (bf16 would round metres to ~0.25 m at
            # 60 m from the origin)
            return lookup_rollout(predictor, x0, controls, self.terrain, before, history)
