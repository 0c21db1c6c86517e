"""The MPPI trajectory cost: weighted terms on predicted poses and sampled controls.

For K candidate trajectories of H steps (poses ``(K, H+1, 6)``, ``poses[:, 0]`` the current pose, and
controls ``(K, H, 2)``, ``controls[:, t]`` applied from pose t to t+1), every running term is summed
over the predicted poses t = 1..H (the current pose is the same for every sample):

    goal_distance       w * |xy_t - goal|                          (m)
    roll, pitch         w * roll_t^2, w * pitch_t^2                (rad^2)
    rollover            w * [tilt_t > tilt_limit_rad]              tilt = acos(cos roll cos pitch), the angle
                                                                   between body z and world z
    tilt_margin         w * relu(tilt_t - tilt_margin_rad)^2       (rad^2) a soft margin well before the flip
    stall               w * relu(min_progress_m_per_step - progress_t), progress_t = d_{t-1} - d_t the predicted
                        reduction of the xy distance d to the goal over step t (d_0 from the current pose), m
    slip                w * |lateral_t|, the predicted sideways motion over step t (m): the body-frame delta
                        (``frames.world_to_body_delta``) of poses t-1 -> t, across the chord's no-slip direction
                        (half the yaw change): -sin(dyaw/2) dx + cos(dyaw/2) dy, zero for any arc without slip
    off_map             w * [xy_t within map_margin_m of the map edge, or outside]
    obstacle            w * [xy_t inside a keep-out circle]        (one count per circle)
    effort              w_steer * steer_t^2 + w_speed * speed_t^2  (over the H controls)
    smoothness          w_steer * dsteer_t^2 + w_speed * dspeed_t^2, d the change from the control
                        before (for t = 0: from the control applied last, when there is one)
    terminal_distance   w * |xy_H - goal|

Progress towards the goal is what the running and terminal distances reward; ``stall`` adds a per-step
floor on it, so a sample whose model predicts the car will not advance when commanded costs more than
the same distances reached by moving. The goal's z, if given, is not used: the ground decides the height.
"""

from __future__ import annotations

import dataclasses
import math

import torch

from ..control import EDGE_MARGIN_M, FLIP_TILT_DEG
from ..errors import ConfigError
from ..frames import world_to_body_delta

TERMS = ("goal_distance", "terminal_distance", "roll", "pitch", "rollover", "tilt_margin", "stall", "slip",
         "off_map", "obstacle", "effort", "smoothness")
"""names of :func:`cost_terms`' entries, in order"""


@dataclasses.dataclass(frozen=True)
class CostConfig:
    """Weights of the cost terms (module docstring) and the limits they use."""

    goal_distance: float = 1.0
    """per metre of xy distance to the goal, per predicted step"""
    terminal_distance: float = 10.0
    """per metre of xy distance to the goal at the end of the horizon"""
    roll: float = 10.0
    """per rad^2 of roll, per step"""
    pitch: float = 10.0
    """per rad^2 of pitch, per step"""
    rollover: float = 1000.0
    """per step with the tilt past ``tilt_limit_rad``"""
    tilt_limit_rad: float = math.radians(FLIP_TILT_DEG)
    """tilt (rad) past which a step counts as rolling over; default the simulator's flip threshold (70 deg)"""
    tilt_margin: float = 100.0
    """per rad^2 of tilt past ``tilt_margin_rad``, per step"""
    tilt_margin_rad: float = math.radians(40.0)
    """tilt (rad) from which ``tilt_margin`` grows, well inside the flip angle that every model's training
    data is cut at (a model's predictions near the flip are extrapolation)"""
    stall: float = 10.0
    """per metre of predicted progress short of ``min_progress_m_per_step``, per step"""
    min_progress_m_per_step: float = 0.05
    """the predicted progress towards the goal (m per 0.1 s step) below which ``stall`` counts: 0.05 m is
    0.5 m/s, five times the simulator's stuck rule (0.5 m in 5 s)"""
    slip: float = 10.0
    """per metre of predicted sideways motion, per step"""
    off_map: float = 1000.0
    """per step within ``map_margin_m`` of the map's edge or outside the map"""
    map_margin_m: float = EDGE_MARGIN_M
    """distance to the map edge (m) that counts as leaving it; default the simulator's out-of-bounds margin"""
    obstacle: float = 1000.0
    """per step inside a keep-out circle (per circle)"""
    obstacles: tuple[tuple[float, float, float], ...] = ()
    """keep-out circles ``(x, y, radius)`` in metres, world frame (inflate by the vehicle's size yourself)"""
    steer_effort: float = 0.0
    """per unit steer^2, per step"""
    speed_effort: float = 0.0
    """per (m/s)^2 of commanded speed, per step"""
    steer_smoothness: float = 1.0
    """per unit^2 of steer change between consecutive controls"""
    speed_smoothness: float = 0.5
    """per (m/s)^2 of speed-command change between consecutive controls"""

    def __post_init__(self) -> None:
        weights = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                   if f.name not in ("obstacles", "tilt_limit_rad", "tilt_margin_rad", "min_progress_m_per_step",
                                     "map_margin_m")}
        bad = {k: v for k, v in weights.items() if not (math.isfinite(v) and v >= 0)}
        if bad:
            raise ConfigError(f"cost weights must be finite and >= 0, got {bad}")
        if not 0 < self.tilt_limit_rad <= math.pi:
            raise ConfigError(f"tilt_limit_rad must be in (0, pi], got {self.tilt_limit_rad}")
        if not 0 <= self.tilt_margin_rad <= math.pi:
            raise ConfigError(f"tilt_margin_rad must be in [0, pi], got {self.tilt_margin_rad}")
        if not (math.isfinite(self.min_progress_m_per_step) and self.min_progress_m_per_step >= 0):
            raise ConfigError(f"min_progress_m_per_step must be finite and >= 0, got {self.min_progress_m_per_step}")
        if not (math.isfinite(self.map_margin_m) and self.map_margin_m >= 0):
            raise ConfigError(f"map_margin_m must be finite and >= 0, got {self.map_margin_m}")
        for circle in self.obstacles:
            if len(circle) != 3 or not all(math.isfinite(c) for c in circle) or not circle[2] > 0:
                raise ConfigError(f"obstacles must be (x, y, radius) with radius > 0, got {circle}")


