"""How much each hidden parameter moves a trained model's error: is the variation adaptation is for big enough?

For a run trained on the nominal robot (``--run``, default the VA run of ``make demo``) and the unseen worlds of
its dataset's test split, new exploration episodes are driven (the collection plan of ``collect``: the same
episode seeds, starts and commands in every setting), encoded with the run's SWAEs and scored with the
evaluation protocol (buffer from one episode, 8-step rollouts from the others). Settings: the nominal robot; each
parameter of the robot family (``sim.robots.FAMILY_RANGES``) at the low and the high end of its range with every
other one nominal (an end that is the nominal value is not driven twice); each hidden terrain multiplier
(``worlds.hidden.DEFAULT_RANGES``) at both ends on the nominal
robot; the ``target`` robot. Per setting: the 8-step MSE of the unadapted model (``prior``) and of the model
adapted on the buffer (``adapted``), the mean over worlds, and the prior's ratio to its nominal MSE.

Last stdout line: one JSON object (``machine`` says which CPU ran it).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from vertiadaptor.collect.collector import CollectConfig, plan_episodes, run_chunk
from vertiadaptor.dataset.splits import held_out_worlds
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.devices import describe_machine
from vertiadaptor.embed.encoding import TerrainEncoder, encode_dataset
from vertiadaptor.evaluate.protocol import EvalProtocol, load_eval_worlds
from vertiadaptor.models import load_run
from vertiadaptor.models.metrics import accuracy
from vertiadaptor.parallel import LocalExecutor
from vertiadaptor.sim.robots import FAMILY_RANGES, named_robots, robot_record
from vertiadaptor.sim.simulator import DT_S
from vertiadaptor.sim.vehicle import VehicleConfig
from vertiadaptor.worlds.hidden import DEFAULT_RANGES


def family_robot(name: str, value: float) -> VehicleConfig:
    """The nominal robot with one family parameter (``FAMILY_RANGES`` units) set to ``value``."""
    nominal = VehicleConfig()
    unsprung = nominal.total_mass_kg - nominal.chassis_mass_kg
    field = {"mass": ("chassis_mass_kg", value - unsprung), "com_height": ("com_offset_z_m", value),
             "friction": ("tyre_friction_scale", value), "torque": ("wheel_torque_limit_nm", value),
             "free_speed": ("motor_free_speed_radps", value),
             "radius": ("wheel_radius_m", nominal.wheel_radius_m * value),
             "steering": ("max_steer_rad", math.radians(value)), "offset": ("steer_offset_rad", math.radians(value)),
             "lag": ("steer_lag_s", value), "latency": ("latency_steps", int(round(value))),
             "pose_noise": ("pose_noise_m", value), "attitude_noise": ("attitude_noise_rad", math.radians(value))}[name]
    return dataclasses.replace(nominal, name=f"{name}={value:g}", **dict([field]))


def settings() -> list[dict]:
    """Every setting: a name, the parameter and its value, the robot and the hidden terrain."""
    out = [{"setting": "nominal", "parameter": None, "value": None, "robot": VehicleConfig(), "hidden": None}]
    nominal = VehicleConfig()
    for name, (low, high) in FAMILY_RANGES.items():
        out += [{"setting": f"{name}={v:g}", "parameter": name, "value": v, "robot": family_robot(name, v),
                 "hidden": None} for v in (low, high)
                if dataclasses.replace(family_robot(name, v), name=nominal.name) != nominal]
    for name, (low, high) in DEFAULT_RANGES.items():
        out += [{"setting": f"hidden.{name}={v:g}", "parameter": f"hidden.{name}", "value": v,
                 "robot": VehicleConfig(), "hidden": {name: v}} for v in (low, high)]
    out.append({"setting": "target", "parameter": "target", "value": None, "robot": named_robots()["target"],
                "hidden": None})
    return out


def drive_setting(setting: dict, worlds: list, cfg: CollectConfig, folder: Path, executor) -> DatasetStore:
    """A store of the setting's episodes: the nominal plan, driven by the setting's robot on its worlds."""
    files = []
    for world in worlds:
        changed = world if setting["hidden"] is None else dataclasses.replace(
            world, hidden=dataclasses.replace(world.hidden, **setting["hidden"]))
        files.append((changed.save(folder / "worlds" / world.name), changed))
    plan = plan_episodes([(path, w) for (path, _), w in zip(files, worlds)], cfg)
    record = robot_record(setting["robot"])
    by_name = {changed.name: (str(path), changed.content_hash()) for path, changed in files}
    tasks = []
    for task in plan:
        path, key = by_name[Path(task.world_path).name.removesuffix(".world.npz")]
        tasks.append(dataclasses.replace(task, world_path=path, world_hash=key, robot=record))
    store = DatasetStore(folder / "data.zarr", create=True)
    with store.writing():
        for _, changed in files:
            store.add_world(changed)
        chunks = [tuple(t for t in tasks if t.world_path == path) for path, _ in by_name.values()]
        for episodes in executor.imap_unordered(run_chunk, chunks):
            for episode in episodes:
                store.write_episode(episode)
    return store


def score(store: DatasetStore, encoder: TerrainEncoder, model, protocol: EvalProtocol) -> dict:
    """Mean over worlds of the prior's and the adapted model's 8-step MSE, and the episodes' outcomes."""
    for _ in encode_dataset(store, encoder):
        pass
    worlds, skipped = load_eval_worlds(store, store.world_hashes(), encoder.key, protocol)
    prior, adapted = [], []
    with torch.no_grad():
        for w in worlds:
            prior.append(accuracy(model.prior(), w.queries, protocol.horizon, model.delta_scale)["mse"])
            adapted.append(accuracy(model.adapt(w.buffer(protocol.examples)), w.queries, protocol.horizon,
                                    model.delta_scale)["mse"])
    outcomes: dict[str, int] = {}
    for a in store.episode_attrs().values():
        outcomes[a["outcome"]] = outcomes.get(a["outcome"], 0) + 1
    return {"prior": float(np.mean(prior)) if prior else None, "adapted": float(np.mean(adapted)) if adapted else None,
            "worlds": len(worlds), "skipped": skipped, "outcomes": outcomes}


