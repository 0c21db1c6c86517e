"""The MuJoCo simulator of the four-wheeler on a World: reset / step at 10 Hz, outcomes.

One :class:`Simulator` is built per world (model compiled once) and reused for
any number of episodes. Each control step (``dt = 0.1 s``, 50 physics steps):

1. the command is clipped and written to the servos (Ackermann steering split,
   wheel speed = speed / wheel radius on all four wheels);
2. the surface patch under each wheel is looked up and its contact parameters
   are written into that wheel's geom (friction, solref, solimp, condim) —
   only when a wheel changed patch;
3. physics runs in ``drag_updates`` chunks; between chunks the horizontal drag
   on wheels over deformable patches is recomputed from their velocity and the
   sunk wheel radius is moved toward its target at ``sink_rate_mps``. Without
   drag or a radius in motion the whole period is one ``mj_step(nstep=50)``;
4. the pose is read and the outcome checks run (diverged, out_of_bounds,
   flipped, stuck). The first non-ok outcome ends the episode; stepping after
   that returns the same StepInfo without advancing.

Nothing here raises on a bad episode: NaNs, MuJoCo warnings (bad qacc, ...)
and non-finite commands all end the episode with outcome ``"diverged"``.

:class:`Simulator` is most of this module's length (over 350 lines): reset,
the control step, the per-wheel contact updates and the outcome checks share
the compiled model and its per-wheel state, so they stay one class.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import mujoco
import numpy as np

from ..errors import InputError
from ..frames import euler_zyx_to_quat, quat_to_euler_zyx, wrap_angle
from .surfaces import SurfaceConfig, patch_surfaces
from .vehicle import VehicleConfig, ackermann, build_model

DT_S = 0.1
"""the model step, s: control, logging and prediction at 10 Hz (DESIGN.md section 2)"""
OUTCOMES = ("ok", "flipped", "stuck", "out_of_bounds", "diverged")
_WARNINGS = tuple(int(w) for w in (
    mujoco.mjtWarning.mjWARN_INERTIA, mujoco.mjtWarning.mjWARN_CONTACTFULL,
    mujoco.mjtWarning.mjWARN_CNSTRFULL, mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL, mujoco.mjtWarning.mjWARN_BADQACC,
    mujoco.mjtWarning.mjWARN_BADCTRL))


@dataclass(frozen=True)
class SimConfig:
    """Simulator settings; defaults are DESIGN.md section 4's."""

    control_dt_s: float = DT_S
    timestep_s: float = 0.002
    iterations: int = 50
    ls_iterations: int = 20
    cone: str = "elliptic"
    """friction cone: "elliptic" (default, the prototype's) or "pyramidal" (~2x faster, approximate)"""
    drag_updates: int = 5
    """physics chunks per control step between which drag / sinkage are updated"""
    sink_rate_mps: float = 0.05
    """maximum rate of change of the sunk wheel radius (avoids vertical spikes at class borders)"""
    settle_s: float = 1.0
    speed_range_mps: tuple[float, float] = (0.0, 3.0)
    flip_tilt_deg: float = 70.0
    flip_time_s: float = 1.0
    stuck_window_s: float = 5.0
    stuck_min_path_m: float = 0.5
    stuck_min_cmd_mps: float = 0.2
    """a window whose mean |speed command| is below this is not "stuck" (the car was told to wait)"""
    edge_margin_m: float = 1.0
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    surfaces: SurfaceConfig = field(default_factory=SurfaceConfig)

    @property
    def steps_per_control(self) -> int:
        return max(1, int(round(self.control_dt_s / self.timestep_s)))


@dataclass
class StepInfo:
    pose: np.ndarray  # (6,) [x, y, z, roll, pitch, yaw]
    speed_mps: float  # measured forward speed, body frame
    outcome: str | None  # None while ok, else one of OUTCOMES[1:]
    detail: str = ""  # why the outcome happened (human-readable)


