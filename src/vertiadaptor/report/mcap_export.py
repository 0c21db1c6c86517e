"""MCAP files for Foxglove Studio: a drive of a dataset store, an evaluation's rollouts, a navigation run's trials.

Every message is JSON (message encoding ``json``, schema encoding ``jsonschema``). The 3D scene uses Foxglove's
own schemas, whose JSON schemas ship in ``foxglove_schemas/``; the scalar series for the Plot panel have small
schemas of their own. Per track (a pose sequence named NAME, with its body frame FRAME):

* ``/NAME/pose``: ``foxglove.PoseInFrame`` in frame ``world``, one a pose;
* ``/NAME/path``: ``foxglove.PosesInFrame``, the whole path, once, at the scene's first time;
* ``/tf``: ``foxglove.FrameTransform`` ``world`` -> FRAME, one a pose (FRAME ``base_link`` for the drive and
  the ground truth, ``NAME/base_link`` for the others);
* ``/NAME/state``: ``vertiadaptor.State``, the pose with roll, pitch and yaw in degrees, and the measured speed
  where the source has it, one a pose;
* ``/NAME/command``: ``vertiadaptor.Command``, ``[steer, speed]`` as applied from that step, where the source has
  commands.

The terrain under the tracks is ``/terrain`` (``foxglove.Grid``, field ``elevation`` in metres, its cells centred
on the height samples, the plane at the lowest height), once at the scene's first time; a navigation trial adds its
start and goal and its global path (``/NAME/route``, ``/NAME/guidance``: ``foxglove.PosesInFrame``, once). A
message's log and publish time is its step's time in nanoseconds from 0 (step ``k`` at ``k * DT_S``), so every
channel's times increase. Each file carries metadata records: ``source`` (what it was exported from) and one per track.
"""

from __future__ import annotations

import base64
import dataclasses
import json
from collections import Counter
from importlib import resources
from pathlib import Path

import numpy as np
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from .. import validate
from ..control import DT_S
from ..dataset.store import DatasetStore
from ..errors import InputError
from ..evaluate.trajectories import terrain_crop
from ..files import atomic_write, read_json
from ..frames import euler_zyx_to_quat
from ..worlds.world import World, load_worlds
from .inputs import load_results

WORLD_FRAME = "world"
BODY_FRAME = "base_link"
TERRAIN_MAX_CELLS = 512
"""the terrain grid of a drive or a navigation trial is thinned to at most this many cells a side"""
FLOAT32 = 7
"""``foxglove.NumericType`` FLOAT32"""


def _number(description: str) -> dict:
    return {"type": "number", "description": description}


OWN_SCHEMAS = {
    "vertiadaptor.State": {
        "title": "vertiadaptor.State", "description": "A pose in the world frame (x east, y north, z up), ZYX Euler "
                                                      "angles in degrees, and the measured forward speed",
        "type": "object",
        "properties": {"x": _number("m"), "y": _number("m"), "z": _number("m"), "roll_deg": _number("roll"),
                       "pitch_deg": _number("pitch"), "yaw_deg": _number("yaw, in (-180, 180]"),
                       "speed_mps": _number("measured forward speed, m/s (where the source has it)")},
        "required": ["x", "y", "z", "roll_deg", "pitch_deg", "yaw_deg"]},
    "vertiadaptor.Command": {
        "title": "vertiadaptor.Command", "description": "The command applied from this step to the next",
        "type": "object",
        "properties": {"steer": _number("steering, a fraction of the steering limit in [-1, 1]"),
                       "speed_mps": _number("commanded forward speed, m/s")},
        "required": ["steer", "speed_mps"]},
}
"""the JSON schemas of the scalar series"""


def schema_text(name: str) -> bytes:
    """The JSON schema of message schema ``name`` (a Foxglove one from ``foxglove_schemas/``, or our own)."""
    if name in OWN_SCHEMAS:
        return json.dumps(OWN_SCHEMAS[name], indent=2).encode()
    return resources.files(__package__).joinpath("foxglove_schemas", name.split(".", 1)[1] + ".json").read_bytes()


