"""`dataset import-rosbag --odom-origin-from-tf`: the odometry placed in the world frame by the bag's transforms.

The drive of ``test_rosbag`` (poses in ``odom``) with its pose messages every 0.05 s from the first command on, so
that every 0.1 s grid time is a pose message and the imported pose there is that message moved by the transform
(no interpolation between moved poses). Oracle: the transform built, composed, inverted and interpolated with
``scipy.spatial.transform`` (``Rotation``, ``Slerp``), applied to the true poses; the transform messages carry
scipy's quaternions. Every tree also holds a dynamic ``odom -> base_link`` on ``/tf`` that no chain needs.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from test_rosbag import CMD_T, STORES, _build, drive_bag, imported, run, site, truth_pose, truth_speed  # noqa: F401
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.frames import wrap_angle

POSE_T = CMD_T[0] + 0.05 * np.arange(2 * len(CMD_T) - 1)  # 0.013 .. 5.963 s: every grid time is a pose message
TF_MSG = "tf2_msgs/msg/TFMessage"


def rotation(roll_deg: float, pitch_deg: float, yaw_deg: float) -> Rotation:
    """ZYX: yaw about z, then pitch about the new y, then roll about the new x (intrinsic)."""
    return Rotation.from_euler("ZYX", [yaw_deg, pitch_deg, roll_deg], degrees=True)


def transform(ros: int, parent: str, child: str, t_s: float, xyz, rot: Rotation):
    """A geometry_msgs/TransformStamped of ``child``'s pose ``(xyz, rot)`` in ``parent`` stamped ``t_s``."""
    ns = int(round((1000.0 + t_s) * 1e9))
    x, y, z, w = rot.as_quat()
    return _build(STORES[ros], "geometry_msgs/msg/TransformStamped", {
        "header": {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": parent},
        "child_frame_id": child, "transform": {"translation": {"x": xyz[0], "y": xyz[1], "z": xyz[2]},
                                               "rotation": {"x": x, "y": y, "z": z, "w": w}}})


def tf_topics(ros: int, static: list, dynamic: list[tuple[float, list]] = ()) -> dict:
    """``/tf_static`` with the transforms ``static`` (one message) and ``/tf`` with a message at each ``(t_s,
    transforms)`` of ``dynamic`` plus, in messages of their own at 50 Hz, the unrelated ``odom -> base_link``."""
    base = [(t, [transform(ros, "odom", "base_link", t, [0.1 * t, 0.0, 0.0], rotation(0, 0, 10 * t))])
            for t in np.arange(0.0, 6.0, 0.02)]
    messages = sorted([*dynamic, *base], key=lambda m: m[0])
    build = STORES[ros].types[TF_MSG]
    return {"/tf_static": (TF_MSG, [(0.0, build(transforms=static))]),
            "/tf": (TF_MSG, [(t, build(transforms=list(tfs))) for t, tfs in messages])}


def moved(translation: np.ndarray, rot: Rotation, t_s: np.ndarray) -> np.ndarray:
    """(T, 6) the true poses at ``t_s`` (T,) in the world frame whose odometry frame's pose is ``translation``
    (T | 1, 3), ``rot`` (T | 1): position rot p + translation, orientation rot * R(pose), as ZYX angles."""
    truth = truth_pose(t_s)
    body = Rotation.from_euler("ZYX", truth[:, [5, 4, 3]])
    yaw_pitch_roll = (rot * body).as_euler("ZYX")
    return np.concatenate([rot.apply(truth[:, :3]) + translation, yaw_pitch_roll[:, ::-1]], 1)


def check_poses(store: DatasetStore, expected_at) -> np.ndarray:
    """Assert the one episode's poses equal ``expected_at(grid times)`` (to 1e-6) and its speeds the logged
    body-frame ones; returns the grid times."""
    (ep,) = store.episodes()
    grid = CMD_T[0] + 0.1 * np.arange(ep.num_transitions + 1)
    assert ep.num_transitions == 59
    d = ep.pose - expected_at(grid)
    d[:, 3:] = wrap_angle(d[:, 3:])
    assert np.abs(d).max() < 1e-6, np.abs(d).max(0)
    np.testing.assert_allclose(ep.speed_mps, truth_speed(grid), atol=1e-6, rtol=0)
    return grid


def import_tf(bag, site, tmp_path, capsys, frame: str = "map") -> tuple[DatasetStore, dict]:
    code, result = run([bag, "--out", tmp_path / "d.zarr", "--odom-topic", "/odom", "--cmd-topic", "/cmd",
                        "--world", site, "--odom-origin-from-tf", frame], capsys)
    assert code == 0, result
    return DatasetStore(tmp_path / "d.zarr"), result


@pytest.mark.parametrize("ros", [1, 2])
def test_a_static_map_to_odom_moves_the_poses_in_3d(ros, site, tmp_path, capsys):
    """map -> odom: (1.5, -2, 0.3) m, yaw 40 deg, pitch -3 deg, roll 5 deg; the ROS 1 bag names its frames
    ``/map``, ``/odom`` (ROS 1's leading slash), the odometry ``odom``."""
    slash = "/" if ros == 1 else ""
    xyz, rot = np.array([1.5, -2.0, 0.3]), rotation(5, -3, 40)
    tfs = tf_topics(ros, [transform(ros, f"{slash}map", f"{slash}odom", 0.0, xyz, rot)])
    bag = drive_bag(tmp_path / ("tf.bag" if ros == 1 else "tf"), ros, pose_t=POSE_T, extra=tfs)
    store, result = import_tf(bag, site, tmp_path, capsys)
    check_poses(store, lambda t: moved(xyz, rot, t))
    (record,) = result["odom_transforms"]
    assert record == {"bag": str(bag), "world_frame": "map", "odom_frame": "odom", "chain": ["map", "odom"],
                      "kind": "static", "translation_m": pytest.approx(xyz.tolist(), abs=1e-12),
                      "roll_deg": pytest.approx(5.0, abs=1e-9), "pitch_deg": pytest.approx(-3.0, abs=1e-9),
                      "yaw_deg": pytest.approx(40.0, abs=1e-9)}
    attrs = store.episodes()[0].attrs
    assert attrs["import"]["odom_origin_from_tf"] == "map" and "odom_origin" not in attrs["import"]
    assert attrs["odom_transform"] == {k: v for k, v in record.items() if k != "bag"}


def test_a_yaw_and_translation_equals_odom_origin(site, tmp_path, capsys):
    """map -> odom (2, -1.5, 0) m, yaw 150 deg: the same poses as --odom-origin 2 -1.5 150 (to rounding)."""
    tfs = tf_topics(2, [transform(2, "map", "odom", 0.0, [2.0, -1.5, 0.0], rotation(0, 0, 150))])
    bag = drive_bag(tmp_path / "tf", 2, pose_t=POSE_T, extra=tfs)
    from_tf, _ = import_tf(bag, site, tmp_path / "a", capsys)
    by_hand = imported(bag, site, tmp_path / "b", capsys, "--odom-origin", "2", "-1.5", "150")
    (a,), (b,) = from_tf.episodes(), by_hand.episodes()
    d = a.pose - b.pose
    d[:, 3:] = wrap_angle(d[:, 3:])
    assert np.abs(d).max() < 1e-9
    yaw_offset = wrap_angle(a.pose[:, 5] - truth_pose(CMD_T[0] + 0.1 * np.arange(len(a.pose)))[:, 5])
    np.testing.assert_allclose(yaw_offset, np.radians(150.0), atol=1e-6)  # moved, not both left in odom
    np.testing.assert_array_equal(a.control, b.control)


CHAIN_A, CHAIN_B = (np.array([3.0, 1.0, 0.5]), rotation(2, 1, -70)), (np.array([-1.0, 2.0, -0.2]), rotation(-4, 3, 25))
TREES = {  # edges (parent, child, which transform), the chain recorded, the oracle's map -> odom
    "map -> site -> odom": ([("map", "site", CHAIN_A), ("site", "odom", CHAIN_B)], ["map", "site", "odom"],
                            (CHAIN_A[0] + CHAIN_A[1].apply(CHAIN_B[0]), CHAIN_A[1] * CHAIN_B[1])),
    "earth -> map, earth -> odom": ([("earth", "map", CHAIN_A), ("earth", "odom", CHAIN_B)],
                                    ["map", "earth", "odom"],
                                    (CHAIN_A[1].inv().apply(CHAIN_B[0] - CHAIN_A[0]), CHAIN_A[1].inv() * CHAIN_B[1])),
}


@pytest.mark.parametrize("tree", list(TREES))
def test_a_chain_of_transforms_is_composed(tree, site, tmp_path, capsys):
    """The map -> odom transform through an intermediate frame, or up from map to a common parent and down to
    odom (an edge walked against its direction: its inverse)."""
    edges, chain, (xyz, rot) = TREES[tree]
    tfs = tf_topics(2, [transform(2, parent, child, 0.0, *t) for parent, child, t in edges])
    bag = drive_bag(tmp_path / "tf", 2, pose_t=POSE_T, extra=tfs)
    store, result = import_tf(bag, site, tmp_path, capsys)
    check_poses(store, lambda t: moved(xyz, rot, t))
    record = result["odom_transforms"][0]
    assert record["chain"] == chain and record["kind"] == "static"
    np.testing.assert_allclose(record["translation_m"], xyz, atol=1e-9)
    yaw, pitch, roll = rot.as_euler("ZYX", degrees=True)
    assert [record["roll_deg"], record["pitch_deg"], record["yaw_deg"]] == pytest.approx([roll, pitch, yaw], abs=1e-9)


def test_a_dynamic_map_to_odom_is_interpolated_at_each_pose(site, tmp_path, capsys):
    """A localisation's map -> odom on /tf at 2 Hz from 0.5 to 4.5 s (drifting 0.2 m/s, yaw 20 -> 60 deg, roll 3
    deg, in the messages that also carry odom -> base_link), under a static world -> map: each pose is moved by
    the transform interpolated at its stamp (oracle: linear translation, scipy's Slerp), the poses before
    0.5 s and after 4.5 s by the first / last one (counted as held)."""
    stamps = 0.5 + 0.5 * np.arange(9)
    xyz = np.stack([1.0 + 0.2 * stamps, -0.5 + 0.1 * np.sin(stamps), 0.05 * stamps], 1)
    rots = Rotation.from_euler("ZYX", np.stack([20 + 5 * (stamps - 0.5) + 3 * np.sin(3 * stamps),
                                                np.zeros(9), np.full(9, 3.0)], 1), degrees=True)
    world_map = (np.array([-0.5, 0.3, 0.0]), rotation(0, 0, -15))
    dynamic = [(t, [transform(2, "map", "odom", t, p, rots[i]),
                    transform(2, "odom", "base_link", t, [0.0, 0.0, 0.0], rotation(0, 0, 0))])
               for i, (t, p) in enumerate(zip(stamps, xyz))]
    bag = drive_bag(tmp_path / "tf", 2, pose_t=POSE_T,
                    extra=tf_topics(2, [transform(2, "world", "map", 0.0, *world_map)], dynamic))
    store, result = import_tf(bag, site, tmp_path, capsys, "world")

    def world_odom(t):  # the oracle's world -> odom at stamps t (T,), each held in the span of the messages
        held = np.clip(t, stamps[0], stamps[-1])
        map_odom = np.stack([np.interp(held, stamps, xyz[:, i]) for i in range(3)], 1), Slerp(stamps, rots)(held)
        return world_map[0] + world_map[1].apply(map_odom[0]), world_map[1] * map_odom[1]

    check_poses(store, lambda t: moved(*world_odom(t), t))
    record = result["odom_transforms"][0]
    assert record["chain"] == ["world", "map", "odom"] and record["kind"] == "dynamic"
    assert record["tf_messages"] == 9
    assert record["held_poses"] == int(((POSE_T < 0.5 - 1e-9) | (POSE_T > 4.5 + 1e-9)).sum()) > 0
    for values, t in ((record, POSE_T[0]), (record["last"], POSE_T[-1])):
        translation, rot = world_odom(np.array([t]))
        np.testing.assert_allclose(values["translation_m"], translation[0], atol=1e-9)
        yaw, pitch, roll = rot.as_euler("ZYX", degrees=True)[0]
        assert [values["roll_deg"], values["pitch_deg"], values["yaw_deg"]] == pytest.approx([roll, pitch, yaw],
                                                                                            abs=1e-9)


def test_missing_frames_and_both_flags_are_one_line_errors(site, tmp_path, capsys):
    static = [transform(2, "map", "site", 0.0, [1.0, 0.0, 0.0], rotation(0, 0, 10))]
    bag = drive_bag(tmp_path / "tf", 2, pose_t=POSE_T, extra=tf_topics(2, static))
    base = [bag, "--out", tmp_path / "d.zarr", "--odom-topic", "/odom", "--cmd-topic", "/cmd", "--world", site]
    code, err = run([*base, "--odom-origin-from-tf", "world"], capsys)
    assert code == 2 and err == (f"error: {bag}: --odom-origin-from-tf: no frame world in the bag's /tf_static and "
                                 "/tf (frames: base_link, map, odom, site)\n"), err
    code, err = run([*base, "--odom-origin-from-tf", "map"], capsys)
    assert code == 2 and err == (f"error: {bag}: --odom-origin-from-tf: no chain of transforms joins map and the "
                                 "poses' frame odom in the bag's /tf_static and /tf (frames: base_link, map, odom, "
                                 "site)\n"), err
    bare = drive_bag(tmp_path / "bare", 2, pose_t=POSE_T)
    code, err = run([bare, *base[1:], "--odom-origin-from-tf", "map"], capsys)
    assert code == 2 and err == (f"error: {bare}: --odom-origin-from-tf: no frame map in the bag's /tf_static and "
                                 "/tf (frames: none)\n"), err
    code, err = run([*base, "--odom-origin-from-tf", "map", "--odom-origin", "1", "0", "0"], capsys)
    assert code == 2 and "give one of --odom-origin (the transform by hand) and --odom-origin-from-tf" in err, err
    assert not (tmp_path / "d.zarr").exists()
