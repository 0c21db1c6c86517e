"""How much each hidden parameter moves a trained model's error: is the variation adaptation is for big enough?

For a run trained on the nominal robot (``--run``, default the VA run of ``make demo``) and the unseen worlds of
its dataset's test split, new exploration episodes are driven (the collection plan of ``collect``: the same
episode seeds, starts and commands in every setting), encoded with the run's SWAEs and scored with the
evaluation protocol (buffer from one episode, 8-step rollouts from the others). Settings: the nominal robot; each
parameter of the robot family (``sim.robots.FAMILY_RANGES``) at the low and the high end of its range with every
other one nominal (an end that is the nominal value is not driven twice); each hidden terrain multiplier
(``worlds.hidden.DEFAULT_RANGES``) at both ends on the nominal
robot; the ``target`` robot. Per setting and run (``--run`` takes several: each setting's episodes are driven
once and scored by every run): the 8-step MSE of the unadapted model (``prior``), of the model adapted on the
buffer (``adapted``) and, for a VA-type run, the ceiling (``ceiling``: the one coefficient vector per world that
minimises the scored rollout MSE on the query windows themselves, ``models.va.ceiling.rollout_optimal_alpha``
from the prior's and the buffer's coefficients; in-sample: whether the run's bases can represent the setting at
all, not a result), the means over worlds, and the prior's ratio to the run's nominal MSE.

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
from vertiadaptor.models.va.ceiling import rollout_optimal_alpha
from vertiadaptor.models.va.model import VA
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


def setting_problems(store: DatasetStore, encoder: TerrainEncoder, protocol: EvalProtocol) -> tuple[list, dict]:
    """The setting's store encoded and cut into the protocol's problems: the problems, and the skipped worlds and
    the episodes' outcomes (``{"skipped": ..., "outcomes": ...}``)."""
    for _ in encode_dataset(store, encoder):
        pass
    worlds, skipped = load_eval_worlds(store, store.world_hashes(), encoder.key, protocol)
    outcomes: dict[str, int] = {}
    for a in store.episode_attrs().values():
        outcomes[a["outcome"]] = outcomes.get(a["outcome"], 0) + 1
    return worlds, {"problems": len(worlds), "skipped": skipped, "outcomes": outcomes}


def score(worlds: list, model, protocol: EvalProtocol, ceiling: dict | None) -> dict:
    """Mean over the problems (a world and a buffer drive) of the prior's, the adapted model's and (a VA-type
    ``model`` with ``ceiling`` given: L-BFGS's ``max_iter`` and ``starts``) the ceiling's 8-step MSE."""
    mse: dict[str, list[float]] = {"prior": [], "adapted": []}
    bound = ceiling is not None and isinstance(model, VA) and model.fixed_alpha is None
    if bound:
        mse["ceiling"] = []
    for w in worlds:
        with torch.no_grad():
            fits = {"prior": model.prior(), "adapted": model.adapt(w.buffer(protocol.examples))}
            for name, fit in fits.items():
                mse[name].append(accuracy(fit, w.queries, protocol.horizon, model.delta_scale)["mse"])
        if bound:
            starts = {name: fit.alpha for name, fit in fits.items()}
            mse["ceiling"].append(rollout_optimal_alpha(model, w.queries, protocol.horizon, starts, **ceiling)[1])
    return {name: float(np.mean(v)) if v else None for name, v in mse.items()}


def main() -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--demo", type=Path, default=Path("out/demo"), help="a `vertiadaptor demo` output folder")
    ap.add_argument("--run", type=Path, nargs="+", default=None,
                    help="trained runs, each scored on the same episodes (default: DEMO/runs/va-s0)")
    ap.add_argument("--episodes", type=int, default=3, help="episodes per test world and setting")
    ap.add_argument("--seconds", type=float, default=45.0, help="seconds per episode")
    ap.add_argument("--seed", type=int, default=100, help="collection seed (another plan than the dataset's)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--only", default="", help="comma-separated setting names (default: every setting)")
    ap.add_argument("--no-ceiling", action="store_true", help="skip the VA-type runs' ceilings (the costly part)")
    ap.add_argument("--ceiling-iters", type=int, default=100, help="L-BFGS iterations of a ceiling run")
    ap.add_argument("--ceiling-starts", type=int, default=2, help="L-BFGS starts of a ceiling")
    args = ap.parse_args()
    torch.set_num_threads(1)
    run_dirs = args.run or [args.demo / "runs" / "va-s0"]
    models = {str(run_dir): load_run(run_dir).model.eval() for run_dir in run_dirs}
    data = DatasetStore(args.demo / "data.zarr")
    worlds = [data.world(key) for key in held_out_worlds(data, ("test",)).held]
    encoder = TerrainEncoder(args.demo / "swae-elevation", args.demo / "swae-semantic")
    protocol = EvalProtocol(examples=min(281, int(0.6 * args.seconds / DT_S)))
    cfg = CollectConfig(episodes_per_world=args.episodes, seconds=args.seconds, seed=args.seed)
    ceiling = None if args.no_ceiling else {"max_iter": args.ceiling_iters, "starts": args.ceiling_starts}
    chosen = [s for s in settings() if not args.only or s["setting"] in args.only.split(",")]
    executor = LocalExecutor(args.workers)
    rows, t0 = [], time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for k, setting in enumerate(chosen):
            t1 = time.perf_counter()
            store = drive_setting(setting, worlds, cfg, Path(tmp) / f"setting-{k:02d}", executor)
            problems, described = setting_problems(store, encoder, protocol)
            for run, model in models.items():
                row = {"setting": setting["setting"], "parameter": setting["parameter"], "value": setting["value"],
                       "run": run, **score(problems, model, protocol, ceiling), **described,
                       "wall_s": time.perf_counter() - t1}
                rows.append(row)
                print(json.dumps({k: row.get(k) for k in ("setting", "run", "prior", "adapted", "ceiling", "outcomes",
                                                          "wall_s")}), flush=True)
    by_parameter: dict[str, dict] = {}
    for run in models:
        mine = [r for r in rows if r["run"] == run]
        nominal = next((r["prior"] for r in mine if r["setting"] == "nominal"), None)
        for r in mine:
            r["prior_vs_nominal"] = r["prior"] / nominal if nominal and r["prior"] is not None else None
            if r["parameter"] is not None and r["prior_vs_nominal"] is not None:
                key = f"{r['value']:g}" if r["value"] is not None else "robot"
                by_parameter.setdefault(run, {}).setdefault(r["parameter"], {})[key] = round(r["prior_vs_nominal"], 3)
    return {"benchmark": "robot_sensitivity", "machine": describe_machine(torch.device("cpu")),
            "runs": list(models), "data": str(args.demo / "data.zarr"), "test_worlds": [w.name for w in worlds],
            "episodes_per_world": args.episodes, "seconds": args.seconds, "seed": args.seed,
            "protocol": dataclasses.asdict(protocol), "ceiling": ceiling, "prior_vs_nominal": by_parameter,
            "rows": rows, "wall_s": time.perf_counter() - t0}


if __name__ == "__main__":
    print(json.dumps(main()))
