"""A calibrated kinematic bicycle: the no-learning reference shown beside every learned method.

Per step of ``dt`` = 0.1 s, in the gravity-aligned body frame of ``frames.world_to_body_delta``:

    v_t   = v_{t-1} + (a speed_t - v_{t-1}) (1 - exp(-dt / tau))    forward speed over step t (m/s)
    w_t   = v_t tan(b steer_t max_steer) / wheelbase                 yaw rate (rad/s)
    delta = [v_t dt sinc(w_t dt), v_t dt (1 - cos(w_t dt)) / (w_t dt), 0, 0, 0, w_t dt]

i.e. the exact arc of length v_t dt at constant speed and yaw rate (z, roll and pitch never change). a is
the speed gain, b the steering gain, tau (s) the speed lag (tau = 0: v_t = a speed_t, no lag); the
wheelbase and the steering limit are the simulated vehicle's (``sim.VehicleConfig``). A pose does not
carry the speed: ``rollout`` carries v itself, starting at the steady state v_{-1} = a speed_0;
``predict`` (one step) uses the steady state v_t = a speed_t. Embeddings are ignored.

``adapt`` fits (a, b, tau) per problem on the example transitions, in closed form (``adapt_steps`` = 0):

* logged speed v_m = arc length / dt, the arc inverted exactly from the logged chord and yaw change;
* a and tau: on consecutive transitions (``next_pose[m-1] == pose[m]``) the one-step speed residual
  ``v_m - v_{m-1} + k v_{m-1} - k a speed_m``, k = 1 - exp(-dt / tau), is linear in (k, k a): a 2x2
  least squares (no search needed). k is clamped to [1 - exp(-dt / max_tau), 1] (max_tau 2 s by
  default; the residual minimised over k a is convex in k, so the clamped k is the constrained
  minimum) and k a refitted at that k. Without identifiable (k, k a) (no consecutive transitions,
  speed proportional to the command): tau = 0 and a = the least squares of v_m on speed_m;
* b: the exact relation ``b max_steer steer_m = atan(w_m wheelbase / v_m)`` (w_m = logged yaw change
  / dt), least squares weighted by v_m^2 (the yaw change, hence what it says about b, scales with v).

A degenerate buffer falls back to the nominal value: a = 1, tau = 0 when all speed commands are zero;
b = 1 when there is no steering or no motion.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from ...control import DT_S
from ...dataset.contract import Transitions
from ...frames import compose_body_delta, world_to_body_delta
from ...sim.vehicle import VehicleConfig
from ..predictor import DeltaPredictor, _check_rollout_shapes

REFERENCE = "bicycle"
"""label of the calibrated kinematic bicycle, the no-learning reference, in results and navigation"""
_TINY = 1e-12
"""sums of squares at or below this are zero (no information on that gain)"""


def _ratio(num: torch.Tensor, den: torch.Tensor, ok: torch.Tensor, fallback: float) -> torch.Tensor:
    """``num / den`` where ``ok``, else ``fallback``."""
    return torch.where(ok, num / torch.where(ok, den, torch.ones_like(den)), torch.full_like(num, fallback))


class KinematicBicycle(nn.Module):
    """The reference model (module docstring): ``adapt(examples) -> AdaptedBicycle``, ``prior()``
    (a = b = 1, tau = 0) and ``delta_scale`` (6,) (ones unless given). It has no parameters; it is a
    module so that ``to``, ``eval``, ``train`` and ``training`` work as for the learned methods.

    ``vehicle`` gives the wheelbase (m) and steering limit (rad); ``dt_s`` the step (s); ``max_tau_s``
    the largest speed lag the fit may return (s; 0: never a lag)."""

    motion_input = False
    """the bicycle has no ``ConditioningConfig``: it reads the pose only, neither the previous pose ..."""
    command_history = 0
    """... nor the commands before the step"""

    def __init__(self, vehicle: VehicleConfig | None = None, dt_s: float = DT_S, max_tau_s: float = 2.0,
                 delta_scale: torch.Tensor | None = None):
        super().__init__()
        vehicle = vehicle or VehicleConfig()
        self.wheelbase_m, self.max_steer_rad = vehicle.wheelbase_m, vehicle.max_steer_rad
        self.dt_s, self.max_tau_s = dt_s, max_tau_s
        self.register_buffer("delta_scale", torch.ones(6) if delta_scale is None
                             else delta_scale.detach().float().clone())

    def prior(self) -> "AdaptedBicycle":
        """Nominal gains a = b = 1, tau = 0."""
        one = torch.ones((), dtype=torch.float64, device=self.delta_scale.device)
        return AdaptedBicycle(self, one, one, torch.zeros_like(one))

    @torch.no_grad()
    def adapt(self, examples: Transitions) -> "AdaptedBicycle":
        """Gains fitted on ``examples`` ``(P..., M, ·)`` (module docstring): a, b, tau shaped ``(P...)``.
        Raises ``NonFiniteDataError`` (a ``ValueError``) on non-finite examples."""
        examples.check_finite()
        ex = examples.to(self.delta_scale.device)
        d = world_to_body_delta(ex.pose.double(), ex.next_pose.double())
        turn = d[..., 5]
        v = torch.sign(d[..., 0]) * torch.hypot(d[..., 0], d[..., 1]) / torch.sinc(turn / (2 * math.pi)) / self.dt_s
        speed = ex.control[..., 1].double()
        consecutive = (ex.next_pose[..., :-1, :] == ex.pose[..., 1:, :]).all(-1)
        a, tau = self._fit_speed(v, speed, consecutive.double())
        steer = ex.control[..., 0].double() * self.max_steer_rad
        angle = torch.atan2(turn / self.dt_s * self.wheelbase_m * torch.sign(v), v.abs())  # = b * steer
        den = (v * v * steer * steer).sum(-1)
        b = _ratio((v * v * steer * angle).sum(-1), den, den > _TINY, 1.0)
        return AdaptedBicycle(self, a, b, tau)

    def _fit_speed(self, v: torch.Tensor, speed: torch.Tensor, pair: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Speed gain and lag (s) ``(P...)`` from logged speeds and commands ``(P..., M)`` and the mask
        ``(P..., M-1)`` of transitions m that follow m-1 without a gap."""
        prev, cur, u = v[..., :-1], v[..., 1:], speed[..., 1:]
        s = lambda z: (pair * z).sum(-1)  # noqa: E731
        # normal equations of (v_m - v_{m-1}) = k (-v_{m-1}) + (k a) speed_m
        a00, a01, a11 = s(prev * prev), -s(prev * u), s(u * u)
        r0, r1 = -s(prev * (cur - prev)), s(u * (cur - prev))
        det = a00 * a11 - a01 * a01
        lagged = det > 1e-6 * a00 * a11
        k_min = -math.expm1(-self.dt_s / self.max_tau_s)
        k = _ratio(a11 * r0 - a01 * r1, det, lagged, 1.0).clamp(k_min, 1.0)
        ka = _ratio(s(u * (cur - prev + k[..., None] * prev)), a11, lagged, 1.0)
        sq = (speed * speed).sum(-1)
        steady = _ratio((v * speed).sum(-1), sq, sq > _TINY, 1.0)
        return torch.where(lagged, ka / k, steady), -self.dt_s / torch.log1p(-k)  # k = 1 -> tau = 0