def cost_terms(poses: torch.Tensor, controls: torch.Tensor, goal: torch.Tensor,
               bounds: tuple[float, float, float, float], config: CostConfig,
               previous_control: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Weighted cost of every term (module docstring), each ``(K,)``, keyed by :data:`TERMS`.

    poses ``(K, H+1, 6)`` world poses, controls ``(K, H, 2)``, goal ``(2,)`` world xy (m), bounds
    ``(x_min, x_max, y_min, y_max)`` of the map (m), previous_control ``(2,)`` the control applied last
    (None: no smoothness cost on the first control)."""
    if poses.shape[:-2] != controls.shape[:-2] or poses.shape[-2] != controls.shape[-2] + 1 \
            or poses.shape[-1] != 6 or controls.shape[-1] != 2:
        raise ValueError(f"costs expect poses (K, H+1, 6) and controls (K, H, 2), got {tuple(poses.shape)}, "
                         f"{tuple(controls.shape)}")
    c = config
    ahead = poses[..., 1:, :]
    xy = ahead[..., :2]
    distances = torch.linalg.vector_norm(poses[..., :2] - goal[:2], dim=-1)
    distance, progress = distances[..., 1:], distances[..., :-1] - distances[..., 1:]
    step = world_to_body_delta(poses[..., :-1, :], ahead)
    half_turn = step[..., 5] / 2
    lateral = -torch.sin(half_turn) * step[..., 0] + torch.cos(half_turn) * step[..., 1]
    roll, pitch = ahead[..., 3], ahead[..., 4]
    tilt = torch.acos((torch.cos(roll) * torch.cos(pitch)).clamp(-1.0, 1.0))
    x_min, x_max, y_min, y_max = bounds
    m = c.map_margin_m
    inside_map = (xy[..., 0] > x_min + m) & (xy[..., 0] < x_max - m) & (xy[..., 1] > y_min + m) \
        & (xy[..., 1] < y_max - m)
    in_obstacles = torch.zeros_like(distance)
    for ox, oy, radius in c.obstacles:
        in_obstacles = in_obstacles + ((xy[..., 0] - ox) ** 2 + (xy[..., 1] - oy) ** 2 < radius * radius).to(xy.dtype)
    if previous_control is None:
        change = controls[..., 1:, :] - controls[..., :-1, :]
    else:
        before = previous_control.to(controls).expand(*controls.shape[:-2], 1, 2)
        change = controls - torch.cat([before, controls[..., :-1, :]], -2)
    return {
        "goal_distance": c.goal_distance * distance.sum(-1),
        "terminal_distance": c.terminal_distance * distance[..., -1],
        "roll": c.roll * (roll * roll).sum(-1),
        "pitch": c.pitch * (pitch * pitch).sum(-1),
        "rollover": c.rollover * (tilt > c.tilt_limit_rad).to(xy.dtype).sum(-1),
        "tilt_margin": c.tilt_margin * torch.relu(tilt - c.tilt_margin_rad).square().sum(-1),
        "stall": c.stall * torch.relu(c.min_progress_m_per_step - progress).sum(-1),
        "slip": c.slip * lateral.abs().sum(-1),
        "off_map": c.off_map * (~inside_map).to(xy.dtype).sum(-1),
        "obstacle": c.obstacle * in_obstacles.sum(-1),
        "effort": (c.steer_effort * controls[..., 0] ** 2 + c.speed_effort * controls[..., 1] ** 2).sum(-1),
        "smoothness": (c.steer_smoothness * change[..., 0] ** 2 + c.speed_smoothness * change[..., 1] ** 2).sum(-1),
    }


def trajectory_cost(poses: torch.Tensor, controls: torch.Tensor, goal: torch.Tensor,
                    bounds: tuple[float, float, float, float], config: CostConfig,
                    previous_control: torch.Tensor | None = None) -> torch.Tensor:
    """Total cost ``(K,)``: the sum of :func:`cost_terms` (same arguments)."""
    return torch.stack(list(cost_terms(poses, controls, goal, bounds, config, previous_control).values())).sum(0)
