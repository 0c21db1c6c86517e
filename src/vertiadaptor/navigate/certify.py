"""Certified routes: start/goal pairs the benchmark's robot has driven in the simulator (docs/navigation.md,
"Certified routes").

A **candidate** of a world is a drive from rest: candidate ``c`` draws, from the seed
``[CertifyConfig.seed, world seed, c]``, a start (x, y) uniform in the square ``margin_m + length_m`` inside
the edge (so the goal, less than ``length_m`` from it, keeps ``margin_m``), a start yaw uniform in
[-pi, pi) and a policy seed; the policy is the paper's sinusoidal exploration
(``sim.SinusoidExploration`` drawn from the policy seed) with its steering scaled to ``steer_amplitude`` (so
the car wanders but gets somewhere), and the policy seed also seeds the robot's pose noise. The drive stops
at the first step whose straight-line distance from the start reaches ``length_m``: that pose's (x, y) is the
route's goal. It is **certified** when

* no simulator outcome (flip, stuck, out of bounds, diverged) ended it before that step, within
  ``drive_s``;
* its replay, ``sim.drive`` of the same policy from the same start for the steps to arrival (the first step
  within ``goal_radius_m`` of the goal), ends ``ok`` within the goal radius with the candidate's very poses
  (at most ``REPLAY_TOLERANCE_M`` apart).

The certificate records the robot, the world's name and content hash, the policy (kind, seed, amplitude and
its drawn parameters), the noise seed, the start (x, y, yaw), the goal, the steps to arrival and the driven
path up to arrival (every ``path_stride``-th pose and the arrival pose); :func:`replay` drives it again.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..errors import ConfigError, InputError
from ..sim.exploration import SinusoidExploration
from ..sim.robots import robot_from_mapping, robot_record
from ..sim.simulator import SimConfig, Simulator, drive
from ..sim.vehicle import VehicleConfig
from ..worlds.world import World
from .routes import Route

POLICY_KIND = "sinusoid"
REPLAY_TOLERANCE_M = 1e-6
"""largest difference (m or rad) between a candidate's poses and its replay's for the route to count"""
REJECTIONS = ("flipped", "stuck", "out_of_bounds", "diverged", "timeout", "replay_mismatch")
"""why a candidate is not certified: a simulator outcome, ``drive_s`` ran out before ``length_m`` was
reached, or its replay did not reproduce it"""


@dataclasses.dataclass(frozen=True)
class CertifyConfig:
    """How candidate drives are drawn and cut to routes (module docstring)."""

    length_m: float = 15.0
    """straight-line start-goal distance of a certified route"""
    goal_radius_m: float = 1.5
    """a certificate arrives within this distance (xy) of its goal (the trials' goal radius)"""
    margin_m: float = 4.0
    """closest a start or goal may be to the world edge (as routes' margin)"""
    candidates: int = 20
    """candidate drives tried per world at most"""
    drive_s: float = 30.0
    """longest candidate drive (simulated seconds)"""
    steer_amplitude: float = 0.4
    """steering amplitude of the exploration policy, a fraction of the steering limit"""
    path_stride: int = 5
    """the certified path keeps every this many control steps (and the arrival pose)"""
    seed: int = 0
    """seed of the candidates' starts and policies"""

    def __post_init__(self) -> None:
        if not (self.length_m > self.goal_radius_m > 0 and self.margin_m >= 0 and self.drive_s > 0):
            raise ConfigError(f"need length_m > goal_radius_m > 0, margin_m >= 0 and drive_s > 0; got {self}")
        if not (self.candidates >= 1 and self.path_stride >= 1 and 0 < self.steer_amplitude <= 1 and self.seed >= 0):
            raise ConfigError(f"need candidates >= 1, path_stride >= 1, steer_amplitude in (0, 1], seed >= 0; "
                              f"got {self}")


def exploration_policy(seed: int, steer_amplitude: float) -> SinusoidExploration:
    """The candidates' policy: ``SinusoidExploration`` drawn from ``seed``, steering scaled to ``steer_amplitude``."""
    policy = SinusoidExploration.sample(np.random.default_rng(seed))
    return dataclasses.replace(policy, steer_amplitude=float(steer_amplitude))


@dataclasses.dataclass(frozen=True)
class Candidate:
    """Candidate ``index`` of a world: its start (x, y, yaw) and policy seed."""

    index: int
    start: tuple[float, float, float]
    policy_seed: int


def candidate(world: World, index: int, config: CertifyConfig) -> Candidate:
    """Candidate ``index`` of ``world`` (module docstring); InputError when the world has no room inside the
    margin for a route."""
    half = world.half_m - config.margin_m - config.length_m
    if half <= 0:
        raise InputError(f"world {world.name} ({world.size_m:g} m) has no room for a {config.length_m:g} m route "
                         f"{config.margin_m:g} m inside its edge")
    rng = np.random.default_rng([config.seed, int(world.seed), index])
    x, y = rng.uniform(-half, half, size=2)
    yaw = rng.uniform(-math.pi, math.pi)
    return Candidate(index, (float(x), float(y), float(yaw)), int(rng.integers(2**32)))


@dataclasses.dataclass
class Outcome:
    """A candidate's drive: ``certificate`` when certified, else ``rejected`` (one of :data:`REJECTIONS`)."""

    candidate: Candidate
    certificate: dict | None = None
    rejected: str | None = None
    detail: str = ""


def _arrival(poses: np.ndarray, goal: np.ndarray, radius: float) -> int:
    """The first step whose pose is within ``radius`` (xy) of ``goal``."""
    return int(np.argmax(np.hypot(*(poses[:, :2] - goal).T) <= radius))


def certify_candidate(sim: Simulator, cand: Candidate, config: CertifyConfig) -> Outcome:
    """Drive ``cand`` on ``sim``'s world and certify it (module docstring)."""
    world, dt = sim.world, sim.config.control_dt_s
    policy = exploration_policy(cand.policy_seed, config.steer_amplitude)
    x0, y0, yaw0 = cand.start
    poses = [sim.reset(x0, y0, yaw0, noise_seed=cand.policy_seed)]
    for k in range(int(round(config.drive_s / dt))):
        info = sim.step(policy(k * dt))
        if sim.applied is None or info.outcome is not None:
            return Outcome(cand, rejected=info.outcome, detail=f"after {(k + 1) * dt:.1f} s: {info.detail}")
        poses.append(info.pose)
        if math.hypot(info.pose[0] - x0, info.pose[1] - y0) >= config.length_m:
            break
    else:
        return Outcome(cand, rejected="timeout", detail=f"{config.length_m:g} m not reached in {config.drive_s:g} s")
    path = np.array(poses)
    goal = path[-1, :2].copy()
    steps = _arrival(path, goal, config.goal_radius_m)
    again = drive(world, policy, steps * dt, start=cand.start, sim=sim, noise_seed=cand.policy_seed)
    gap = float(np.abs(again.pose - path[:steps + 1]).max()) if len(again.pose) == steps + 1 else math.inf
    if again.outcome != "ok" or gap > REPLAY_TOLERANCE_M:
        return Outcome(cand, rejected="replay_mismatch", detail=f"replay {again.outcome}, poses {gap:.3g} apart")
    kept = sorted({*range(0, steps + 1, config.path_stride), steps})
    certificate = {
        "robot": robot_record(sim.vehicle), "world": world.name, "world_hash": world.content_hash(),
        "policy": {"kind": POLICY_KIND, "seed": cand.policy_seed, "steer_amplitude": config.steer_amplitude,
                   "parameters": policy.to_dict()},
        "noise_seed": cand.policy_seed, "candidate": cand.index,
        "start": [x0, y0, yaw0], "goal": goal.tolist(), "goal_radius_m": config.goal_radius_m,
        "steps_to_arrival": steps, "control_dt_s": dt,
        "path": np.round(path[kept], 4).tolist(), "path_steps": kept,
    }
    return Outcome(cand, certificate=certificate)


def certified_route(certificate: dict, index: int, level: str | None = None) -> Route:
    """The route of a certificate: its start, start yaw, goal and certified path (the path's xy, then the goal)."""
    x, y, yaw = certificate["start"]
    goal = tuple(map(float, certificate["goal"]))
    way = tuple((float(p[0]), float(p[1])) for p in certificate["path"]) + (goal,)
    return Route(certificate["world"], index, (float(x), float(y)), goal, "certified", start_yaw=float(yaw),
                 level=level, certified_path=way)


def replay(world: World, certificate: dict, sim: Simulator | None = None):
    """Drive ``certificate`` again: ``sim.drive`` of its policy from its start for its steps to arrival, with its
    noise seed, on ``sim`` (default: a simulator of ``world`` with the certificate's robot); the ``Trajectory``."""
    if certificate["world_hash"] != world.content_hash():
        raise InputError(f"certificate of world {certificate['world']} (hash {certificate['world_hash']}) replayed "
                         f"on {world.name} (hash {world.content_hash()})")
    if sim is None:
        sim = Simulator(world, SimConfig(vehicle=robot_from_mapping(certificate["robot"])))
    policy = exploration_policy(certificate["policy"]["seed"], certificate["policy"]["steer_amplitude"])
    return drive(world, policy, certificate["steps_to_arrival"] * sim.config.control_dt_s,
                 start=tuple(certificate["start"]), sim=sim, noise_seed=certificate["noise_seed"])


def certify_world(world: World, robot: VehicleConfig, config: CertifyConfig, count: int) -> dict:
    """Candidates of ``world`` driven by ``robot`` in order until ``count`` are certified or ``config.candidates``
    were tried: ``name``, ``content_hash``, ``level``, ``candidates`` (tried), ``certified``, ``rejected``
    (causes counted) and ``certificates``."""
    sim = Simulator(world, SimConfig(vehicle=robot))
    certificates, rejected, tried = [], {}, 0
    for index in range(config.candidates):
        if len(certificates) == count:
            break
        outcome = certify_candidate(sim, candidate(world, index, config), config)
        tried += 1
        if outcome.certificate is None:
            rejected[outcome.rejected] = rejected.get(outcome.rejected, 0) + 1
        else:
            certificates.append(outcome.certificate)
    return {"name": world.name, "content_hash": world.content_hash(), "level": world.level, "candidates": tried,
            "certified": len(certificates), "rejected": dict(sorted(rejected.items())), "certificates": certificates}