class AdaptedBicycle(DeltaPredictor):
    """A bicycle with gains ``(P...)`` (speed gain a, steering gain b, speed lag tau_s in s), applied to
    states ``(P..., B..., 6)``; ``()`` gains apply to any states."""

    def __init__(self, model: KinematicBicycle, speed_gain: torch.Tensor, steer_gain: torch.Tensor,
                 tau_s: torch.Tensor):
        self.model, self.speed_gain, self.steer_gain, self.tau_s = model, speed_gain, steer_gain, tau_s
        self.adapt_steps = 0
        self.motion_input, self.command_history = model.motion_input, model.command_history

    def _gains(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """a, b and the lag factor k = 1 - exp(-dt / tau), shaped to broadcast with ``x[..., 0]``."""
        lead = self.speed_gain.shape
        if x.shape[:len(lead)] != lead or x.dim() - 1 < len(lead):
            raise ValueError(f"states {tuple(x.shape)} do not lead with the predictor's problems {tuple(lead)}")
        k = -torch.expm1(-self.model.dt_s / self.tau_s)
        ones = [1] * (x.dim() - 1 - len(lead))
        return tuple(g.to(x).reshape(*lead, *ones) for g in (self.speed_gain, self.steer_gain, k))

    def _delta(self, v: torch.Tensor, steer: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """Body-frame delta ``(..., 6)`` of the arc at speed v (m/s) and steer in [-1, 1] ``(...)``."""
        m = self.model
        arc = v * m.dt_s
        turn = arc * torch.tan(b * steer * m.max_steer_rad) / m.wheelbase_m
        lateral = arc * torch.sin(turn / 2) * torch.sinc(turn / (2 * math.pi))  # = arc (1 - cos turn) / turn
        zero = torch.zeros_like(arc)
        return torch.stack([arc * torch.sinc(turn / math.pi), lateral, zero, zero, zero, turn], -1)

    def predict_delta(self, state: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor) -> torch.Tensor:
        """One step at the steady-state speed a * speed."""
        a, b, _ = self._gains(state)
        return self._delta(a * control[..., 1], control[..., 0], b)

    def rollout(self, x0: torch.Tensor, controls: torch.Tensor, embeddings: torch.Tensor,
                previous_pose: torch.Tensor | None = None,
                previous_controls: torch.Tensor | None = None) -> torch.Tensor:
        """World poses ``(..., T+1, 6)`` from ``x0`` ``(..., 6)``, controls ``(..., T, 2)``; the speed lag
        is carried from the steady state a * speed_0 (``previous_pose`` and ``previous_controls`` are not
        used)."""
        _check_rollout_shapes(x0, controls, embeddings)
        a, b, k = self._gains(x0)
        poses = [x0]
        v = a * controls[..., 0, 1]  # v_{-1} = a speed_0, so v_0 = a speed_0
        for t in range(controls.shape[-2]):
            u = controls[..., t, :]
            v = v + (a * u[..., 1] - v) * k
            poses.append(compose_body_delta(poses[-1], self._delta(v, u[..., 0], b)))
        return torch.stack(poses, dim=-2)
