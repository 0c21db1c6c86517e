"""Closed-loop drives into a dataset store: every trial of a navigation benchmark as an episode of exploration
policy :data:`PLANNER_POLICY`, beside the store's exploration drives, so that an evaluation scores adapted
models on what a planner makes the robot do (``evaluate --query-policy planner``; docs/navigation.md).

An episode holds the trial as driven (the exploration drive before it is not recorded): the logged poses,
the applied commands and the measured speed of its file (``OUT/trials/...json``, at its 4-decimal resolution:
1e-4 m and 1e-4 rad, far below the pose noise), its first logged pose as ``start``. Its id is
``WORLD-KEY8-planner-METHOD-kkkk`` (``METHOD`` the method's file-name form, ``k`` the trial); its ``policy``
attribute names the planner's method, the trial, the route and a digest of the trial's settings, so that a
second recording of the same trials skips them and one of other settings is refused. A trial the simulator
ended before its first transition is not recorded.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from ..control import DT_S
from ..dataset.store import DatasetStore, Episode
from ..errors import InputError
from ..files import check_name, read_json
from ..sim.robots import robot_record
from ..worlds.world import World
from .benchmark import BenchmarkConfig, method_slug
from .trial import FAILURES

PLANNER_POLICY = "planner"
"""the exploration policy (``policy.type``) of a recorded trial"""
RECORDED_ATTRS = ("policy", "robot")
"""what a recorded episode already in the store must share with the trial that would write it again"""
OUTCOMES = {cause: outcome for outcome, cause in FAILURES.items()}
"""a trial's failure cause -> the store's episode outcome (a reached goal and a timeout are ``ok``)"""


def settings_digest(settings: dict) -> str:
    """16 hex digits of the SHA-256 of a trial's settings (its method's included), as JSON with sorted keys."""
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]


def trial_episode(record: dict, world: World, robot: dict, source: Path) -> Episode | None:
    """The trial ``record`` (a trial file's content, read from ``source``) driven on ``world`` by ``robot``
    (``sim.robots.robot_record``) as an episode; None for a trial without a transition. InputError naming
    ``source`` if its arrays do not fit together."""
    pose = np.asarray(record["path"], dtype=np.float64).reshape(-1, 6)
    control = np.asarray(record["control"], dtype=np.float64).reshape(-1, 2)
    speed = np.asarray(record["speed_mps"], dtype=np.float64)
    steps = len(control)
    if steps == 0:
        return None
    if len(pose) != steps + 1 or len(speed) != steps + 1:
        raise InputError(f"the trial holds {len(pose)} poses, {steps} commands and {len(speed)} speeds; a drive of "
                         "T commands has T+1 poses and speeds", source)
    route = {k: v for k, v in record["route"].items() if k != "certified_path"}
    policy = {"type": PLANNER_POLICY, "method": record["method"], "trial": int(record["trial"]), "route": route,
              "timing": (record.get("timing") or {}).get("mode"), "settings": settings_digest(record["settings"])}
    key = world.content_hash()
    episode_id = check_name(f"{world.name}-{key[:8]}-{PLANNER_POLICY}-{method_slug(record['method'])}-"
                            f"{int(record['trial']):04d}", "episode id", source)
    start = [float(pose[0, 0]), float(pose[0, 1]), float(pose[0, 5])]
    attrs = {"world_name": world.name, "level": world.level, "kind": world.kind,
             "outcome": OUTCOMES.get(record["failure"], "ok"), "detail": record["detail"], "seed": 0, "start": start,
             "steps": steps, "policy": policy, "robot": robot, "success": bool(record["success"]), "source": "navigate"}
    return Episode(id=episode_id, world=key, time_s=np.arange(steps + 1) * DT_S, pose=pose,
                   control=control.astype(np.float32), speed_cmd_mps=control[:, 1].astype(np.float32),
                   speed_mps=speed.astype(np.float32), attrs=attrs)


def record_trials(store: DatasetStore, out: Path, trials: list[dict], worlds: list[World],
                  config: BenchmarkConfig) -> dict:
    """Write every trial of ``trials`` (navigation.json's summaries, their ``file`` relative to ``out``) on one
    of ``worlds`` into ``store`` as an episode (:func:`trial_episode`, the robot ``config`` gives the world),
    the worlds with them; trials the store holds from the same settings are skipped, and one it holds from
    other settings is refused before anything is written. Returns {store, new, skipped, unrecorded (trials
    without a transition)}."""
    by_name = {w.name: w for w in worlds}
    drives: dict[str, list[Episode]] = {}
    unrecorded = []
    for summary in trials:
        world = by_name[summary["world"]]
        path = Path(out) / summary["file"]
        robot = robot_record(config.robot.for_world(world, world.seed))
        episode = trial_episode(read_json(path), world, robot, path)
        if episode is None:
            unrecorded.append(str(summary["file"]))
        else:
            drives.setdefault(world.name, []).append(episode)
    new, skipped = store.write_missing([(by_name[name], eps) for name, eps in drives.items()], RECORDED_ATTRS,
                                       "another navigation run", field="record")
    return {"store": str(store.path), "new": len(new), "skipped": len(skipped), "unrecorded": unrecorded}
