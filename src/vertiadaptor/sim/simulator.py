"""The MuJoCo simulator of the four-wheeler on a World: reset / step at 10 Hz, outcomes.

One :class:`Simulator` is built per world (model compiled once) and reused for
any number of episodes. Each control step (``dt = 0.1 s``, 50 physics steps):

1. the command is clipped (this is the command logged), queued for the
   robot's ``latency_steps`` and the one due is written to the servos
   (steering: ``steer * max_steer_rad + steer_offset_rad``, Ackermann split;
   wheel speed = speed / the robot's ``command_radius_m`` on all four wheels);
2. the surface patch under each wheel is looked up and its contact parameters
   are written into that wheel's geom (friction x the robot's tyre scale,
   solref, solimp, condim) — only when a wheel changed patch;
3. physics runs in ``drag_updates`` chunks; between chunks the soil's
   resistance on wheels over deformable patches is recomputed (see
   :meth:`Simulator._soil_forces`), the sunk wheel radius moves toward its
   target at ``sink_rate_mps``, the lagged steering set point moves toward its
   target and the motor curve's torque limits follow the wheel speeds. With
   none of these the whole period is one ``mj_step(nstep=50)``;
4. the pose is read, the outcome checks run on it (diverged, out_of_bounds,
   flipped, stuck) and the robot's pose-estimate noise is added to what is
   returned (and logged). The first non-ok outcome ends the episode; stepping
   after that returns the same StepInfo without advancing.

Nothing here raises on a bad episode: NaNs, MuJoCo warnings (bad qacc, ...)
and non-finite commands all end the episode with outcome ``"diverged"``.

:class:`Simulator` is most of this module's length (over 350 lines): reset,
the control step, the per-wheel contact updates and the outcome checks share
the compiled model and its per-wheel state, so they stay one class.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

import mujoco
import numpy as np

from ..control import DT_S, EDGE_MARGIN_M, FLIP_TILT_DEG, SPEED_RANGE_MPS
from ..errors import InputError
from ..frames import euler_zyx_to_quat, quat_to_euler_zyx, wrap_angle
from .scene import build_model
from .surfaces import SurfaceConfig, patch_surfaces
from .vehicle import VehicleConfig, ackermann

OUTCOMES = ("ok", "flipped", "stuck", "out_of_bounds", "diverged")
_WARNINGS = tuple(int(w) for w in (
    mujoco.mjtWarning.mjWARN_INERTIA, mujoco.mjtWarning.mjWARN_CONTACTFULL,
    mujoco.mjtWarning.mjWARN_CNSTRFULL, mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL, mujoco.mjtWarning.mjWARN_BADQACC,
    mujoco.mjtWarning.mjWARN_BADCTRL))


@dataclass(frozen=True)
class SimConfig:
    """Simulator settings; defaults are docs/design.md section 4's."""

    control_dt_s: float = DT_S
    timestep_s: float = 0.002
    iterations: int = 50
    ls_iterations: int = 20
    cone: str = "elliptic"
    """friction cone: "elliptic" (default, the prototype's) or "pyramidal" (~2x faster, approximate)"""
    drag_updates: int = 5
    """physics chunks per control step between which soil forces, sinkage, steering lag and motor limits are
    updated"""
    sink_rate_mps: float = 0.05
    """maximum rate of change of the sunk wheel radius (avoids vertical spikes at class borders)"""
    settle_s: float = 1.0
    speed_range_mps: tuple[float, float] = SPEED_RANGE_MPS
    flip_tilt_deg: float = FLIP_TILT_DEG
    flip_time_s: float = 1.0
    stuck_window_s: float = 5.0
    stuck_min_path_m: float = 0.5
    stuck_min_cmd_mps: float = 0.2
    """a window whose mean |speed command| is below this is not "stuck" (the car was told to wait)"""
    edge_margin_m: float = EDGE_MARGIN_M
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    surfaces: SurfaceConfig = field(default_factory=SurfaceConfig)

    @property
    def steps_per_control(self) -> int:
        return max(1, int(round(self.control_dt_s / self.timestep_s)))


