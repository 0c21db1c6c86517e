"""`dataset import-rosbag`: synthetic drives written as ROS 1 and ROS 2 bags, imported and compared with the truth.

The truth is a drive around a circle (radius 3 m, 1.5 m/s) on a plane inclined along y, so roll, pitch and yaw
all change and yaw crosses +-pi. It is *piecewise linear in time* between knots every 0.3 s (position and the
unwrapped angles at the knots from the circle, straight in between), and every knot is also a pose message;
the other pose messages (50 Hz with +-4 ms jitter) lie on the same straight pieces. Linear interpolation of
consecutive messages therefore reproduces the truth exactly at any time, and "to 1e-6" bounds only rounding:
nanosecond stamps, the quaternion round trip, float32 controls and speeds. Commands (20 Hz, offset 13 ms) are
step functions by nature: the truth at a grid time is the last command stamped at or before it.
"""

from __future__ import annotations

import contextlib
import json
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from vertiadaptor import cli
from vertiadaptor.dataset.rosbag import typestore
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.frames import euler_zyx_to_quat, wrap_angle
from vertiadaptor.worlds.world import World

T0 = 1000.0  # bag stamps start here (s)
KNOT_S, DURATION_S, RADIUS, SPEED, SLOPE = 0.3, 6.0, 3.0, 1.5, 0.2
CMD_T = 0.013 + 0.05 * np.arange(120)  # command stamps (s after T0), 20 Hz


def _noetic():
    store = get_typestore(Stores.ROS1_NOETIC)
    store.register(get_types_from_msg("float32 steering_angle\nfloat32 steering_angle_velocity\nfloat32 speed\n"
                                      "float32 acceleration\nfloat32 jerk\n", "ackermann_msgs/msg/AckermannDrive"))
    store.register(get_types_from_msg("Header header\nackermann_msgs/AckermannDrive drive\n",
                                      "ackermann_msgs/msg/AckermannDriveStamped"))
    store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms\n", "tf2_msgs/msg/TFMessage"))
    return store


STORES = {1: _noetic(), 2: typestore()}


def _build(store, name: str, values: dict):
    """A message of type ``name`` with ``values`` (nested dicts) and zeros / empty elsewhere."""
    kwargs = {}
    for field, (node, desc) in store.fielddefs[name][1]:
        if field in values and not isinstance(values[field], dict):
            kwargs[field] = values[field]
        elif node == 2:  # a nested message
            kwargs[field] = _build(store, desc, values.get(field, {}))
        elif node == 1:
            kwargs[field] = "" if desc[0] == "string" else 0.0 if desc[0].startswith("float") else 0
        elif node == 3:
            kwargs[field] = np.zeros(desc[1], np.float64)
        else:
            kwargs[field] = np.zeros(0, np.float32) if desc[0][0] == 1 and desc[0][1][0] == "float32" else []
    return store.types[name](**kwargs)


def _knots():
    """Knot times (K,) and knot poses (K, 6) with the yaw unwrapped, and knot speeds (K,)."""
    t = np.arange(0.0, DURATION_S + 1e-9, KNOT_S)
    theta = 1.2 + SPEED / RADIUS * t
    yaw = theta + np.pi / 2
    x, y = RADIUS * np.cos(theta), RADIUS * np.sin(theta)
    pitch, roll = -np.arctan(SLOPE * np.sin(yaw)), np.arctan(SLOPE * np.cos(yaw))
    return t, np.stack([x, y, SLOPE * y, roll, pitch, yaw], 1), SPEED + 0.1 * np.sin(np.arange(len(t)))


def truth_pose(t: np.ndarray) -> np.ndarray:
    """The piecewise-linear true pose (T, 6) at times ``t`` (s after T0)."""
    kt, kp, _ = _knots()
    pose = np.stack([np.interp(t, kt, kp[:, i]) for i in range(6)], 1)
    pose[:, 3:] = wrap_angle(pose[:, 3:])
    return pose