def main() -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--demo", type=Path, default=Path("out/demo"), help="a `vertiadaptor demo` output folder")
    ap.add_argument("--run", type=Path, default=None, help="trained run (default: DEMO/runs/va-s0)")
    ap.add_argument("--episodes", type=int, default=3, help="episodes per test world and setting")
    ap.add_argument("--seconds", type=float, default=45.0, help="seconds per episode")
    ap.add_argument("--seed", type=int, default=100, help="collection seed (another plan than the dataset's)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--only", default="", help="comma-separated setting names (default: every setting)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    run_dir = args.run or args.demo / "runs" / "va-s0"
    run = load_run(run_dir)
    run.model.eval()
    data = DatasetStore(args.demo / "data.zarr")
    worlds = [data.world(key) for key in held_out_worlds(data, ("test",)).held]
    encoder = TerrainEncoder(args.demo / "swae-elevation", args.demo / "swae-semantic")
    protocol = EvalProtocol(examples=min(281, int(0.6 * args.seconds / DT_S)))
    cfg = CollectConfig(episodes_per_world=args.episodes, seconds=args.seconds, seed=args.seed)
    chosen = [s for s in settings() if not args.only or s["setting"] in args.only.split(",")]
    executor = LocalExecutor(args.workers)
    rows, t0 = [], time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for k, setting in enumerate(chosen):
            t1 = time.perf_counter()
            store = drive_setting(setting, worlds, cfg, Path(tmp) / f"setting-{k:02d}", executor)
            row = {"setting": setting["setting"], "parameter": setting["parameter"], "value": setting["value"],
                   **score(store, encoder, run.model, protocol), "wall_s": time.perf_counter() - t1}
            rows.append(row)
            print(json.dumps({k: row[k] for k in ("setting", "prior", "adapted", "outcomes", "wall_s")}), flush=True)
    nominal = next((r["prior"] for r in rows if r["setting"] == "nominal"), None)
    for r in rows:
        r["prior_vs_nominal"] = r["prior"] / nominal if nominal and r["prior"] is not None else None
    by_parameter = {}
    for r in rows:
        if r["parameter"] is not None and r["prior_vs_nominal"] is not None:
            by_parameter.setdefault(r["parameter"], {})[f"{r['value']:g}" if r["value"] is not None else "robot"] = \
                round(r["prior_vs_nominal"], 3)
    return {"benchmark": "robot_sensitivity", "machine": describe_machine(torch.device("cpu")), "run": str(run_dir),
            "data": str(args.demo / "data.zarr"), "test_worlds": [w.name for w in worlds],
            "episodes_per_world": args.episodes, "seconds": args.seconds, "seed": args.seed,
            "protocol": dataclasses.asdict(protocol), "nominal_prior_mse": nominal,
            "prior_vs_nominal": by_parameter, "rows": rows, "wall_s": time.perf_counter() - t0}


if __name__ == "__main__":
    print(json.dumps(main()))