@dataclasses.dataclass
class Track:
    """A pose sequence to show: world poses ``pose`` (N, 6) at the times ``time_s`` (N,) (step ``k`` of a drive
    at ``k * DT_S``); ``control`` (M, 2) ``[steer, speed]`` applied from the first M times and measured speeds
    ``speed_mps`` (N,) where the source has them; ``about``: what the track is, for its metadata record."""

    name: str
    """topic prefix: ``/NAME/pose``, ``/NAME/path``, ..."""
    frame: str
    """body frame id of its transform"""
    time_s: np.ndarray
    pose: np.ndarray
    control: np.ndarray | None = None
    speed_mps: np.ndarray | None = None
    about: dict = dataclasses.field(default_factory=dict)

    def times_ns(self) -> np.ndarray:
        """``(N,)`` int64 nanoseconds of the poses."""
        return np.round(np.asarray(self.time_s, np.float64) * 1e9).astype(np.int64)


@dataclasses.dataclass
class Scene:
    """What one MCAP file shows: ``tracks``, the terrain ``terrain`` (a crop of
    :func:`vertiadaptor.evaluate.trajectories.terrain_crop`'s layout), marked places ``markers`` (topic -> world
    poses (K, 6), shown once, as ``foxglove.PosesInFrame``) and ``source`` (its metadata record)."""

    tracks: list[Track]
    terrain: dict | None
    source: dict
    markers: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class Message:
    time_ns: int
    topic: str
    schema: str
    data: dict