class Simulator:
    """MuJoCo scene of one world plus the vehicle; reusable across episodes.

    Not meant to be pickled: build it inside each worker from the World.
    """

    def __init__(self, world, config: SimConfig | None = None):
        self.world = world
        self.config = cfg = config or SimConfig()
        if cfg.control_dt_s <= 0 or cfg.timestep_s <= 0 or cfg.drag_updates < 1:
            raise InputError("control_dt_s, timestep_s must be positive and drag_updates >= 1")
        if cfg.cone not in ("elliptic", "pyramidal"):
            raise InputError(f"cone must be 'elliptic' or 'pyramidal', got {cfg.cone!r}")
        self.vehicle = cfg.vehicle
        self.model, self.index = build_model(world, cfg.vehicle, {
            "timestep": cfg.timestep_s, "iterations": cfg.iterations, "ls_iterations": cfg.ls_iterations,
            "cone": cfg.cone})
        self.data = mujoco.MjData(self.model)
        self.surfaces = ps = patch_surfaces(world, cfg.surfaces)
        p2 = ps.num_patches ** 2
        # flat per-patch tables for the per-step gather
        self._fr = ps.friction.reshape(p2, 3)
        self._solref = ps.solref.reshape(p2, 2)
        self._solimp = ps.solimp.reshape(p2, 5)
        self._condim = ps.condim.reshape(p2).astype(np.int32)
        self._sink = ps.sink_m.reshape(p2)
        self._drag = ps.drag_nspm.reshape(p2)
        self._wg = self.index.wheel_geoms
        self._wb = self.index.wheel_bodies
        self._offsets = cfg.vehicle.wheel_offsets()
        self._r0 = cfg.vehicle.wheel_radius_m
        self._nsteps = cfg.steps_per_control
        n = cfg.drag_updates
        self._chunks = [self._nsteps // n + (1 if k < self._nsteps % n else 0) for k in range(n)]
        self._chunks = [c for c in self._chunks if c > 0]
        self._stuck_n = max(1, int(round(cfg.stuck_window_s / cfg.control_dt_s)))
        self._cos_flip = math.cos(math.radians(cfg.flip_tilt_deg))
        self._edge = world.half_m - cfg.edge_margin_m
        self._patch = np.full(4, -1, np.int64)
        self._radius = np.full(4, self._r0)
        self._target_radius = np.full(4, self._r0)
        self._reset_trackers()

    # ---- episode --------------------------------------------------------
    def _reset_trackers(self) -> None:
        self.time_s = 0.0
        self.outcome: str | None = None
        self.detail = ""
        self._flip_s = 0.0
        self._path = np.zeros(self._stuck_n)
        self._cmd = np.zeros(self._stuck_n)
        self._k = 0
        self._last_xy = None
        self._warn0 = self._warnings()
        self._last = None
        self.applied: np.ndarray | None = None  # the last command applied (clipped), None if rejected

    def reset(self, x: float, y: float, yaw: float, settle_s: float | None = None) -> np.ndarray:
        """Place the car at (x, y) heading ``yaw`` (rad) aligned with the terrain, let it settle
        at zero command for ``settle_s`` (default config.settle_s); the episode clock restarts
        at 0. Returns the pose (6,)."""
        cfg, m, d, v = self.config, self.model, self.data, self.vehicle
        if not all(map(math.isfinite, (x, y, yaw))):
            raise InputError(f"start pose must be finite, got ({x}, {y}, {yaw})")
        if abs(x) > self.world.half_m or abs(y) > self.world.half_m:
            raise InputError(f"start ({x:.2f}, {y:.2f}) is outside the world (half size {self.world.half_m:.2f} m)")
        settle_s = cfg.settle_s if settle_s is None else float(settle_s)
        mujoco.mj_resetData(m, d)
        # orientation: yaw as asked, roll/pitch so that the body z axis is the terrain normal
        dd = 0.5 * v.wheelbase_m
        hx = self.world.height_at(np.array([[x + dd, y], [x - dd, y], [x, y + dd], [x, y - dd]]))
        gx, gy = (hx[0] - hx[1]) / (2 * dd), (hx[2] - hx[3]) / (2 * dd)
        nrm = np.array([-gx, -gy, 1.0]) / math.sqrt(gx * gx + gy * gy + 1.0)
        c, s = math.cos(yaw), math.sin(yaw)
        nx, ny = c * nrm[0] + s * nrm[1], -s * nrm[0] + c * nrm[1]  # normal in the yaw frame
        roll, pitch = math.asin(max(-1.0, min(1.0, -ny))), math.atan2(nx, nrm[2])
        quat = euler_zyx_to_quat(np.array([roll, pitch, wrap_angle(yaw)]))
        rot = np.empty(9)
        mujoco.mju_quat2Mat(rot, quat)
        rot = rot.reshape(3, 3)
        # surfaces (radius set directly, no rate limit) then height: lowest wheel point 5 mm above ground
        self._patch[:] = -1
        wheel_xy = (np.array([x, y]) + self._offsets[:, :2] @ rot[:2, :2].T)
        self._update_surface(wheel_xy, immediate=True)
        low = self._offsets @ rot.T - self._radius[:, None] * rot[:, 2]
        ground = self.world.height_at(np.array([x, y]) + low[:, :2])
        z = float(np.max(ground - low[:, 2])) + 0.005
        d.qpos[0:3] = (x, y, z)
        d.qpos[3:7] = quat
        d.ctrl[:] = 0.0
        d.xfrc_applied[:] = 0.0
        mujoco.mj_forward(m, d)
        self._reset_trackers()
        for _ in range(int(round(settle_s / cfg.control_dt_s))):
            self._advance(0.0, 0.0)
            if self._check_numerics():
                break
        self.time_s = 0.0
        pose, speed = self._pose_speed()
        self._last_xy = pose[:2].copy()
        self._last = StepInfo(pose, speed, self.outcome, self.detail)
        return pose

    def step(self, u: np.ndarray) -> StepInfo:
        """Advance one control period with command ``u = [steer, speed]`` (steer in [-1, 1],
        positive turns left; speed m/s, clipped to config.speed_range_mps)."""
        if self._last is None:
            raise RuntimeError("Simulator.step called before reset")
        if self.outcome is not None:
            self.applied = None
            return self._last
        u = np.asarray(u, dtype=np.float64).reshape(-1)
        if u.shape != (2,) or not np.isfinite(u).all():
            self.outcome, self.detail = "diverged", f"non-finite or malformed command {u.tolist()}"
            self.applied = None
            self._last = StepInfo(self._last.pose, self._last.speed_mps, self.outcome, self.detail)
            return self._last
        steer = min(1.0, max(-1.0, float(u[0])))
        lo, hi = self.config.speed_range_mps
        speed = min(hi, max(lo, float(u[1])))
        self.applied = np.array([steer, speed])
        self._advance(steer, speed)
        self.time_s += self.config.control_dt_s
        self._check_numerics()
        pose, v = self._pose_speed()
        if self.outcome is None:
            self._check_outcomes(pose, speed)
        self._last = StepInfo(pose, v, self.outcome, self.detail)
        return self._last

    # ---- internals ------------------------------------------------------
    def _advance(self, steer: float, speed: float) -> None:
        m, d, v = self.model, self.data, self.vehicle
        left, right = ackermann(steer * v.max_steer_rad, v.wheelbase_m, v.track_m)
        d.ctrl[self.index.steer_actuators] = (left, right)
        d.ctrl[self.index.wheel_actuators] = speed / self._r0
        self._update_surface(d.xpos[self._wb, :2])
        drag = self._drag[self._patch]
        use_drag = bool(drag.any())
        if not use_drag and np.array_equal(self._radius, self._target_radius):
            d.xfrc_applied[self._wb, :3] = 0.0
            mujoco.mj_step(m, d, nstep=self._nsteps)
            return
        dt = m.opt.timestep
        for n in self._chunks:
            self._ramp_radius(n * dt)
            if use_drag:
                vel = self._wheel_velocity()
                d.xfrc_applied[self._wb, 0] = -drag * vel[:, 0]
                d.xfrc_applied[self._wb, 1] = -drag * vel[:, 1]
            mujoco.mj_step(m, d, nstep=n)
        if not use_drag:
            d.xfrc_applied[self._wb, :3] = 0.0

    def _update_surface(self, wheel_xy: np.ndarray, immediate: bool = False) -> None:
        k = self.surfaces.patch_flat_index(wheel_xy)
        if np.array_equal(k, self._patch):
            return
        self._patch = k
        m, g = self.model, self._wg
        m.geom_friction[g] = self._fr[k]
        m.geom_solref[g] = self._solref[k]
        m.geom_solimp[g] = self._solimp[k]
        m.geom_condim[g] = self._condim[k]
        self._target_radius = self._r0 - self._sink[k]
        if immediate:
            self._radius = self._target_radius.copy()
            m.geom_size[g, 0] = self._radius

    def _ramp_radius(self, dt_s: float) -> None:
        diff = self._target_radius - self._radius
        if not diff.any():
            return
        lim = self.config.sink_rate_mps * dt_s
        self._radius = self._radius + np.clip(diff, -lim, lim)
        self.model.geom_size[self._wg, 0] = self._radius

    def _wheel_velocity(self) -> np.ndarray:
        """(4, 3) world linear velocity of the wheel centres (rigid-body approximation from the chassis)."""
        d = self.data
        rot = d.xmat[self.index.chassis_body].reshape(3, 3)
        w_world = rot @ d.qvel[3:6]
        r = d.xpos[self._wb] - d.qpos[0:3]
        return d.qvel[0:3] + np.cross(w_world, r)

    def _warnings(self) -> int:
        w = self.data.warning
        return sum(int(w[i].number) for i in _WARNINGS)

    def _check_numerics(self) -> bool:
        d = self.data
        if self.outcome is None:
            if not (np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()):
                self.outcome, self.detail = "diverged", "NaN/inf in the state"
            elif self._warnings() > self._warn0:
                names = [mujoco.mjtWarning(i).name for i in _WARNINGS if d.warning[i].number > 0]
                self.outcome, self.detail = "diverged", "MuJoCo warning " + ",".join(names)
        return self.outcome is not None

    def _pose_speed(self) -> tuple[np.ndarray, float]:
        d = self.data
        q = d.qpos[3:7]
        rpy = quat_to_euler_zyx(q)
        pose = np.array([d.qpos[0], d.qpos[1], d.qpos[2], rpy[0], rpy[1], wrap_angle(rpy[2])])
        w, x, y, z = q
        fwd = np.array([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)])
        speed = float(fwd @ d.qvel[0:3])
        if not (np.isfinite(pose).all() and math.isfinite(speed)):
            pose, speed = np.nan_to_num(pose, nan=0.0), 0.0
        return pose, speed

    def _check_outcomes(self, pose: np.ndarray, speed_cmd: float) -> None:
        cfg = self.config
        if abs(pose[0]) > self._edge or abs(pose[1]) > self._edge:
            self.outcome, self.detail = "out_of_bounds", f"within {cfg.edge_margin_m} m of the world edge"
            return
        q = self.data.qpos[3:7]
        cos_tilt = 1 - 2 * (q[1] * q[1] + q[2] * q[2])  # body z . world z
        self._flip_s = self._flip_s + cfg.control_dt_s if cos_tilt < self._cos_flip else 0.0
        if self._flip_s > cfg.flip_time_s - 1e-9:
            self.outcome, self.detail = "flipped", f"tilt > {cfg.flip_tilt_deg} deg for {self._flip_s:.1f} s"
            return
        i = self._k % self._stuck_n
        self._path[i] = float(np.hypot(*(pose[:2] - self._last_xy)))
        self._cmd[i] = abs(speed_cmd)
        self._last_xy = pose[:2].copy()
        self._k += 1
        if (self._k >= self._stuck_n and self._path.sum() < cfg.stuck_min_path_m
                and self._cmd.mean() >= cfg.stuck_min_cmd_mps):
            self.outcome, self.detail = "stuck", f"< {cfg.stuck_min_path_m} m in {cfg.stuck_window_s} s"


