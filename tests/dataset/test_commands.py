"""`dataset info --episodes` and `dataset show` on a store written by hand: two 129 m worlds, three episodes."""

from __future__ import annotations

import json

import matplotlib
import numpy as np
import pytest

from vertiadaptor import cli
from vertiadaptor.dataset.commands import ShowCommand, run_show
from vertiadaptor.dataset.patches import PatchConfig, VIEW_MARGIN, episode_figure
from vertiadaptor.dataset.store import DatasetStore, Episode
from vertiadaptor.worlds.world import World

matplotlib.use("Agg")
SIZE_M = 129.0


def _world(name: str, seed: int) -> World:
    n, p = 259, 17  # 0.5 m cells, 8 m patches
    rng = np.random.default_rng(seed)
    return World(heights=rng.normal(0, 0.05, (n, n)).astype(np.float32), patch_class=np.full((p, p), 2, np.uint8),
                 patch_friction=np.full((p, p), 0.6, np.float32), patch_hardness=np.full((p, p), -1, np.int8),
                 level="low", seed=seed, name=name, kind="rigid", cell_m=0.5)


def _episode(eid: str, world: World, centre: tuple[float, float], steps: int, source: str | None) -> Episode:
    """An arc of radius 6 m around ``centre`` at 1.5 m/s, rolling and pitching, steering sinusoidally."""
    t = 0.1 * np.arange(steps + 1)
    theta = 0.25 * t
    pose = np.zeros((steps + 1, 6))
    pose[:, 0], pose[:, 1] = centre[0] + 6 * np.cos(theta), centre[1] + 6 * np.sin(theta)
    pose[:, 3], pose[:, 4], pose[:, 5] = 0.1 * np.sin(t), 0.05 * np.cos(t), theta + np.pi / 2
    control = np.stack([0.5 * np.sin(t[:-1]), np.full(steps, 1.5)], 1).astype(np.float32)
    attrs = {"world_name": world.name, "level": world.level, "kind": world.kind, "outcome": "ok", "detail": "",
             "seed": 0, "start": [float(pose[0, 0]), float(pose[0, 1]), float(pose[0, 5])], "steps": steps,
             **({} if source is None else {"source": source})}
    return Episode(id=eid, world=world.content_hash(), time_s=t, pose=pose, control=control,
                   speed_cmd_mps=control[:, 1].copy(), speed_mps=np.full(steps + 1, 1.4, np.float32), attrs=attrs)


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> DatasetStore:
    ds = DatasetStore(tmp_path_factory.mktemp("store") / "data.zarr", create=True)
    a, b = _world("alpha", 0), _world("beta", 1)
    episodes = [_episode("alpha-0", a, (20.0, -10.0), 120, None), _episode("alpha-1", a, (-30.0, 5.0), 60, None),
                _episode("site-0000", b, (0.0, 40.0), 80, "rosbag")]
    for world, episode in zip((a, a, b), episodes):
        ds.add_world(world)
        ds.write_episode(episode)
    return ds


def _json(argv: list[str], capsys) -> dict:
    assert cli.main([*argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_info_lists_every_episode_with_its_world_steps_and_source(store, capsys):
    listed = _json(["dataset", "info", str(store.path), "--episodes"], capsys)["episode_list"]
    assert [e["id"] for e in listed] == store.episode_ids()
    attrs = store.episode_attrs()
    for e in listed:
        episode = store.episode(e["id"])
        assert e["world"] == store.world_meta(episode.world)["name"] == attrs[e["id"]]["world_name"]
        assert e["steps"] == episode.num_transitions and e["outcome"] == "ok"
    assert {e["id"]: e["source"] for e in listed} == {"alpha-0": "collect", "alpha-1": "collect",
                                                     "site-0000": "rosbag"}
    assert {e["policy"] for e in listed} == {"none"}  # none of these drives records an exploration policy
    assert "episode_list" not in _json(["dataset", "info", str(store.path)], capsys)


@pytest.mark.parametrize("eid", ["alpha-0", "site-0000"])
def test_show_zooms_the_map_to_the_path_and_draws_the_time_series(eid, store):
    episode = store.episode(eid)
    world = store.world(episode.world)
    config = PatchConfig(size=32)
    fig = episode_figure(world, episode, config, num_show=2)
    # the map and its colour bar, three time series, per patch: elevation, its colour bar and RGB
    assert len(fig.axes) == 2 + 3 + 3 * 2
    ax = fig.axes[0]
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    xy = episode.pose[:, :2]
    assert x0 < xy[:, 0].min() and xy[:, 0].max() < x1 and y0 < xy[:, 1].min() and xy[:, 1].max() < y1
    margin = VIEW_MARGIN * config.extent_m
    span = np.ptp(xy, axis=0).max()
    assert x1 - x0 == pytest.approx(span + 2 * margin) == pytest.approx(y1 - y0)
    assert x1 - x0 < SIZE_M / 2
    series = fig.axes[2:5]
    assert [a.get_ylabel() for a in series] == ["steer (-1 .. 1)", "speed (m/s)", "angle (deg)"]
    steer_line, = series[0].get_lines()
    np.testing.assert_allclose(steer_line.get_ydata()[:-1], episode.control[:, 0], rtol=1e-6)
    roll, pitch = series[2].get_lines()
    np.testing.assert_allclose(roll.get_ydata(), np.degrees(episode.pose[:, 3]))
    np.testing.assert_allclose(pitch.get_ydata(), np.degrees(episode.pose[:, 4]))
    assert series[2].get_xlim()[1] >= episode.time_s[-1]


def test_show_writes_the_figure_of_the_episode(store, tmp_path):
    result = run_show(ShowCommand(dataset=store.path, out=tmp_path / "ep.png", episode="alpha-1", patches=1))
    assert result["episode"] == "alpha-1" and result["steps"] == 60 and result["world"] == "alpha"
    assert (tmp_path / "ep.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_path_near_the_edge_is_shown_on_the_world():
    """The view is shifted onto the map, never past its edge, and at most the world."""
    from vertiadaptor.dataset.patches import path_view
    world = _world("edge", 2)
    poses = np.zeros((3, 6))
    poses[:, 0], poses[:, 1] = [60.0, 62.0, 63.0], [-63.0, -62.0, -60.0]
    x0, x1, y0, y1 = path_view(world, poses, 5.0)
    assert (x0, x1, y0, y1) == pytest.approx((64.5 - 13.0, 64.5, -64.5, -64.5 + 13.0))
    assert path_view(world, np.array([[-60.0, 0, 0, 0, 0, 0], [60.0, 0, 0, 0, 0, 0]]), 20.0) == \
        pytest.approx((-64.5, 64.5, -64.5, 64.5))
