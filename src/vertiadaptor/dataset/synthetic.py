"""A synthetic family of vehicle dynamics for developing and testing the models.

Each *world* is a kinematic bicycle on a smooth analytic terrain, with
parameters that change from world to world:

* surface class c in {0..4} (visible through the semantic embedding): sets the
  mean speed gain (1.0, 0.9, 0.8, 0.65, 0.5) and uphill drag;
* hidden per world (not in any embedding, so only adaptation can find them):
  speed-gain offset +-0.15, steering gain 0.6..1.2, lateral drift, side-slip
  on cross slopes, and the roll/pitch response rate 4..15 1/s;
* terrain: a tilted plane (grade up to 0.15) plus two sinusoidal bump fields.

Per 0.1 s step (5 Euler substeps, control held):
    v     = gain * speed * (1 - drag * tanh(4 * s_f)), clipped >= 0
    yaw'  = v * tan(steer_gain * steer * 30 deg) / 0.32 m
    v_lat = drift * v * yaw' + slide * s_l
    z     = h(x, y) (the vehicle follows the ground)
    roll' = kappa * (atan(s_l) - roll),  pitch' = kappa * (-atan(s_f) - pitch)
with s_f, s_l the terrain slope along / across the heading.

Embedding (128 floats): elevation half = a fixed random linear map of the local
slopes and curvatures in the heading frame (+ noise), semantic half = a fixed
random code per surface class (+ noise). Controls follow the exploration
policy of docs/design.md section 5. Deterministic given (family seed, world id,
generator state).
"""

from __future__ import annotations

import dataclasses
import math

import torch

from ..control import DT_S
from ..errors import InputError
from ..frames import wrap_angle
from .contract import EMBED_DIM, TrajectoryBatch

WHEELBASE_M = 0.32
MAX_STEER_RAD = math.radians(30.0)
CLASS_SPEED_GAIN = (1.0, 0.9, 0.8, 0.65, 0.5)
CLASS_DRAG = (0.1, 0.2, 0.3, 0.45, 0.6)