def _stamp(time_ns: int) -> dict:
    return {"sec": int(time_ns // 1_000_000_000), "nsec": int(time_ns % 1_000_000_000)}


def _poses(pose: np.ndarray) -> list[dict]:
    """``foxglove.Pose`` of each world pose ``(N, 6)``, the orientation from its ZYX roll, pitch, yaw."""
    w, x, y, z = euler_zyx_to_quat(np.asarray(pose[:, 3:6], np.float64)).T
    return [{"position": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
             "orientation": {"x": float(x[i]), "y": float(y[i]), "z": float(z[i]), "w": float(w[i])}}
            for i, p in enumerate(pose)]


def _track_messages(track: Track, scene_start_ns: int) -> list[Message]:
    times = track.times_ns()
    poses = _poses(track.pose)
    topic = f"/{track.name}"
    messages = [Message(scene_start_ns, f"{topic}/path", "foxglove.PosesInFrame",
                        {"timestamp": _stamp(scene_start_ns), "frame_id": WORLD_FRAME, "poses": poses})]
    degrees = np.degrees(track.pose[:, 3:6])
    for i, (t, pose) in enumerate(zip(times, poses)):
        messages.append(Message(t, f"{topic}/pose", "foxglove.PoseInFrame",
                                {"timestamp": _stamp(t), "frame_id": WORLD_FRAME, "pose": pose}))
        messages.append(Message(t, "/tf", "foxglove.FrameTransform",
                                {"timestamp": _stamp(t), "parent_frame_id": WORLD_FRAME, "child_frame_id": track.frame,
                                 "translation": pose["position"], "rotation": pose["orientation"]}))
        state = {"x": pose["position"]["x"], "y": pose["position"]["y"], "z": pose["position"]["z"],
                 "roll_deg": float(degrees[i, 0]), "pitch_deg": float(degrees[i, 1]), "yaw_deg": float(degrees[i, 2])}
        if track.speed_mps is not None:
            state["speed_mps"] = float(track.speed_mps[i])
        messages.append(Message(t, f"{topic}/state", "vertiadaptor.State", state))
    for t, (steer, speed) in zip(times, [] if track.control is None else track.control):
        messages.append(Message(t, f"{topic}/command", "vertiadaptor.Command",
                                {"steer": float(steer), "speed_mps": float(speed)}))
    return messages


def terrain_grid(terrain: dict, time_ns: int) -> dict:
    """A ``foxglove.Grid`` of a height-map crop (``x_min``, ``y_min``, ``cell_m``, ``heights[i][j]`` at
    ``x = x_min + j * cell_m``, ``y = y_min + i * cell_m``): cells centred on the samples, the plane at the lowest
    height, field ``elevation`` (float32, m)."""
    heights = np.asarray(terrain["heights"], "<f4")
    cell = float(terrain["cell_m"])
    return {"timestamp": _stamp(time_ns), "frame_id": WORLD_FRAME,
            "pose": {"position": {"x": float(terrain["x_min"]) - cell / 2, "y": float(terrain["y_min"]) - cell / 2,
                                  "z": float(heights.min())},
                     "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
            "column_count": int(heights.shape[1]), "cell_size": {"x": cell, "y": cell},
            "row_stride": 4 * int(heights.shape[1]), "cell_stride": 4,
            "fields": [{"name": "elevation", "offset": 0, "type": FLOAT32}],
            "data": base64.b64encode(heights.tobytes()).decode("ascii")}


def scene_messages(scene: Scene) -> list[Message]:
    """Every message of ``scene``, in time order (messages of one time in the order they were made)."""
    start = min(int(t.times_ns()[0]) for t in scene.tracks)
    messages = []
    if scene.terrain is not None:
        messages.append(Message(start, "/terrain", "foxglove.Grid", terrain_grid(scene.terrain, start)))
    for topic, poses in scene.markers.items():
        messages.append(Message(start, topic, "foxglove.PosesInFrame",
                                {"timestamp": _stamp(start), "frame_id": WORLD_FRAME, "poses": _poses(poses)}))
    for track in scene.tracks:
        messages += _track_messages(track, start)
    return sorted(messages, key=lambda m: m.time_ns)


def _metadata(values: dict) -> dict[str, str]:
    """An MCAP metadata record's strings: text as given, everything else as JSON."""
    return {str(k): v if isinstance(v, str) else json.dumps(v) for k, v in values.items()}


def write_scene(path: Path, scene: Scene) -> dict:
    """Write ``scene`` to the MCAP file ``path`` (atomically, zstd chunks); returns its messages per topic, the
    message count and the first and last time (s)."""
    messages = scene_messages(scene)
    assert len({t.name for t in scene.tracks}) == len(scene.tracks), [t.name for t in scene.tracks]

    def write(tmp: str) -> None:
        with open(tmp, "wb") as stream:
            writer = Writer(stream, compression=CompressionType.ZSTD)
            writer.start(library="vertiadaptor")
            schemas: dict[str, int] = {}
            channels: dict[str, tuple[int, str]] = {}
            sequence: dict[str, int] = {}
            for m in messages:
                if m.schema not in schemas:
                    schemas[m.schema] = writer.register_schema(m.schema, SchemaEncoding.JSONSchema,
                                                               schema_text(m.schema))
                if m.topic not in channels:
                    channels[m.topic] = (writer.register_channel(m.topic, MessageEncoding.JSON, schemas[m.schema]),
                                         m.schema)
                channel, schema = channels[m.topic]
                assert schema == m.schema, (m.topic, schema, m.schema)
                sequence[m.topic] = sequence.get(m.topic, -1) + 1
                writer.add_message(channel, log_time=m.time_ns, publish_time=m.time_ns, sequence=sequence[m.topic],
                                   data=json.dumps(m.data, separators=(",", ":"), allow_nan=False).encode())
            writer.add_metadata("source", _metadata(scene.source))
            for track in scene.tracks:
                writer.add_metadata(track.name, _metadata(track.about))
            writer.finish()

    atomic_write(Path(path), write)
    return {"topics": dict(sorted(Counter(m.topic for m in messages).items())), "messages": len(messages),
            "start_s": messages[0].time_ns / 1e9, "end_s": messages[-1].time_ns / 1e9}


# ---- sources ----------------------------------------------------------------------------------------------------

def drive_scene(store_path: Path, episode_id: str) -> Scene:
    """An episode of a dataset store: its poses, commands and measured speeds at the store's times, the terrain
    of its world under the path."""
    store = DatasetStore(store_path)
    episode = store.episode(episode_id)
    if episode.time_s[0] < 0:
        raise InputError(f"episode {episode_id} starts at {episode.time_s[0]} s, before 0",
                         Path(store_path) / "episodes" / episode_id)
    world = store.world(episode.world)
    attrs = {k: v for k, v in episode.attrs.items() if k != "arrays"}
    track = Track("drive", BODY_FRAME, episode.time_s, episode.pose, control=episode.control,
                  speed_mps=episode.speed_mps, about={"episode": episode_id, **attrs})
    return Scene([track], terrain_crop(world, episode.pose[:, :2], TERRAIN_MAX_CELLS),
                 {"source": "drive", "store": str(store_path), "episode": episode_id, "world": world.name,
                  "level": world.level})


def _poses_of(value: object, field: str, path: Path) -> np.ndarray:
    """A file's non-empty list of poses ``(N, 6)``, each finite."""
    if not isinstance(value, list) or not value:
        raise InputError(f"{field} must be a non-empty list of poses", path)
    return np.array([validate.vector(p, f"{field}[{i}]", path, length=6) for i, p in enumerate(value)])


def _terrain_of(value: object, path: Path) -> dict:
    """A results file's terrain crop, checked: ``x_min``, ``y_min``, ``cell_m`` > 0 and a rectangle of finite
    heights."""
    terrain = validate.has_keys(validate.mapping(value, "trajectories.terrain", path),
                                ("x_min", "y_min", "cell_m", "heights"), "trajectories.terrain", path)
    for key in ("x_min", "y_min"):
        validate.number(terrain[key], f"trajectories.terrain.{key}", path)
    validate.number(terrain["cell_m"], "trajectories.terrain.cell_m", path, above=0)
    rows = terrain["heights"]
    if not isinstance(rows, list) or not rows or not isinstance(rows[0], list) or not rows[0]:
        raise InputError("trajectories.terrain.heights must be a non-empty list of rows", path)
    for i, row in enumerate(rows):
        validate.vector(row, f"trajectories.terrain.heights[{i}]", path, length=len(rows[0]))
    return terrain


def evaluation_scene(directory: Path) -> Scene:
    """The rollouts of an evaluation's ``results.json`` (its ``trajectories`` section): the query's ground truth
    and every label's open-loop prediction from the same first pose, at the episode's times, on the terrain
    crop under them."""
    path = Path(directory) / "results.json"
    results = load_results(path)
    if "trajectories" not in results:
        raise InputError("no trajectories section (results written before it existed): run `vertiadaptor "
                         "evaluate` again", path)
    shown = validate.has_keys(validate.mapping(results["trajectories"], "trajectories", path),
                              ("ground_truth", "predicted", "start", "dt_s"), "trajectories", path)
    start = validate.integer(shown["start"], "trajectories.start", path, at_least=0)
    dt_s = validate.number(shown["dt_s"], "trajectories.dt_s", path, above=0)
    truth = _poses_of(shown["ground_truth"], "trajectories.ground_truth", path)
    tracks = [Track("ground_truth", BODY_FRAME, (start + np.arange(len(truth))) * dt_s, truth,
                    about={"what": "logged poses of the query"})]
    seeds = shown.get("seed") or {}
    for label, poses in validate.mapping(shown["predicted"], "trajectories.predicted", path).items():
        predicted = _poses_of(poses, f"trajectories.predicted.{label}", path)
        tracks.append(Track(f"predicted/{label}", f"{label}/base_link", (start + np.arange(len(predicted))) * dt_s,
                            predicted, about={"what": "open-loop rollout from the query's first pose", "label": label,
                                         "seed": seeds.get(label)}))
    terrain = _terrain_of(shown["terrain"], path) if "terrain" in shown else None
    source = {"source": "evaluation", "results": str(path),
              **{k: shown[k] for k in ("world", "level", "kind", "episode", "start") if k in shown}}
    return Scene(tracks, terrain, source)


def _navigation_file(given: Path) -> Path:
    """``given`` itself when it is a file, else ``given/navigation.json``."""
    path = Path(given)
    path = path if path.is_file() else path / "navigation.json"
    if not path.is_file():
        raise InputError("missing file", path)
    return path


def _trial_track(trial_file: Path, name: str, summary: dict) -> tuple[Track, dict]:
    """The track of a trial file (``OUT/trials/<world>/<method>/trial-<k>.json``) and its record."""
    record = validate.has_keys(validate.mapping(read_json(trial_file), "trial", trial_file),
                               ("path", "control", "speed_mps", "route"), "trial", trial_file)
    pose = _poses_of(record["path"], "path", trial_file)
    control = record["control"]
    if not isinstance(control, list) or len(control) > len(pose):
        raise InputError(f"control must be a list of at most {len(pose)} commands", trial_file)
    control = np.array([validate.vector(c, f"control[{i}]", trial_file, length=2) for i, c in enumerate(control)])
    speed = np.array(validate.vector(record["speed_mps"], "speed_mps", trial_file, length=len(pose)))
    dt_s = validate.number(record.get("sim_s"), "sim_s", trial_file, above=0) / len(control) if len(control) else DT_S
    about = {k: summary.get(k) for k in ("method", "trial", "robot", "level", "success", "failure", "time_s")}
    track = Track(name, f"{name}/base_link", np.arange(len(pose)) * dt_s, pose, control=control.reshape(-1, 2),
                  speed_mps=speed, about={**about, "file": str(trial_file)})
    return track, record


def navigation_scene(given: Path, world_name: str | None = None, trial: int | None = None,
                     worlds_dir: Path | None = None) -> Scene:
    """The trials of one world of a navigation result (``given``: navigation.json or the folder holding it): each
    method's driven path with its commands and speeds, the route's start and goal and the path a guided trial
    followed (``/NAME/route``, ``/NAME/guidance``), on the world's terrain when ``worlds_dir`` holds it. Tracks
    are named ``METHOD/trial-K`` (``ROBOT/METHOD/trial-K`` when the file holds several robots)."""
    path = _navigation_file(given)
    navigation = validate.mapping(read_json(path), "navigation", path)
    trials = navigation.get("trials")
    if not isinstance(trials, list) or not all(isinstance(t, dict) and {"world", "file", "trial"} <= t.keys()
                                               for t in trials):
        raise InputError("not a navigation result: no list of trials with world, file and trial", path)
    worlds = sorted({str(t["world"]) for t in trials})
    if world_name is None:
        if len(worlds) != 1:
            raise InputError(f"holds the trials of {len(worlds)} worlds ({', '.join(worlds) or 'none'}): "
                             "choose one with world", path, field="world")
        world_name = worlds[0]
    chosen = [t for t in trials if t["world"] == world_name and (trial is None or t["trial"] == trial)]
    if not chosen:
        raise InputError(f"no trial {'' if trial is None else f'{trial} '}of world {world_name!r} "
                         f"(worlds: {', '.join(worlds)})", path)
    world = _world(worlds_dir, world_name) if worlds_dir is not None else None
    several_robots = len({t.get("robot") for t in chosen}) > 1
    tracks, markers = [], {}
    for t in chosen:
        trial_file = path.parent / validate.text(t["file"], "trials[].file", path)
        name = f"{trial_file.parent.name}/trial-{validate.integer(t['trial'], 'trials[].trial', path)}"
        name = f"{t.get('robot')}/{name}" if several_robots else name
        if name in [k.name for k in tracks]:
            raise InputError(f"lists trial {name} twice", path)
        track, record = _trial_track(trial_file, name, t)
        tracks.append(track)
        route = validate.mapping(record["route"], "route", trial_file)
        ends = np.array([validate.vector(route.get(k), f"route.{k}", trial_file, length=2) for k in ("start", "goal")])
        markers[f"/{name}/route"] = _ground_poses(ends, world, track.pose[0, 2])
        if record.get("guidance"):
            points = np.array([validate.vector(p, f"guidance.points[{i}]", trial_file, length=2)
                               for i, p in enumerate(record["guidance"].get("points") or [])]).reshape(-1, 2)
            if len(points):
                markers[f"/{name}/guidance"] = _ground_poses(points, world, track.pose[0, 2])
    terrain = None if world is None else terrain_crop(
        world, np.vstack([np.vstack([t.pose[:, :2] for t in tracks])] + [m[:, :2] for m in markers.values()]),
        TERRAIN_MAX_CELLS)
    return Scene(tracks, terrain, {"source": "navigation", "navigation": str(path), "world": world_name,
                                   **({} if trial is None else {"trial": trial})}, markers)


def _world(worlds_dir: Path, name: str) -> World:
    worlds = {w.name: w for w in load_worlds(worlds_dir)}
    if name not in worlds:
        raise InputError(f"no world {name!r} (it holds {', '.join(sorted(worlds))})", worlds_dir)
    return worlds[name]


def _ground_poses(xy: np.ndarray, world: World | None, z: float) -> np.ndarray:
    """Poses ``(K, 6)`` at the points ``xy`` ``(K, 2)`` on the world's ground (at height ``z`` without a world),
    level, each heading for the next point (the last as the one before it)."""
    heading = np.arctan2(*np.diff(xy, axis=0)[:, ::-1].T) if len(xy) > 1 else np.zeros(0)
    yaw = np.append(heading, heading[-1] if len(heading) else 0.0)
    height = world.height_at(xy) if world is not None else np.full(len(xy), z)
    return np.column_stack([xy, height, np.zeros(len(xy)), np.zeros(len(xy)), yaw])


def export_mcap(out: Path, *, data: Path | None = None, episode: str | None = None, evaluation: Path | None = None,
                navigation: Path | None = None, world: str | None = None, trial: int | None = None,
                worlds: Path | None = None) -> dict:
    """Write the MCAP file ``out`` of one source: a store's episode (``data``, ``episode``), an evaluation's
    rollouts (``evaluation``, the folder of its results.json) or a navigation run's trials (``navigation`` and
    ``world``, ``trial``, ``worlds``); returns the file, its source and :func:`write_scene`'s summary."""
    if data is not None:
        scene = drive_scene(data, episode)
    elif evaluation is not None:
        scene = evaluation_scene(evaluation)
    else:
        scene = navigation_scene(navigation, world, trial, worlds)
    return {"out": str(out), "source": scene.source["source"], "tracks": [t.name for t in scene.tracks],
            **write_scene(out, scene)}
