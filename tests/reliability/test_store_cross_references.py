"""What a store's parts name: an episode's world, an embedding's episode. ``dataset verify`` reports every
broken reference (exit 2), ``--repair`` drops what holds one, and afterwards ``verify`` and ``dataset info``
agree: both read the store, and ``collect`` writes the dropped parts again."""

from __future__ import annotations

import json
import shutil

import numpy as np

from vertiadaptor.cli import main
from vertiadaptor.collect.collector import collect
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.parallel import LocalExecutor

MISSING_WORLD = "0" * 16


def _run(capsys, argv: list[str]) -> tuple[int, dict | None, list[str]]:
    """Exit code, the last stdout line as JSON (None if there is none) and the stderr lines of one CLI run."""
    capsys.readouterr()
    code = main(argv)
    captured = capsys.readouterr()
    out = captured.out.strip().splitlines()
    return code, json.loads(out[-1]) if out else None, captured.err.strip().splitlines()


def _verify(capsys, path, *flags: str) -> tuple[int, dict, list[str]]:
    return _run(capsys, ["dataset", "verify", str(path), "--json", *flags])


def _set_world(path, episode_id: str, world: str) -> None:
    """Make episode ``episode_id`` name ``world`` (its metadata edited in place)."""
    meta_file = path / "episodes" / episode_id / "zarr.json"
    meta = json.loads(meta_file.read_text())
    meta["attributes"]["world"] = world
    meta_file.write_text(json.dumps(meta))


def test_verify_exits_2_with_one_error_line_after_its_report_and_0_when_sound(recorded_dataset, capsys):
    path = recorded_dataset.path
    code, report, err = _verify(capsys, path)
    assert (code, report["ok"], err) == (0, True, [])
    episode_id = recorded_dataset.episode_ids()[0]
    shutil.rmtree(path / "episodes" / episode_id / "pose" / "c")
    code, report, err = _verify(capsys, path)
    assert code == 2 and not report["ok"] and list(report["damaged_episodes"]) == [episode_id]
    assert err == [f"error: {path}: damaged: 1 episode; `vertiadaptor dataset verify --repair` drops them"]
    code, report, err = _verify(capsys, path, "--repair")
    assert code == 2 and report["repaired"] and len(err) == 1 and "--repair dropped them" in err[0]
    assert _verify(capsys, path)[:2] == (0, {**report, "ok": True, "damaged": 0, "repaired": False,
                                             "damaged_episodes": {}})


def test_an_episode_of_a_world_not_in_the_store_is_damaged_and_repair_drops_it(recorded_dataset, recorded_worlds,
                                                                                recorded_config, store_files,
                                                                                capsys):
    path = recorded_dataset.path
    reference = store_files(path, "episodes", "worlds")
    ids = recorded_dataset.episode_ids()
    orphan = ids[2]
    _set_world(path, orphan, MISSING_WORLD)
    code, _, err = _run(capsys, ["dataset", "info", str(path), "--json"])
    problem = f"episode {orphan}: its world {MISSING_WORLD} is not in the store"
    assert code == 2 and problem in err[0]
    code, report, _ = _verify(capsys, path)
    assert code == 2 and report["damaged"] == 1
    assert report["damaged_episodes"] == {orphan: problem + " (run `vertiadaptor dataset verify --repair`)"}
    assert _verify(capsys, path, "--repair")[0] == 2
    assert _verify(capsys, path)[:2] == (0, {**report, "ok": True, "damaged": 0, "damaged_episodes": {}})
    code, info, _ = _run(capsys, ["dataset", "info", str(path), "--json"])
    assert code == 0 and info["episodes"] == len(ids) - 1
    list(collect(DatasetStore(path), recorded_worlds, recorded_config, LocalExecutor(1)))
    assert store_files(path, "episodes", "worlds") == reference


def test_repair_of_a_damaged_world_drops_its_episodes_so_verify_and_info_agree(recorded_dataset, recorded_worlds,
                                                                               recorded_config, store_files, capsys):
    path = recorded_dataset.path
    reference = store_files(path, "episodes", "worlds")
    episodes = recorded_dataset.episode_ids()
    world = recorded_dataset.world_hashes()[1]
    of_world = sorted(e for e, a in recorded_dataset.episode_attrs().items() if a["world"] == world)
    next(p for p in (path / "worlds" / world / "patch_class" / "c").rglob("*") if p.is_file()).unlink()
    code, report, _ = _verify(capsys, path)
    assert code == 2 and list(report["damaged_worlds"]) == [world] and len(of_world) == 2
    assert report["damaged_episodes"] == {e: f"its world {world} is damaged" for e in of_world}
    assert _verify(capsys, path, "--repair")[0] == 2
    assert _verify(capsys, path)[1]["ok"]
    code, info, err = _run(capsys, ["dataset", "info", str(path), "--json"])
    assert (code, err) == (0, [])
    assert info["worlds"] == len(recorded_worlds) - 1 and info["episodes"] == len(episodes) - len(of_world)
    list(collect(DatasetStore(path), recorded_worlds, recorded_config, LocalExecutor(1)))
    assert store_files(path, "episodes", "worlds") == reference


def test_embeddings_of_a_missing_or_damaged_episode_or_of_another_length_are_damaged(recorded_dataset, capsys):
    store, path = recorded_dataset, recorded_dataset.path
    ids = store.episode_ids()
    poses = {e: len(store.episode(e).pose) for e in ids[:4]}
    for e in ids[:4]:
        store.write_embeddings("codes", e, np.zeros((poses[e] + (e == ids[1]), 128), np.float32))
    shutil.rmtree(path / "episodes" / ids[2])  # a copy that lost the episode but kept its codes
    shutil.rmtree(path / "episodes" / ids[3] / "control" / "c")
    code, report, _ = _verify(capsys, path)
    assert code == 2 and list(report["damaged_episodes"]) == [ids[3]]
    assert report["damaged_embeddings"] == {
        f"codes/{ids[1]}": f"{poses[ids[1]] + 1} codes for the {poses[ids[1]]} poses of its episode",
        f"codes/{ids[2]}": f"its episode {ids[2]} is not in the store",
        f"codes/{ids[3]}": f"its episode {ids[3]} is damaged"}
    assert _verify(capsys, path, "--repair")[0] == 2
    assert _verify(capsys, path)[:2] == (0, {**report, "ok": True, "damaged": 0, "damaged_episodes": {},
                                             "damaged_embeddings": {}})
    store = DatasetStore(path)
    assert [e for e in ids if store.has_embeddings("codes", e)] == [ids[0]]
    np.testing.assert_array_equal(store.read_embeddings("codes", ids[0]), np.zeros((poses[ids[0]], 128)))