@dataclasses.dataclass(frozen=True)
class SyntheticFamily:
    """World parameters and simulation of the synthetic family (module docstring)."""

    seed: int = 0
    dt_s: float = DT_S
    substeps: int = 5
    area_m: float = 20.0
    """start positions are uniform in [-area, area]^2"""
    embedding_noise: float = 0.02

    # ---------------------------------------------------------------- parameters
    def _projections(self) -> tuple[torch.Tensor, torch.Tensor]:
        g = torch.Generator().manual_seed(10_000 + self.seed)
        p_elev = torch.randn(EMBED_DIM, 6, generator=g) / math.sqrt(6)
        p_sem = torch.randn(EMBED_DIM, len(CLASS_SPEED_GAIN), generator=g)
        return p_elev, p_sem

    def world_params(self, world_ids: torch.Tensor) -> dict[str, torch.Tensor]:
        """Parameters of worlds ``(F,)`` -> dict of ``(F,)`` tensors."""
        rows = []
        for wid in world_ids.tolist():
            g = torch.Generator().manual_seed(self.seed * 1_000_003 + int(wid))
            u = torch.rand(12, generator=g)
            c = int(torch.randint(len(CLASS_SPEED_GAIN), (1,), generator=g))
            rows.append([
                float(c),
                CLASS_SPEED_GAIN[c] + 0.3 * (u[0] - 0.5),  # speed gain (class mean + hidden)
                0.6 + 0.6 * u[1],  # steering gain (hidden)
                0.08 * (u[2] - 0.5),  # lateral drift (hidden)
                0.6 * u[3],  # side slip on cross slopes, m/s per unit slope (hidden)
                4.0 + 11.0 * u[4],  # roll/pitch response rate 1/s (hidden)
                CLASS_DRAG[c],  # uphill drag (class)
                0.3 * (u[5] - 0.5), 0.3 * (u[6] - 0.5),  # plane grade x, y
                0.35 * u[7],  # bump amplitude m
                2 * math.pi / (3.0 + 5.0 * u[8]),  # bump wave number 1/m
                2 * math.pi * u[9],  # bump phase
            ])
        t = torch.tensor(rows, dtype=torch.float64)
        names = ["surface", "speed_gain", "steer_gain", "drift", "slide", "kappa", "drag",
                 "grade_x", "grade_y", "bump_amp", "bump_k", "bump_phase"]
        return {n: t[:, i] for i, n in enumerate(names)}

    # ---------------------------------------------------------------- terrain
    @staticmethod
    def _terrain(p: dict[str, torch.Tensor], x: torch.Tensor, y: torch.Tensor):
        """Height, gradient and Hessian at (x, y); params broadcast from ``(F, 1)``."""
        a, k, ph = p["bump_amp"], p["bump_k"], p["bump_phase"]
        sx, cx = torch.sin(k * x + ph), torch.cos(k * x + ph)
        sy, cy = torch.sin(0.7 * k * y - ph), torch.cos(0.7 * k * y - ph)
        h = p["grade_x"] * x + p["grade_y"] * y + a * sx * sy
        hx = p["grade_x"] + a * k * cx * sy
        hy = p["grade_y"] + a * 0.7 * k * sx * cy
        hxx = -a * k * k * sx * sy
        hyy = -a * (0.7 * k) ** 2 * sx * sy
        hxy = a * 0.7 * k * k * cx * cy
        return h, hx, hy, hxx, hyy, hxy

    def _slopes(self, p, x, y, yaw):
        h, hx, hy, hxx, hyy, hxy = self._terrain(p, x, y)
        c, s = torch.cos(yaw), torch.sin(yaw)
        s_f = hx * c + hy * s
        s_l = -hx * s + hy * c
        h_ff = hxx * c * c + 2 * hxy * c * s + hyy * s * s
        h_ll = hxx * s * s - 2 * hxy * c * s + hyy * c * c
        h_fl = (hyy - hxx) * c * s + hxy * (c * c - s * s)
        return h, s_f, s_l, h_ff, h_ll, h_fl

    def embed(self, p, pose: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """Embedding ``(..., 128)`` at poses ``(..., 6)``; params shaped to broadcast with ``...``."""
        p_elev, p_sem = self._projections()
        _, s_f, s_l, h_ff, h_ll, h_fl = self._slopes(p, pose[..., 0], pose[..., 1], pose[..., 5])
        feats = torch.stack([4 * s_f, 4 * s_l, h_ff, h_ll, h_fl, torch.ones_like(s_f)], -1)
        e_elev = feats @ p_elev.double().T
        onehot = torch.nn.functional.one_hot(p["surface"].long(), len(CLASS_SPEED_GAIN)).double()
        e_sem = onehot @ p_sem.double().T  # params broadcast like the poses' leading dims
        e = torch.cat([e_elev, e_sem.expand(*e_elev.shape)], -1)
        return e + self.embedding_noise * torch.randn(e.shape, generator=generator, dtype=e.dtype)

    # ---------------------------------------------------------------- simulation
    def _rates(self, p, st, u):
        x, y, yaw, roll, pitch = st
        _, s_f, s_l, *_ = self._slopes(p, x, y, yaw)
        v = torch.clamp(p["speed_gain"] * u[..., 1] * (1 - p["drag"] * torch.tanh(4 * s_f)), min=0.0)
        yaw_rate = v * torch.tan(p["steer_gain"] * u[..., 0] * MAX_STEER_RAD) / WHEELBASE_M
        v_lat = p["drift"] * v * yaw_rate - p["slide"] * s_l
        c, s = torch.cos(yaw), torch.sin(yaw)
        return (c * v - s * v_lat, s * v + c * v_lat, yaw_rate,
                p["kappa"] * (torch.atan(s_l) - roll), p["kappa"] * (-torch.atan(s_f) - pitch))

    def simulate(self, world_ids: torch.Tensor, x0: torch.Tensor, controls: torch.Tensor,
                 generator: torch.Generator) -> TrajectoryBatch:
        """world_ids ``(F,)``, start poses ``(F, N, 6)`` (z is replaced by the ground height),
        controls ``(F, N, L, 2)`` -> a :class:`TrajectoryBatch`."""
        p = {k: v[:, None] for k, v in self.world_params(world_ids).items()}
        u_all = controls.double()
        x, y, yaw, roll, pitch = (x0[..., i].double() for i in (0, 1, 5, 3, 4))
        h = self.dt_s / self.substeps
        poses = []

        def pose_now():
            z = self._terrain(p, x, y)[0]
            return torch.stack([x, y, z, roll, pitch, wrap_angle(yaw)], -1)

        poses.append(pose_now())
        for t in range(u_all.shape[2]):
            u = u_all[:, :, t]
            for _ in range(self.substeps):
                dx, dy, dyaw, droll, dpitch = self._rates(p, (x, y, yaw, roll, pitch), u)
                x, y, yaw, roll, pitch = x + h * dx, y + h * dy, yaw + h * dyaw, roll + h * droll, pitch + h * dpitch
            poses.append(pose_now())
        pose = torch.stack(poses, 2)  # (F, N, L+1, 6)
        emb = self.embed({k: v[..., None] for k, v in p.items()}, pose[:, :, :-1], generator)
        return TrajectoryBatch(pose.float(), controls.float(), emb.float(), world_ids.clone())

    def exploration_controls(self, shape: tuple[int, int], length: int, generator: torch.Generator) -> torch.Tensor:
        """Sinusoidal exploration (docs/design.md section 5): ``(F, N, L, 2)``."""
        F, N = shape
        r = lambda *s: torch.rand(F, N, *s, generator=generator)  # noqa: E731
        w_s, w_v = 0.1 + 0.4 * r(1), 0.1 + 2.4 * r(1)
        ph_s, ph_v = 2 * math.pi * r(1), 2 * math.pi * r(1)
        v_min = 2.0 * r(1)
        v_c, amp = (3.0 + v_min) / 2, (3.0 - v_min) / 2
        t = (torch.arange(length) * self.dt_s + 60.0 * r(1))
        steer = torch.sin(2 * math.pi * w_s * t + ph_s)
        speed = v_c + amp * torch.sin(2 * math.pi * w_v * t + ph_v)
        return torch.stack([steer, speed], -1)

    def sampler(self, world_ids: list[int] | range) -> "SyntheticSampler":
        return SyntheticSampler(self, list(world_ids))

    def splits(self, num_train: int, num_validation: int) -> tuple["SyntheticSampler", "SyntheticSampler"]:
        """Disjoint world-id ranges: train [0, n), validation [n, n + m). Ids >= n + m are unseen."""
        return self.sampler(range(num_train)), self.sampler(range(num_train, num_train + num_validation))


@dataclasses.dataclass(frozen=True)
class SyntheticSampler:
    """A :class:`~vertiadaptor.dataset.contract.TrajectorySampler` over fixed world ids."""

    family: SyntheticFamily
    world_ids: list[int]

    @property
    def num_worlds(self) -> int:
        return len(self.world_ids)

    def sample(self, num_worlds: int, num_trajectories: int, length: int, generator: torch.Generator,
               examples: int = 0, source: str = "any") -> TrajectoryBatch:
        """Every window is a drive of its own (simulated from its own start), so every ``source`` holds."""
        if num_worlds > self.num_worlds:
            raise ValueError(f"asked for {num_worlds} worlds, sampler has {self.num_worlds}")
        pick = torch.randperm(self.num_worlds, generator=generator)[:num_worlds]
        ids = torch.tensor(self.world_ids)[pick]
        F, N = num_worlds, num_trajectories
        fam = self.family
        x0 = torch.zeros(F, N, 6)
        x0[..., 0:2] = fam.area_m * (2 * torch.rand(F, N, 2, generator=generator) - 1)
        x0[..., 5] = math.pi * (2 * torch.rand(F, N, generator=generator) - 1)
        p = {k: v[:, None] for k, v in fam.world_params(ids).items()}
        _, s_f, s_l, *_ = fam._slopes(p, x0[..., 0].double(), x0[..., 1].double(), x0[..., 5].double())
        x0[..., 3] = (torch.atan(s_l) + 0.05 * torch.randn(F, N, generator=generator, dtype=torch.float64)).float()
        x0[..., 4] = (-torch.atan(s_f) + 0.05 * torch.randn(F, N, generator=generator, dtype=torch.float64)).float()
        controls = fam.exploration_controls((F, N), length, generator)
        return fam.simulate(ids, x0, controls, generator)


@dataclasses.dataclass(frozen=True)
class SyntheticWorlds:
    """The synthetic family as training data (``sampler.open_sampler``): ``train`` and ``val`` worlds. The
    command line parses a field of this type from ``synthetic`` or ``synthetic:TRAIN,VAL``
    (``vertiadaptor.commandline``: :meth:`from_flag`, ``spec``)."""

    train: int = 64
    val: int = 16

    @property
    def spec(self) -> str:
        return f"synthetic:{self.train},{self.val}"

    def __str__(self) -> str:
        return self.spec

    @classmethod
    def from_flag(cls, text: str) -> SyntheticWorlds:
        """``synthetic[:TRAIN,VAL]``; ``ValueError`` for other text (a union's next type, a path, is tried), the
        ``InputError`` of the field ``data`` for malformed counts."""
        if text != "synthetic" and not text.startswith("synthetic:"):
            raise ValueError(f"{text!r} is not synthetic[:TRAIN,VAL]")
        if text == "synthetic":
            return cls()
        try:
            n_train, n_val = (int(v) for v in text.split(":", 1)[1].split(","))
        except ValueError as e:
            raise InputError(f"data: expected synthetic:TRAIN,VAL world counts, got {text!r}", field="data") from e
        return cls(n_train, n_val)
