"""The start rule of collect's plan, checked independently: footprint slope from the whole map's
``World.slope_deg``, distance to the out-of-bounds line, heading against the direction to the centre."""

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from vertiadaptor.cli import main
from vertiadaptor.collect.collector import START_FOOTPRINT_M, START_RULE, CollectConfig, plan_episodes
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.errors import ConfigError
from vertiadaptor.sim import SimConfig
from vertiadaptor.worlds import World, generate_world
from vertiadaptor.worlds.verti_bench import PACKAGED, import_world

CFG = CollectConfig(episodes_per_world=12, seconds=1.0, seed=5, start_margin_m=2.0)


def _ramp(name: str, grad) -> World:
    """A 30 m world whose height rises along x with slope ``grad(x)`` (an antiderivative by cumulative sum)."""
    base = generate_world("low", "rigid", 0, size_m=30.0)
    x = np.arange(base.n) * base.cell_m - base.half_m
    h = np.concatenate([[0.0], np.cumsum(grad((x[1:] + x[:-1]) / 2)) * base.cell_m])
    return dataclasses.replace(base, heights=np.tile(h, (base.n, 1)), name=name)


FLAT_BELOW_X = -5.0
STEEP = _ramp("steep", lambda x: np.where(x < FLAT_BELOW_X, 0.0, math.tan(math.radians(35))))
"""35 deg everywhere but a flat strip x < -5 m"""
ALL_STEEP = _ramp("all-steep", lambda x: 1.0 + 0.04 * x)
"""no flat ground: 27 deg at x = -12 m rising to 56 deg at x = 12 m"""


@pytest.fixture(scope="module")
def worlds() -> list[tuple[Path, World]]:
    return [(Path(f"{w.name}.world.npz"), w) for w in (
        import_world(PACKAGED, 92), generate_world("high", "mixed", 3, size_m=30.0), STEEP)]


def _footprint_slope(world: World, slope: np.ndarray, x: float, y: float) -> float:
    c = np.arange(world.n) * world.cell_m - world.half_m
    return float(slope[np.hypot(c[None, :] - x, c[:, None] - y) <= START_FOOTPRINT_M].max())


def _off_centre_deg(x: float, y: float, yaw: float) -> float:
    return abs(math.degrees(math.remainder(yaw - math.atan2(-y, -x), 2 * math.pi)))


@pytest.mark.parametrize("cfg", [CFG, dataclasses.replace(CFG, max_start_slope_deg=15.0, start_heading_cone_deg=30.0)])
def test_every_start_is_flat_inside_the_margin_and_heads_inward(worlds, cfg):
    plan = plan_episodes(worlds, cfg)
    assert len(plan) == 3 * cfg.episodes_per_world
    for path, world in worlds:
        slope = world.slope_deg()
        inner = world.half_m - SimConfig().edge_margin_m
        for t in (t for t in plan if t.world_path == str(path)):
            x, y, yaw = t.start
            assert _footprint_slope(world, slope, x, y) < cfg.max_start_slope_deg
            assert inner - max(abs(x), abs(y)) >= cfg.start_margin_m - 1e-9
            assert _off_centre_deg(x, y, yaw) <= cfg.start_heading_cone_deg + 1e-9
            assert -math.pi < yaw <= math.pi
            if world is STEEP:
                assert x < FLAT_BELOW_X - START_FOOTPRINT_M + world.cell_m
    assert plan == plan_episodes(worlds, cfg)


def test_starts_spread_over_the_allowed_cone(worlds):
    plan = plan_episodes(worlds, dataclasses.replace(CFG, episodes_per_world=40))
    offsets = [_off_centre_deg(*t.start) for t in plan]
    assert max(offsets) > 75 and min(offsets) < 15
    toward = plan_episodes(worlds, dataclasses.replace(CFG, start_heading_cone_deg=0.0))
    assert max(_off_centre_deg(*t.start) for t in toward) < 1e-9


def test_without_flat_ground_the_flattest_draw_is_taken_deterministically():
    worlds = [(Path("all-steep.world.npz"), ALL_STEEP)]
    plan = plan_episodes(worlds, CFG)
    slope = ALL_STEEP.slope_deg()
    assert all(_footprint_slope(ALL_STEEP, slope, *t.start[:2]) >= CFG.max_start_slope_deg for t in plan)
    assert all(t.start[0] < -8.0 for t in plan)  # the flattest of the draws lies on the gentle side
    assert plan == plan_episodes(worlds, CFG)


def test_small_worlds_cap_the_margin():
    world = generate_world("low", "rigid", 1, size_m=6.0)
    for t in plan_episodes([(Path("small.world.npz"), world)], CollectConfig(episodes_per_world=8)):
        assert max(abs(t.start[0]), abs(t.start[1])) <= 0.6 * (world.half_m - SimConfig().edge_margin_m) + 1e-9


@pytest.mark.parametrize("field, value, match", [("max_start_slope_deg", 0.0, "^max_start_slope_deg must"),
                                                 ("max_start_slope_deg", math.nan, "^max_start_slope_deg must"),
                                                 ("start_heading_cone_deg", 181.0, "^start_heading_cone_deg must")])
def test_bad_start_rule_settings(field, value, match):
    with pytest.raises(ConfigError, match=match):
        CollectConfig(**{field: value})


def test_a_store_of_the_old_start_rule_is_refused_on_resume(tmp_path, capsys):
    worlds = tmp_path / "worlds"
    generate_world("low", "rigid", 1, size_m=20.0).save(worlds / "low")
    out = tmp_path / "data.zarr"
    args = ["collect", "--worlds", str(worlds), "--out", str(out), "--episodes-per-world", "1", "--seconds", "1",
            "--start-margin-m", "2", "--no-progress", "--json"]
    assert main(args) == 0
    recorded = DatasetStore(out).attrs["collect"]
    assert recorded["start_rule"] == START_RULE and recorded["max_start_slope_deg"] == 20.0
    assert main(args + ["--max-start-slope-deg", "15"]) == 2
    assert "max_start_slope_deg: 20.0 there, 15.0 here" in capsys.readouterr().err
    DatasetStore(out).update_attrs(collect={"seconds": 1.0, "seed": 0, "start_margin_m": 2.0})  # as rule 1 wrote it
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"start rule 1, and this version plans starts by rule {START_RULE}" in err[0]
    assert "--no-resume" in err[0]
    assert main(args + ["--no-resume"]) == 0
    assert DatasetStore(out).attrs["collect"]["start_rule"] == START_RULE
    assert main(args) == 0