def truth_speed(t: np.ndarray) -> np.ndarray:
    kt, _, ks = _knots()
    return np.interp(t, kt, ks)


def raw_command(t: np.ndarray) -> np.ndarray:
    """(M, 2) raw [angular.z | steering_angle, linear.x | speed] of the commands stamped at ``t``."""
    return np.stack([0.8 * np.sin(1.3 * t), SPEED + 0.5 * np.cos(2 * t)], 1)


def _pose_times(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    jittered = np.arange(0.01, DURATION_S, 0.02) + rng.uniform(-0.004, 0.004, 300)
    return np.unique(np.round(np.r_[_knots()[0], jittered] * 1e9).astype(np.int64)) / 1e9


def _stamp(t_s: float) -> dict:
    ns = int(round((T0 + t_s) * 1e9))
    return {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": "odom"}


def pose_message(store, type_: str, t_s: float):
    p = truth_pose(np.array([t_s]))[0]
    q = euler_zyx_to_quat(p[3:])
    pose = {"position": {"x": p[0], "y": p[1], "z": p[2]},
            "orientation": {"x": q[1], "y": q[2], "z": q[3], "w": q[0]}}
    if type_ == "geometry_msgs/msg/PoseStamped":
        return _build(store, type_, {"header": _stamp(t_s), "pose": pose})
    twist = {"linear": {"x": float(truth_speed(np.array([t_s]))[0])}}
    return _build(store, type_, {"header": _stamp(t_s), "child_frame_id": "base_link", "pose": {"pose": pose},
                                 "twist": {"twist": twist}})


def command_message(store, type_: str, t_s: float):
    steer, speed = raw_command(np.array([t_s]))[0]
    twist = {"linear": {"x": float(speed)}, "angular": {"z": float(steer)}}
    if type_ == "geometry_msgs/msg/Twist":
        return _build(store, type_, twist)
    if type_ == "geometry_msgs/msg/TwistStamped":
        return _build(store, type_, {"header": _stamp(t_s), "twist": twist})
    return _build(store, type_, {"header": _stamp(t_s), "drive": {"steering_angle": float(steer),
                                                                   "speed": float(speed)}})


def write_bag(path: Path, ros: int, topics: dict[str, tuple[str, list[tuple[float, object]]]]) -> Path:
    """A bag of ``topics``: name -> (type, [(bag time s after T0, message)]); ROS 1 file or ROS 2 folder."""
    store = STORES[ros]
    serialize = store.serialize_ros1 if ros == 1 else store.serialize_cdr
    writer = Writer1(path) if ros == 1 else Writer2(path, version=8)
    with writer:
        for topic, (type_, messages) in topics.items():
            connection = writer.add_connection(topic, type_, typestore=store)
            for t_s, msg in messages:
                writer.write(connection, int(round((T0 + t_s) * 1e9)), serialize(msg, type_))
    return path


def drive_bag(path: Path, ros: int, pose_type: str = "nav_msgs/msg/Odometry",
              cmd_type: str = "geometry_msgs/msg/Twist", pose_t=None, cmd_t=None, extra: dict | None = None,
              swap: int | None = None) -> Path:
    """The drive as a bag; ``swap``: the header stamps of pose messages ``swap`` and ``swap + 1`` exchanged."""
    store = STORES[ros]
    pose_t = _pose_times(ros) if pose_t is None else pose_t
    header_t = pose_t.copy()
    if swap is not None:
        header_t[[swap, swap + 1]] = header_t[[swap + 1, swap]]
    cmd_t = CMD_T if cmd_t is None else cmd_t
    return write_bag(path, ros, {"/odom": (pose_type, [(t, pose_message(store, pose_type, h))
                                                       for t, h in zip(pose_t, header_t)]),
                                 "/cmd": (cmd_type, [(t, command_message(store, cmd_type, t)) for t in cmd_t]),
                                 **(extra or {})})


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """A flat 20 m world around the circle."""
    world = World(heights=np.zeros((41, 41), np.float32), patch_class=np.full((3, 3), 1, np.uint8),
                  patch_friction=np.full((3, 3), 0.85, np.float32), patch_hardness=np.full((3, 3), -1, np.int8),
                  level="low", seed=0, name="site", kind="rigid", cell_m=0.5)
    return world.save(tmp_path_factory.mktemp("site") / "site")


def run(argv: list[str], capsys) -> tuple[int, dict | str]:
    """Exit code and the JSON result (or the error line) of ``vertiadaptor dataset import-rosbag ARGV``."""
    code = cli.main(["dataset", "import-rosbag", *[str(a) for a in argv], "--json"])
    out = capsys.readouterr()
    if code:
        assert out.err.startswith("error:") and out.err.count("\n") == 1, out.err
        return code, out.err
    return code, json.loads(out.out.strip().splitlines()[-1])


def imported(bag: Path, site: Path, tmp_path: Path, capsys, *flags) -> DatasetStore:
    code, result = run([bag, "--out", tmp_path / "data.zarr", "--odom-topic", "/odom", "--cmd-topic", "/cmd",
                        "--world", site, *flags], capsys)
    assert code == 0, result
    return DatasetStore(tmp_path / "data.zarr")


def expected_controls(grid_s: np.ndarray, steer_scale: float = 1.0, speed_scale: float = 1.0) -> np.ndarray:
    """(T, 2) the commands held at the grid times (s after T0) by the definition of a zero-order hold."""
    out = []
    for t in grid_s:
        last = max(c for c in CMD_T if c <= t + 1e-12)
        steer, speed = raw_command(np.array([last]))[0]
        out.append([np.clip(steer_scale * steer, -1, 1), speed_scale * speed])
    return np.array(out)


def check_against_truth(store: DatasetStore, pose_type: str, **scales) -> None:
    (eid,) = store.episode_ids()
    ep = store.episode(eid)
    grid = CMD_T[0] + 0.1 * np.arange(ep.num_transitions + 1)  # the grid starts at the later first message
    assert ep.num_transitions == 59  # commands end at 5.963 s: floor((5.963 - 0.013) / 0.1)
    d = ep.pose - truth_pose(grid)
    d[:, 3:] = wrap_angle(d[:, 3:])
    assert np.abs(d).max() < 1e-6
    assert np.ptp(ep.pose[:, 3]) > 0.2 and np.ptp(ep.pose[:, 4]) > 0.2 and (np.abs(ep.pose[:, 5]) > 3.0).any()
    np.testing.assert_allclose(ep.control, expected_controls(grid[:-1], **scales), atol=1e-6, rtol=0)
    np.testing.assert_allclose(ep.speed_cmd_mps, ep.control[:, 1])
    np.testing.assert_allclose(ep.time_s, 0.1 * np.arange(ep.num_transitions + 1), atol=1e-12)
    if pose_type == "nav_msgs/msg/Odometry":
        np.testing.assert_allclose(ep.speed_mps, truth_speed(grid), atol=1e-6, rtol=0)
    else:  # finite differences of the resampled poses on the body x axis: the chord speed, near the true 1.5
        assert np.abs(ep.speed_mps - SPEED).max() < 0.05
    a = ep.attrs
    assert a["source"] == "rosbag" and a["outcome"] == "ok" and a["world_name"] == "site" and a["steps"] == 59
    assert a["pose_type"] == pose_type and a["import"]["odom_topic"] == "/odom" and "robot" not in a


@pytest.mark.parametrize("ros", [1, 2])
@pytest.mark.parametrize("pose_type", ["nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped"])
def test_poses_match_the_truth(ros, pose_type, site, tmp_path, capsys):
    bag = drive_bag(tmp_path / ("drive.bag" if ros == 1 else "drive"), ros, pose_type)
    check_against_truth(imported(bag, site, tmp_path, capsys), pose_type)


@pytest.mark.parametrize("ros", [1, 2])
@pytest.mark.parametrize("cmd_type", ["geometry_msgs/msg/TwistStamped", "ackermann_msgs/msg/AckermannDriveStamped"])
def test_commands_match_the_truth(ros, cmd_type, site, tmp_path, capsys):
    bag = drive_bag(tmp_path / ("drive.bag" if ros == 1 else "drive"), ros, cmd_type=cmd_type)
    store = imported(bag, site, tmp_path, capsys, "--steer-scale", "2", "--speed-scale", "0.5")
    check_against_truth(store, "nav_msgs/msg/Odometry", steer_scale=2.0, speed_scale=0.5)
    assert store.episode(store.episode_ids()[0]).attrs["command_type"] == cmd_type


@pytest.mark.parametrize("dropped", ["ackermann_msgs/%", "%"])
def test_types_the_bag_does_not_define_are_registered(dropped, site, tmp_path, capsys):
    """A ROS 2 bag that lost the stored definitions of its Ackermann commands, or of every type."""
    ack = "ackermann_msgs/msg/AckermannDriveStamped"
    bag = drive_bag(tmp_path / "nodef", 2, cmd_type=ack)
    (db,) = bag.glob("*.db3")
    with contextlib.closing(sqlite3.connect(db)) as con, con:
        con.execute("DELETE FROM message_definitions WHERE topic_type LIKE ?", (dropped,))
    check_against_truth(imported(bag, site, tmp_path, capsys), "nav_msgs/msg/Odometry")


def test_gaps_split_and_short_pieces_are_dropped(site, tmp_path, capsys):
    """Poses pause 1.0-1.7 s, commands 3.0-3.65 s and 5.2-5.9 s (over --gap-s 0.5 s): pieces 0.013-1.0,
    1.7-3.0, 3.65-5.2 s; the commands at 5.913 and 5.963 s make a zero-step piece that is dropped."""
    pose_t = _pose_times(3)
    pose_t = pose_t[(pose_t <= 1.0) | (pose_t >= 1.7)]
    cmd_t = CMD_T[(CMD_T < 3.0) | ((CMD_T > 3.65) & (CMD_T < 5.2)) | (CMD_T > 5.9)]
    bag = drive_bag(tmp_path / "gaps.bag", 1, pose_t=pose_t, cmd_t=cmd_t)
    code, result = run([bag, "--out", tmp_path / "d.zarr", "--odom-topic", "/odom", "--cmd-topic", "/cmd",
                        "--world", site], capsys)
    assert code == 0, result
    assert result["episodes"] == ["gaps-0000", "gaps-0001", "gaps-0002"]
    assert [d["piece"] for d in result["dropped"]] == [3] and result["dropped"][0]["steps"] == 0
    store = DatasetStore(tmp_path / "d.zarr")
    starts = [store.episode(e).attrs["piece_start_s"] for e in result["episodes"]]
    first = min(pose_t[0], cmd_t[0])
    np.testing.assert_allclose(starts, np.array([0.013, pose_t[pose_t >= 1.7][0], cmd_t[cmd_t > 3.65][0]]) - first,
                               atol=1e-9)
    steps = [store.episode(e).num_transitions for e in result["episodes"]]
    assert steps == [int(np.floor((e - s) / 0.1 + 1e-9)) for s, e in ((0.013, pose_t[pose_t <= 1.0][-1]),
                                                              (pose_t[pose_t >= 1.7][0], 2.963),
                                                              (cmd_t[cmd_t > 3.65][0], 5.163))]


def test_resume_adds_nothing_and_refuses_other_settings(site, tmp_path, capsys):
    bag = drive_bag(tmp_path / "drive.bag", 1)
    suffixless = str(site).removesuffix(".world.npz")  # a world path resolves without its suffix
    argv = [bag, "--out", tmp_path / "d.zarr", "--odom-topic", "/odom", "--cmd-topic", "/cmd", "--world", suffixless]
    assert run(argv, capsys)[1]["new_episodes"] == 1
    files = sorted(p for p in (tmp_path / "d.zarr").rglob("*") if p.is_file() and "writer.lock" not in p.name)
    again = run(argv, capsys)[1]
    assert again["new_episodes"] == 0 and again["skipped"] == ["drive-0000"]
    assert sorted(p for p in (tmp_path / "d.zarr").rglob("*")
                  if p.is_file() and "writer.lock" not in p.name) == files
    code, err = run([*argv, "--speed-scale", "2", "--steer-scale", "0.5"], capsys)
    assert code == 2 and "drive-0000" in err and "{" not in err, err
    assert "(import.speed_scale: 1.0 there, 2.0 here; import.steer_scale: 1.0 there, 0.5 here)" in err, err


def test_elevation_grid_map_becomes_the_world(tmp_path, capsys):
    """A GridMap (column-major, circular buffer started at (2, 1), centre (0.5, -0.3)) of the plane
    h = 0.1 x + 0.2 y + 1 in the bag's frame: the world's heights under every pose are the plane's."""
    store, res, rows, cols, centre = STORES[2], 0.25, 48, 40, (0.5, -0.3)
    r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")  # grid_map: rows along -x, cols along -y
    x, y = centre[0] + rows * res / 2 - (r + 0.5) * res, centre[1] + cols * res / 2 - (c + 0.5) * res
    m = np.roll(0.1 * x + 0.2 * y + 1.0, (2, 1), axis=(0, 1))
    m[5, 7] = np.nan  # an unknown cell
    layer = {"layout": {"dim": [_build(store, "std_msgs/msg/MultiArrayDimension",
                                       {"label": "column_index", "size": cols, "stride": rows * cols}),
                                _build(store, "std_msgs/msg/MultiArrayDimension",
                                       {"label": "row_index", "size": rows, "stride": rows})]},
             "data": m.T.ravel().astype(np.float32)}
    grid = _build(store, "grid_map_msgs/msg/GridMap", {
        "header": _stamp(0.0), "info": {"resolution": res, "length_x": rows * res, "length_y": cols * res,
                                        "pose": {"position": {"x": centre[0], "y": centre[1]},
                                                 "orientation": {"w": 1.0}}},
        "layers": ["elevation"], "basic_layers": ["elevation"],
        "data": [_build(store, "std_msgs/msg/Float32MultiArray", layer)],
        "outer_start_index": 2, "inner_start_index": 1})
    bag = drive_bag(tmp_path / "mapped", 2, extra={"/map": ("grid_map_msgs/msg/GridMap", [(0.0, grid)])})
    code, result = run([bag, "--out", tmp_path / "d.zarr", "--odom-topic", "/odom", "--cmd-topic", "/cmd",
                        "--elevation-topic", "/map"], capsys)
    assert code == 0, result
    ds = DatasetStore(tmp_path / "d.zarr")
    ep = ds.episode(ds.episode_ids()[0])
    world = ds.world(ep.world)
    origin = np.array(ep.attrs["origin_m"])
    bag_xy = ep.pose[:, :2] + origin
    np.testing.assert_allclose(world.height_at(ep.pose[:, :2]), 0.1 * bag_xy[:, 0] + 0.2 * bag_xy[:, 1] + 1.0,
                               atol=1e-5)
    assert world.level == "medium" and set(world.patch_class.ravel()) == {2}  # mean slope 12.6 deg, dirt
    np.testing.assert_allclose(world.patch_friction, 0.6)
    assert world.cell_m == res and world.n == rows and world.source == "rosbag"


ERRORS = {
    "missing topic": ({"cmd": "/cmd_vel"}, "no topic /cmd_vel (the bag's topics: /chatter (std_msgs/msg/String), "
                                           "/cmd (geometry_msgs/msg/Twist), /odom (nav_msgs/msg/Odometry))"),
    "unknown type": ({"cmd": "/chatter"}, "topic /chatter carries std_msgs/msg/String, not commands"),
    "a twist as poses": ({"odom": "/cmd", "cmd": "/chatter"}, "topic /cmd carries geometry_msgs/msg/Twist, not poses"),
    "stamps go back": ({"swap": 4}, "topic /odom: time stamps do not increase at message 5"),
    "no overlap": ({"cmd_t": 6.5 + 0.05 * np.arange(10)}, "never run at the same time"),
    "off the world": ({"world_m": 4.0}, "leaves the world small"),
}


@pytest.mark.parametrize("case", list(ERRORS))
def test_errors_name_the_bag_and_write_nothing(case, tmp_path, capsys):
    change, message = ERRORS[case]
    chatter = {"/chatter": ("std_msgs/msg/String", [(0.5, _build(STORES[1], "std_msgs/msg/String", {"data": "hi"}))])}
    bag = drive_bag(tmp_path / "bad.bag", 1, cmd_t=change.get("cmd_t"), extra=chatter, swap=change.get("swap"))
    n = int(change.get("world_m", 20.0) / 0.5) + 1
    world = World(heights=np.zeros((n, n), np.float32), patch_class=np.ones((1, 1), np.uint8),
                  patch_friction=np.ones((1, 1), np.float32), patch_hardness=-np.ones((1, 1), np.int8),
                  level="low", seed=0, name="small", kind="rigid", cell_m=0.5).save(tmp_path / "small")
    code, err = run([bag, "--out", tmp_path / "d.zarr", "--odom-topic", change.get("odom", "/odom"),
                     "--cmd-topic", change.get("cmd", "/cmd"), "--world", world], capsys)
    assert code == 2 and f"{bag}: " in err and message in err, err
    assert not (tmp_path / "d.zarr").exists()


def test_flags_are_checked(site, tmp_path, capsys):
    bag = drive_bag(tmp_path / "drive.bag", 1)
    base = [bag, "--out", tmp_path / "d.zarr", "--odom-topic", "/odom", "--cmd-topic", "/cmd"]
    assert "exactly one of --world and --elevation-topic" in run(base, capsys)[1]
    assert "--gap-s must be a positive number" in run([*base, "--world", site, "--gap-s", "0"], capsys)[1]
    assert "no such bag" in run([tmp_path / "none.bag", *base[1:], "--world", site], capsys)[1]


def test_robot_is_recorded_only_when_given(site, tmp_path, capsys):
    from vertiadaptor.sim.robots import named_robots, robot_record
    name = sorted(named_robots())[0]
    store = imported(drive_bag(tmp_path / "drive.bag", 1), site, tmp_path, capsys, "--robot", name)
    recorded = store.episode(store.episode_ids()[0]).attrs["robot"]
    assert json.dumps(recorded, sort_keys=True) == json.dumps(robot_record(named_robots()[name]), sort_keys=True)


def _twist_bag(path: Path, yaw_rate: np.ndarray, speed: np.ndarray) -> Path:
    """The drive's poses with Twist commands (yaw rate, speed) at :data:`CMD_T`."""
    store = STORES[1]
    twists = [(t, _build(store, "geometry_msgs/msg/Twist", {"linear": {"x": float(v)}, "angular": {"z": float(w)}}))
              for t, w, v in zip(CMD_T, yaw_rate, speed)]
    return write_bag(path, 1, {"/odom": ("nav_msgs/msg/Odometry", [(t, pose_message(store, "nav_msgs/msg/Odometry", t))
                                                                    for t in _pose_times(1)]),
                               "/cmd": ("geometry_msgs/msg/Twist", twists)})


def test_wheelbase_turns_yaw_rate_into_the_ackermann_steering_angle(site, tmp_path, capsys):
    """steer = atan(L omega / v) / max steer, per command (reversing included), held where |v| < 0.05 m/s (the
    first commands: 0), then held on the grid; oracle: the closed form command by command."""
    import math
    yaw_rate = 0.8 * np.sin(1.3 * CMD_T)
    speed = 1.2 + 0.5 * np.cos(2 * CMD_T)
    speed[:3] = 0.0
    speed[50:55] = 0.02
    speed[80:90] = -1.0
    wheelbase, limit = 0.32, math.radians(25.0)
    steer, last = [], 0.0
    for w, v in zip(yaw_rate, speed):
        last = math.atan(wheelbase * w / v) / limit if abs(v) >= 0.05 else last
        steer.append(last)
    bag = _twist_bag(tmp_path / "drive.bag", yaw_rate, speed)
    store = imported(bag, site, tmp_path, capsys, "--wheelbase-m", "0.32", "--max-steer-deg", "25")
    ep = store.episode(store.episode_ids()[0])
    grid = CMD_T[0] + 0.1 * np.arange(ep.num_transitions)
    held = np.array([steer[max(i for i, c in enumerate(CMD_T) if c <= t + 1e-12)] for t in grid])
    assert np.abs(held).max() < 1  # nothing clipped: the comparison is of the relation itself
    np.testing.assert_allclose(ep.control[:, 0], held, atol=1e-6, rtol=0)
    assert (ep.control[:2, 0] == 0).all() and (ep.control[:, 0] < 0).any()
    assert ep.attrs["import"]["wheelbase_m"] == 0.32 and ep.attrs["import"]["max_steer_deg"] == 25.0


def test_wheelbase_takes_the_robots_steering_limit(site, tmp_path, capsys):
    import math
    from vertiadaptor.sim.robots import named_robots
    bag = drive_bag(tmp_path / "drive.bag", 1)
    target = math.degrees(named_robots()["target"].max_steer_rad)
    by_robot = imported(bag, site, tmp_path / "a", capsys, "--wheelbase-m", "0.4", "--robot", "target")
    by_flag = imported(bag, site, tmp_path / "b", capsys, "--wheelbase-m", "0.4", "--max-steer-deg", str(target))
    (a,), (b,) = by_robot.episodes(), by_flag.episodes()
    np.testing.assert_array_equal(a.control, b.control)
    assert a.attrs["import"]["max_steer_deg"] == target
    base = [bag, "--out", tmp_path / "c.zarr", "--odom-topic", "/odom", "--cmd-topic", "/cmd", "--world", site]
    assert "give --max-steer-deg or --robot" in run([*base, "--wheelbase-m", "0.4"], capsys)[1]
    assert "give one of --wheelbase-m" in run([*base, "--wheelbase-m", "0.4", "--max-steer-deg", "30",
                                               "--steer-scale", "2"], capsys)[1]
    ackermann = drive_bag(tmp_path / "ack.bag", 1, cmd_type="ackermann_msgs/msg/AckermannDriveStamped")
    code, err = run([ackermann, *base[1:], "--wheelbase-m", "0.4", "--max-steer-deg", "30"], capsys)
    assert code == 2 and "carries the angle itself" in err and f"{ackermann}: " in err


@pytest.mark.parametrize("steer_scale", [1.0, 2.0])
def test_steering_at_the_limit_is_reported(steer_scale, site, tmp_path, capsys):
    """With --steer-scale 2 the commands 1.6 sin(1.3 t) sit at +-1 a good share of the time: the result gives
    that share (oracle: the held commands' definition), stderr one warning; at scale 1 (|0.8 sin| < 1) neither."""
    bag = drive_bag(tmp_path / "drive.bag", 1)
    code = cli.main(["dataset", "import-rosbag", str(bag), "--out", str(tmp_path / "d.zarr"), "--odom-topic", "/odom",
                     "--cmd-topic", "/cmd", "--world", str(site), "--steer-scale", str(steer_scale), "--json"])
    out = capsys.readouterr()
    assert code == 0, out.err
    result = json.loads(out.out.strip().splitlines()[-1])
    grid = CMD_T[0] + 0.1 * np.arange(59)
    share = float(np.mean(np.abs(expected_controls(grid, steer_scale=steer_scale)[:, 0]) >= 1))
    stored = DatasetStore(tmp_path / "d.zarr").episode("drive-0000").attrs["steer_clipped"]
    assert stored == pytest.approx(share, abs=1e-12)
    if steer_scale == 1.0:
        assert share == 0 and result["steer_clipped"] == {} and out.err == ""
    else:
        assert share > 0.2 and result["steer_clipped"] == {"drive-0000": pytest.approx(share, abs=1e-12)}
        assert out.err.startswith("warning: 1 episode(s)") and out.err.count("\n") == 1, out.err
        assert f"up to {share:.0%}, drive-0000" in out.err


@pytest.mark.parametrize("ros", [1, 2])
def test_odom_origin_moves_the_poses_into_the_worlds_frame(ros, site, tmp_path, capsys):
    """--odom-origin 2 -1.5 150: every pose is the truth rotated by 150 deg about z and shifted by (2, -1.5)
    (oracle: the rotation written out), yaw + 150 deg wrapped, roll, pitch, z and speed as logged."""
    import math
    bag = drive_bag(tmp_path / ("drive.bag" if ros == 1 else "drive"), ros)
    store = imported(bag, site, tmp_path, capsys, "--odom-origin", "2", "-1.5", "150")
    (ep,) = store.episodes()
    truth = truth_pose(CMD_T[0] + 0.1 * np.arange(ep.num_transitions + 1))
    a = math.radians(150.0)
    expected = truth.copy()
    expected[:, 0] = 2.0 + math.cos(a) * truth[:, 0] - math.sin(a) * truth[:, 1]
    expected[:, 1] = -1.5 + math.sin(a) * truth[:, 0] + math.cos(a) * truth[:, 1]
    expected[:, 5] = wrap_angle(truth[:, 5] + a)
    d = ep.pose - expected
    d[:, 3:] = wrap_angle(d[:, 3:])
    assert np.abs(d).max() < 1e-6
    np.testing.assert_allclose(ep.speed_mps, truth_speed(CMD_T[0] + 0.1 * np.arange(ep.num_transitions + 1)),
                               atol=1e-6, rtol=0)
    assert ep.attrs["import"]["odom_origin"] == [2.0, -1.5, 150.0]
    assert ep.attrs["start"] == pytest.approx([expected[0, 0], expected[0, 1], expected[0, 5]], abs=1e-6)


def test_odom_origin_is_checked_and_a_drive_it_moves_off_the_world_is_refused(site, tmp_path, capsys):
    """The arc (x -3 .. 1.09 m) shifted 9.5 m east leaves the 20 m site; --odom-origin 0 0 0 is the default (not recorded)."""
    bag = drive_bag(tmp_path / "drive.bag", 1)
    base = [bag, "--out", tmp_path / "d.zarr", "--odom-topic", "/odom", "--cmd-topic", "/cmd", "--world", site]
    code, err = run([*base, "--odom-origin", "9.5", "0", "0"], capsys)
    assert code == 2 and "leaves the world site" in err and "--odom-origin" in err, err
    for bad in (["0", "0", "200"], ["nan", "0", "0"], ["1e5", "0", "0"]):
        code, err = run([*base, "--odom-origin", *bad], capsys)
        assert code == 2 and "--odom-origin takes x and y within 10000 m and a yaw within 180 deg" in err, err
    store = imported(bag, site, tmp_path, capsys, "--odom-origin", "0", "0", "0")
    assert "odom_origin" not in store.episodes()[0].attrs["import"]