@dataclass
class Trajectory:
    """One episode at the control rate. T = number of control steps actually run."""

    time_s: np.ndarray  # (T+1,)
    pose: np.ndarray  # (T+1, 6)
    control: np.ndarray  # (T, 2) commands applied (after clipping)
    speed_cmd_mps: np.ndarray  # (T,)
    speed_mps: np.ndarray  # (T+1,) measured forward speed, body frame
    outcome: str
    detail: str = ""
    wall_s: float = 0.0
    world_name: str = ""
    qpos: np.ndarray | None = None  # (T+1, nq) full MuJoCo state positions, only with record_state=True

    @property
    def sim_seconds(self) -> float:
        return float(self.time_s[-1]) if len(self.time_s) else 0.0

    def summary(self) -> dict:
        """outcome, distance_m (xy path length), mean_speed_mps (distance / sim time),
        max |roll|, max |pitch| (deg), rtf (simulated s / wall s), sim_seconds."""
        sim_s = self.sim_seconds
        dist = float(np.hypot(*np.diff(self.pose[:, :2], axis=0).T).sum()) if len(self.pose) > 1 else 0.0
        return {"outcome": self.outcome, "distance_m": dist,
                "mean_speed_mps": dist / sim_s if sim_s > 0 else 0.0,
                "max_abs_roll_deg": float(np.degrees(np.abs(self.pose[:, 3]).max())),
                "max_abs_pitch_deg": float(np.degrees(np.abs(self.pose[:, 4]).max())),
                "rtf": sim_s / self.wall_s if self.wall_s > 0 else float("inf"),
                "sim_seconds": sim_s}