@dataclass
class StepInfo:
    pose: np.ndarray  # (6,) [x, y, z, roll, pitch, yaw] as logged (with the robot's pose-estimate noise)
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
        self._fr = ps.friction.reshape(p2, 3) * np.array([cfg.vehicle.tyre_friction_scale, 1.0, 1.0])
        self._solref = ps.solref.reshape(p2, 2)
        self._solimp = ps.solimp.reshape(p2, 5)
        self._condim = ps.condim.reshape(p2).astype(np.int32)
        self._sink = ps.sink_m.reshape(p2)
        self._drag = ps.drag_nspm.reshape(p2)
        self._wg = self.index.wheel_geoms
        self._wb = self.index.wheel_bodies
        self._wheel_of_geom = {int(g): i for i, g in enumerate(self._wg)}
        self._offsets = cfg.vehicle.wheel_offsets()
        self._r0 = cfg.vehicle.wheel_radius_m
        self._force = np.zeros(6)
        self._motor_curve = math.isfinite(cfg.vehicle.motor_free_speed_radps)
        self._noise = cfg.vehicle.pose_noise_m > 0 or cfg.vehicle.attitude_noise_rad > 0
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
        self.applied: np.ndarray | None = None  # the last command logged (clipped), None if rejected
        self._due = deque([np.zeros(2)] * self.vehicle.latency_steps)  # commands queued for the latency
        self._steer_rad = self.vehicle.steer_offset_rad  # the lagged steering set point (centre angle)

    def reset(self, x: float, y: float, yaw: float, settle_s: float | None = None, noise_seed: int = 0) -> np.ndarray:
        """Place the car at (x, y) heading ``yaw`` (rad) aligned with the terrain, let it settle
        at zero command for ``settle_s`` (default config.settle_s); the episode clock restarts
        at 0. ``noise_seed`` seeds the robot's pose-estimate noise. Returns the logged pose (6,)."""
        cfg, m, d, v = self.config, self.model, self.data, self.vehicle
        self._rng = np.random.default_rng(noise_seed)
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
        self._last = StepInfo(self._observe(pose), speed, self.outcome, self.detail)
        return self._last.pose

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
        self._due.append(self.applied)
        self._advance(*self._due.popleft())
        self.time_s += self.config.control_dt_s
        self._check_numerics()
        pose, v = self._pose_speed()
        if self.outcome is None:
            self._check_outcomes(pose, speed)
        self._last = StepInfo(self._observe(pose), v, self.outcome, self.detail)
        return self._last

    def finish(self) -> tuple[str, str]:
        """(outcome, detail) of an episode that ran out of time: a car tilted past the flip limit at the end is
        ``flipped`` even though the flip timer had not yet run out."""
        if self.outcome is None and self._flip_s > 0:
            cfg = self.config
            self.outcome = "flipped"
            self.detail = f"tilt > {cfg.flip_tilt_deg} deg when the episode ended ({self._flip_s:.1f} s)"
        return self.outcome or "ok", self.detail

    # ---- internals ------------------------------------------------------
    def _advance(self, steer: float, speed: float) -> None:
        m, d, v = self.model, self.data, self.vehicle
        target_rad = steer * v.max_steer_rad + v.steer_offset_rad
        d.ctrl[self.index.wheel_actuators] = speed / v.command_radius_m
        self._update_surface(d.xpos[self._wb, :2])
        soil = bool(self._drag[self._patch].any() or self._sink[self._patch].any())
        if not (soil or self._motor_curve or v.steer_lag_s > 0
                or not np.array_equal(self._radius, self._target_radius)):
            self._set_steering(target_rad)
            d.xfrc_applied[self._wb, :3] = 0.0
            mujoco.mj_step(m, d, nstep=self._nsteps)
            return
        dt = m.opt.timestep
        for n in self._chunks:
            if v.steer_lag_s > 0:
                self._set_steering(self._steer_rad + (target_rad - self._steer_rad)
                                   * -math.expm1(-n * dt / v.steer_lag_s))
            else:
                self._set_steering(target_rad)
            self._ramp_radius(n * dt)
            if self._motor_curve:
                self._limit_torques()
            d.xfrc_applied[self._wb, :3] = self._soil_forces() if soil else 0.0
            mujoco.mj_step(m, d, nstep=n)
        if not soil:
            d.xfrc_applied[self._wb, :3] = 0.0

    def _set_steering(self, centre_rad: float) -> None:
        self._steer_rad = centre_rad
        self.data.ctrl[self.index.steer_actuators] = ackermann(centre_rad, self.vehicle.wheelbase_m,
                                                               self.vehicle.track_m)

    def _limit_torques(self) -> None:
        """The motor curve: a wheel's driving torque falls linearly to 0 at the free speed; braking keeps the full
        limit."""
        v = self.vehicle
        w = self.data.qvel[self.index.wheel_joints_qvel]
        t = v.wheel_torque_limit_nm
        ranges = self.model.actuator_forcerange[self.index.wheel_actuators]
        ranges[:, 1] = t * np.clip(1.0 - np.maximum(w, 0.0) / v.motor_free_speed_radps, 0.0, 1.0)
        ranges[:, 0] = -t * np.clip(1.0 - np.maximum(-w, 0.0) / v.motor_free_speed_radps, 0.0, 1.0)
        self.model.actuator_forcerange[self.index.wheel_actuators] = ranges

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

    def _soil_forces(self) -> np.ndarray:
        """(4, 3) horizontal world forces of the soil on the wheels, against each wheel's horizontal velocity.

        Per wheel over a deformable patch: the viscous bulldozing drag ``drag_nspm * |v|`` plus a compaction
        resistance that grows with sinkage and slip, ``soil_resistance * N * z / r`` with the wheel's normal
        load N (its contact forces), r the nominal wheel radius and the effective sinkage
        ``z = z0 * (1 + slip_sinkage * |slip|)`` (z0 the patch's sinkage as the wheel has sunk so far; the
        longitudinal slip ``(w r - v_x) / max(|w r|, |v_x|, 0.1 m/s)`` in [-1, 1]: a spinning wheel digs in).
        """
        surf = self.config.surfaces
        vel = self._wheel_velocity()
        vh = vel[:, :2]
        speed = np.hypot(vh[:, 0], vh[:, 1])
        d = self.data
        rot = d.xmat[self.index.chassis_body].reshape(3, 3)
        fwd = rot[:2, 0] / max(float(np.hypot(*rot[:2, 0])), 1e-9)
        v_long = vh @ fwd
        rim = d.qvel[self.index.wheel_joints_qvel] * self._radius
        slip = np.clip((rim - v_long) / np.maximum(np.maximum(np.abs(rim), np.abs(v_long)), 0.1), -1.0, 1.0)
        z = (self._r0 - self._radius) * (1.0 + surf.slip_sinkage * np.abs(slip))
        on_soil = self._sink[self._patch] > 0  # a wheel back on rigid ground while its radius recovers: none
        compaction = on_soil * surf.soil_resistance * self._wheel_loads() * z / self._r0
        resistance = self._drag[self._patch] * speed + compaction
        out = np.zeros((4, 3))
        out[:, :2] = -(resistance / np.sqrt(speed * speed + 0.05 ** 2))[:, None] * vh
        return out

    def _wheel_loads(self) -> np.ndarray:
        """(4,) normal contact force (N) on each wheel."""
        d, loads = self.data, np.zeros(4)
        for k in range(d.ncon):
            wheel = self._wheel_of_geom.get(int(d.contact.geom[k, 1]), self._wheel_of_geom.get(
                int(d.contact.geom[k, 0])))
            if wheel is not None:
                mujoco.mj_contactForce(self.model, d, k, self._force)
                loads[wheel] += self._force[0]
        return loads

    def _observe(self, pose: np.ndarray) -> np.ndarray:
        """The logged pose: ``pose`` plus the robot's pose-estimate noise (yaw wrapped)."""
        if not self._noise:
            return pose
        v = self.vehicle
        noisy = pose + self._rng.standard_normal(6) * np.repeat([v.pose_noise_m, v.attitude_noise_rad], 3)
        noisy[5] = wrap_angle(noisy[5])
        return noisy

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
          record_state: bool = False, noise_seed: int = 0) -> Trajectory:
    """Run ``policy(t_s) -> [steer, speed]`` for ``seconds`` from ``start = (x, y, yaw)``.

    Builds a Simulator unless ``sim`` (for the same world) is given. Stops at the
    first non-ok outcome; a car tilted past the flip limit when time runs out is
    ``flipped`` (:meth:`Simulator.finish`). ``wall_s`` (and so rtf) covers the
    driving loop only, not model building or settling. ``record_state`` also
    keeps MuJoCo's qpos at every control step (``Trajectory.qpos``, for
    rendering). ``noise_seed`` seeds the robot's pose-estimate noise.
    """
    if not (seconds >= 0 and math.isfinite(seconds)):
        raise InputError(f"seconds must be a non-negative number, got {seconds}")
    if sim is None:
        sim = Simulator(world, config)
    cfg = sim.config
    pose0 = sim.reset(*map(float, start), noise_seed=noise_seed)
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
    else:
        if outcome is None:
            outcome, detail = sim.finish()
    wall = time.perf_counter() - t0
    t = len(controls)
    control = np.array(controls, dtype=np.float64).reshape(t, 2)
    return Trajectory(time_s=np.arange(t + 1) * cfg.control_dt_s, pose=np.array(poses),
                      control=control, speed_cmd_mps=control[:, 1].copy(),
                      speed_mps=np.array(speeds), outcome=outcome or "ok", detail=detail,
                      wall_s=wall, world_name=getattr(world, "name", ""),
                      qpos=None if qpos is None else np.array(qpos))
