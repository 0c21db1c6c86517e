"""One navigation trial: an exploration drive, then the planner drives the route in the simulator.

The simulator steps at 10 Hz. Two timings (``TrialConfig.timing``):

* ``realtime`` (default): the simulator keeps driving while the planner computes. A plan started at
  control step s (from the pose of step s) applies from step s + L, L its measured compute time rounded
  up to whole control periods (at least one: the command of step s is already out;
  :func:`latency_periods`), and it applies on its own time base: at step a it gives its row a - s (the
  rows for the steps that passed while it was computed are skipped; its last row is held past the
  horizon). Until then the plan in force goes on the same way, and before the first plan is ready the car
  holds [0 steer, 0 speed]. The planner starts its next plan when the last one applies, so it is always
  busy, and is told how many steps passed since its last call (``elapsed_steps``: its warm start moves on
  by as many). A planner slower than its horizon runs out of plan: outcomes depend on the planner's speed
  on this machine.
* ``wait``: the simulator stands still while the planner thinks; every step plans from its own pose and
  applies the plan's first control, so a trial's outcome does not depend on CPU speed.

The wall time of every planning step (and of every online re-adaptation or RLS update) is recorded beside
it, read from an injectable clock (tests drive it by hand).

Per control step: if the vehicle is within ``goal_radius_m`` of the goal the
trial succeeds (traversal time = simulated seconds so far); at
``timeout_s`` it fails with ``timeout``; otherwise the planner acts (when it is free), the
simulator steps with the control in force, and a simulator outcome ends the trial as a failure
(``flipped`` -> ``rollover``, ``stuck`` -> ``stuck``, ``out_of_bounds`` ->
``left_map``, ``diverged`` -> ``diverged``; rules of ``sim.SimConfig``); a planner that raises
``DivergedError`` (every candidate's cost non-finite) also ends it as ``diverged``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable, Literal, Protocol

import numpy as np
import torch

from ..dataset.contract import COMMAND_HISTORY, RAW_EMBED_DIM, Transitions, commands_before
from ..dataset.sampler import upright_prefix
from ..errors import ConfigError, DivergedError
from ..models.predictor import Predictor
from ..sim.exploration import SinusoidExploration
from ..sim.simulator import Simulator, Trajectory, drive
from .guidance import PathFollower
from .routes import Route

FAILURES = {"flipped": "rollover", "stuck": "stuck", "out_of_bounds": "left_map", "diverged": "diverged"}
"""simulator outcome -> failure cause of a trial (besides "timeout")"""

Terrain = Callable[[torch.Tensor], torch.Tensor]
"""poses (..., 6) -> terrain codes (..., E)"""


def zero_terrain(poses: torch.Tensor) -> torch.Tensor:
    """Zero codes (..., 128) for models without terrain input (the bicycle, the tests' stand-ins)."""
    return torch.zeros(*poses.shape[:-1], RAW_EMBED_DIM)


class Planner(Protocol):
    """What a trial needs of a planner (``plan.MPPI`` or a test's stand-in)."""

    plan: torch.Tensor
    """``(H, 2)``: the control sequence the last ``act`` optimised, its row 0 the control ``act`` returned
    (realtime trials execute its later rows while the next plan is computed)"""

    def reset(self) -> None:
        ...

    def set_predictor(self, predictor: Predictor) -> None:
        ...

    def act(self, pose: torch.Tensor, goal: torch.Tensor, previous_pose: torch.Tensor | None = None,
            previous_controls: torch.Tensor | None = None, elapsed_steps: int = 1) -> torch.Tensor:
        """Command (2,) [steer, speed] for world pose (6,) and goal (2,); ``previous_pose`` (6,) is the pose
        one control step earlier (for velocity-aware predictors), ``previous_controls`` (COMMAND_HISTORY, 2) the
        commands applied before ``pose``, oldest first (for predictors with a command history),
        ``elapsed_steps`` the control steps since the last call."""
        ...


class ContinualAdapter(Protocol):
    """What a trial needs of an adapter that learns while driving (``models.OnlineAdapter`` for
    VA-dagger, ``models.RLSAdapter`` for VA-double-dagger)."""

    @property
    def predictor(self) -> Predictor:
        ...

    def observe(self, pose: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor, next_pose: torch.Tensor,
                previous_pose: torch.Tensor | None = None) -> bool:
        """One driven transition ((6,), (2,), (128,), (6,), previous pose (6,)); True if ``predictor`` changed."""
        ...


@dataclasses.dataclass(frozen=True)
class TrialConfig:
    """The rules of one trial (docs/navigation.md)."""

    goal_radius_m: float = 1.5
    """the goal counts as reached within this distance (xy)"""
    timeout_s: float = 60.0
    """simulated seconds before a trial fails with "timeout" """
    explore_s: float = 28.1
    """seconds of sinusoidal exploration before the trial (the adaptation buffer: 281 transitions, as in
    the evaluation protocol), the same drive for every method"""
    timing: Literal["realtime", "wait"] = "realtime"
    """realtime: the simulator keeps driving while the planner computes, a plan applies after its compute time
    rounded up to whole control periods (the previous plan executed meanwhile); wait: the simulator stands
    still while the planner thinks (outcomes independent of the CPU)"""
    budget_ms: float | None = None
    """a planning budget in wall ms: before a method's trials its MPPI sample count K is sized so that a
    planning step takes about this long on this machine (``navigate.budget``; at most the configured K);
    None: the configured K"""

    def __post_init__(self) -> None:
        if not (self.goal_radius_m > 0 and self.timeout_s > 0 and self.explore_s >= 0):
            raise ConfigError(f"need goal_radius_m > 0, timeout_s > 0, explore_s >= 0; got {self.goal_radius_m}, "
                              f"{self.timeout_s}, {self.explore_s}")
        if self.timing not in ("realtime", "wait"):
            raise ConfigError(f"timing must be realtime or wait, got {self.timing!r}", field="timing")
        if self.budget_ms is not None and not (math.isfinite(self.budget_ms) and self.budget_ms > 0):
            raise ConfigError(f"budget_ms must be finite and > 0, got {self.budget_ms}", field="budget_ms")


@dataclasses.dataclass
class Exploration:
    """The exploration drive before a trial and its adaptation examples ``(M, ·)``."""

    trajectory: Trajectory
    examples: Transitions

    def summary(self) -> dict:
        return {"seconds": self.trajectory.sim_seconds, "transitions": len(self.examples),
                "outcome": self.trajectory.outcome}


def explore(sim: Simulator, route: Route, seconds: float, seed: int | list[int],
            encode: Terrain = zero_terrain) -> Exploration:
    """Sinusoidal exploration (``sim.SinusoidExploration`` drawn from ``seed``) from the route's start,
    facing the goal; its transitions with codes from ``encode`` (poses (N, 6) -> codes (N, E)), trimmed
    at the onset of a flip (``dataset.sampler.upright_prefix``), with the pose before each (the first
    one's own pose: the drive starts at rest) and the ``COMMAND_HISTORY`` commands before each (zeros before
    the first: it starts under a zero command)."""
    policy = SinusoidExploration.sample(np.random.default_rng(seed))
    traj = drive(sim.world, policy, seconds, start=(*route.start, route.start_yaw), sim=sim)
    n = upright_prefix(traj.pose)
    pose = torch.from_numpy(traj.pose[:n].astype(np.float32))
    codes = torch.as_tensor(encode(torch.from_numpy(traj.pose[:n])), dtype=torch.float32).cpu()
    control = torch.from_numpy(traj.control[:max(n - 1, 0)].astype(np.float32))
    previous = torch.cat([pose[:1], pose[:-2]]) if n > 1 else pose[:0]
    commands = commands_before(control.new_zeros(COMMAND_HISTORY, 2), control, COMMAND_HISTORY)
    return Exploration(traj, Transitions(pose[:-1], control, codes[:-1], pose[1:], previous, commands))


@dataclasses.dataclass
class TrialResult:
    """``record``: the JSON-able per-trial result; ``trajectory``: the driven run with MuJoCo's qpos."""

    record: dict
    trajectory: Trajectory


def _abs_stats(values: np.ndarray) -> dict:
    a = np.abs(values)
    return {"mean": float(a.mean()), "std": float(a.std()), "n": int(a.size)}


def latency_periods(seconds: float, period_s: float) -> int:
    """Control periods from a plan's start until it applies in a realtime trial: its compute time ``seconds``
    rounded up to whole periods, at least one (the command of the period it started in is already out).
    A relative slack of 1e-9 keeps a compute time of exactly one period (as floats subtract) at one."""
    return max(1, math.ceil(seconds / period_s - 1e-9))


def _timing(mode: str, latency: list[int], held: int) -> dict:
    """The record's ``timing``: mode, the plans' latencies counted by periods, deadline misses, held steps."""
    histogram = {str(n): latency.count(n) for n in sorted(set(latency))}
    return {"mode": mode, "latency_histogram": histogram, "deadline_misses": sum(n > 1 for n in latency),
            "plans": len(latency), "held_steps": held}


def _applied_before(controls: list[np.ndarray]) -> torch.Tensor:
    """The ``COMMAND_HISTORY`` commands applied before the current step, oldest first, zeros before the
    trial's first (it starts at rest) ``(COMMAND_HISTORY, 2)``."""
    last = controls[-COMMAND_HISTORY:]
    history = torch.zeros(COMMAND_HISTORY, 2)
    if last:
        history[COMMAND_HISTORY - len(last):] = torch.as_tensor(np.array(last), dtype=torch.float32)
    return history


def run_trial(sim: Simulator, route: Route, planner: Planner, predictor: Predictor, config: TrialConfig,
              online: ContinualAdapter | None = None, terrain: Terrain = zero_terrain,
              guide: PathFollower | None = None, clock: Callable[[], float] = time.perf_counter) -> TrialResult:
    """Drive ``route`` with ``planner`` starting from ``predictor``, timed per ``config.timing`` (module
    docstring) by ``clock`` (seconds); ``online`` (with ``terrain`` for the codes of the observed poses)
    observes every driven transition (with the pose before it; the start pose at the first step) and each
    new predictor it gives is handed to the planner (its next plan uses it); with a ``guide`` the planner
    steers for its point along a global path instead of the goal. Returns the record of the module
    docstring's rules.

    One function of over 60 lines on purpose: the closed loop's order (plan, step, observe, adapt,
    check the end) is the thing to read, and it reads in one place."""
    cfg = sim.config
    pose = sim.reset(*route.start, route.start_yaw)
    planner.reset()
    planner.set_predictor(predictor)
    goal = torch.tensor(route.goal, dtype=torch.float32)
    poses, controls, speeds, qpos = [pose], [], [0.0], [sim.data.qpos.copy()]
    plan_ms, adapt_ms, latency = [], [], []
    failure, detail, time_s = None, "", None
    steps_max = int(round(config.timeout_s / cfg.control_dt_s))
    realtime = config.timing == "realtime"
    pending: list[tuple[int, int, torch.Tensor]] = []  # (step it applies from, step planned at, plan (H, 2))
    in_force, since, free_at, held, last_act = None, 0, 0, 0, -1
    while True:
        step = len(controls)
        if math.hypot(pose[0] - route.goal[0], pose[1] - route.goal[1]) <= config.goal_radius_m:
            time_s = step * cfg.control_dt_s
            break
        if step >= steps_max:
            failure, detail = "timeout", f"goal not reached in {config.timeout_s} s"
            break
        if step >= free_at:  # the planner is free: plan from this step's pose
            t0 = clock()
            try:
                steer_for = goal if guide is None else torch.as_tensor(guide.target(pose), dtype=torch.float32)
                u = planner.act(torch.as_tensor(pose, dtype=torch.float32), steer_for,
                                previous_pose=torch.as_tensor(poses[-2] if len(poses) > 1 else pose,
                                                              dtype=torch.float32),
                                previous_controls=_applied_before(controls), elapsed_steps=step - last_act if
                                last_act >= 0 else 1)
            except DivergedError as e:
                failure, detail = FAILURES["diverged"], f"planner: {e}"
                break
            seconds = clock() - t0
            plan_ms.append(1e3 * seconds)
            latency.append(latency_periods(seconds, cfg.control_dt_s))
            sequence = (planner.plan if realtime else torch.as_tensor(u)[None]).detach().cpu().clone()
            delay = latency[-1] if realtime else 0
            pending.append((step + delay, step, sequence))
            free_at, last_act = step + max(delay, 1), step
        while pending and pending[0][0] <= step:
            (_, since, in_force), pending = pending[0], pending[1:]
        if in_force is None:
            held += 1
            command = torch.zeros(2)
        else:
            command = in_force[min(step - since, len(in_force) - 1)]
        info = sim.step(np.asarray(torch.as_tensor(command, dtype=torch.float64)))
        if sim.applied is None:
            failure, detail = FAILURES["diverged"], info.detail
            break
        controls.append(sim.applied.copy())
        poses.append(info.pose)
        speeds.append(info.speed_mps)
        qpos.append(sim.data.qpos.copy())
        if online is not None:
            code = terrain(torch.as_tensor(pose, dtype=torch.float32)[None])[0]
            t0 = clock()
            if online.observe(torch.as_tensor(pose), torch.as_tensor(sim.applied), code, torch.as_tensor(info.pose),
                              previous_pose=torch.as_tensor(poses[-3] if len(poses) > 2 else pose)):
                updated = online.predictor
                adapt_ms.append(1e3 * (clock() - t0))
                planner.set_predictor(updated)
        pose = info.pose
        if info.outcome is not None:
            failure, detail = FAILURES[info.outcome], info.detail
            break
    path = np.array(poses)
    control = np.array(controls, dtype=np.float64).reshape(-1, 2)
    traj = Trajectory(time_s=np.arange(len(path)) * cfg.control_dt_s, pose=path, control=control,
                      speed_cmd_mps=control[:, 1].copy(), speed_mps=np.array(speeds),
                      outcome="ok" if failure is None else failure, detail=detail,
                      world_name=sim.world.name, qpos=np.array(qpos))
    ms = np.array(plan_ms) if plan_ms else np.zeros(1)
    record = {
        "world": sim.world.name, "level": sim.world.level, "route": route.to_dict(),
        "success": failure is None, "failure": failure, "detail": detail,
        "time_s": time_s, "sim_s": len(controls) * cfg.control_dt_s,
        "distance_to_goal_m": float(math.hypot(path[-1, 0] - route.goal[0], path[-1, 1] - route.goal[1])),
        "path_length_m": float(np.hypot(*np.diff(path[:, :2], axis=0).T).sum()) if len(path) > 1 else 0.0,
        "abs_roll_rad": _abs_stats(path[:, 3]), "abs_pitch_rad": _abs_stats(path[:, 4]),
        "plan_ms": {"mean": float(ms.mean()), "p50": float(np.median(ms)), "max": float(ms.max()),
                    "steps": len(plan_ms)},
        "plan_ms_per_step": [round(v, 3) for v in plan_ms],
        "timing": _timing(config.timing, latency, held), "latency_periods": latency,
        "adaptations": len(adapt_ms), "adapt_ms": [round(v, 3) for v in adapt_ms],
        "path": np.round(path, 4).tolist(), "control": np.round(control, 4).tolist(),
        "speed_mps": np.round(np.array(speeds), 4).tolist(),
    }
    return TrialResult(record, traj)