Policy = Callable[[float], np.ndarray]


def drive(world, policy: Policy, seconds: float, start: tuple[float, float, float] = (0.0, 0.0, 0.0),
          config: SimConfig | None = None, sim: Simulator | None = None,
          record_state: bool = False) -> Trajectory:
    """Run ``policy(t_s) -> [steer, speed]`` for ``seconds`` from ``start = (x, y, yaw)``.

    Builds a Simulator unless ``sim`` (for the same world) is given. Stops at the
    first non-ok outcome. ``wall_s`` (and so rtf) covers the driving loop only,
    not model building or settling. ``record_state`` also keeps MuJoCo's qpos at
    every control step (``Trajectory.qpos``, for rendering).
    """
    if not (seconds >= 0 and math.isfinite(seconds)):
        raise InputError(f"seconds must be a non-negative number, got {seconds}")
    if sim is None:
        sim = Simulator(world, config)
    cfg = sim.config
    pose0 = sim.reset(*map(float, start))
    n = int(round(seconds / cfg.control_dt_s))
    poses, speeds, controls = [pose0], [sim._last.speed_mps], []
    outcome, detail = sim.outcome, sim.detail
    qpos = [sim.data.qpos.copy()] if record_state else None
    t0 = time.perf_counter()
    for k in range(n if outcome is None else 0):
        info = sim.step(np.asarray(policy(k * cfg.control_dt_s), dtype=np.float64))
        if sim.applied is None or info.outcome == "diverged":
            # a rejected command (the car did not move) or a step into a non-finite state:
            # that transition is not physical, so it is not logged
            outcome, detail = info.outcome, info.detail
            break
        controls.append(sim.applied.copy())
        poses.append(info.pose)
        speeds.append(info.speed_mps)
        if qpos is not None:
            qpos.append(sim.data.qpos.copy())
        if info.outcome is not None:
            outcome, detail = info.outcome, info.detail
            break
    wall = time.perf_counter() - t0
    t = len(controls)
    control = np.array(controls, dtype=np.float64).reshape(t, 2)
    return Trajectory(time_s=np.arange(t + 1) * cfg.control_dt_s, pose=np.array(poses),
                      control=control, speed_cmd_mps=control[:, 1].copy(),
                      speed_mps=np.array(speeds), outcome=outcome or "ok", detail=detail,
                      wall_s=wall, world_name=getattr(world, "name", ""),
                      qpos=None if qpos is None else np.array(qpos))
