"""Buffers from the drives of one exploration policy, queries from another's (``buffer_policy``, ``query_policy``),
on a store that holds sinusoid and identification drives of the same worlds."""

import dataclasses
import json
import shutil

import numpy as np
import pytest

from vertiadaptor import cli
from vertiadaptor.collect.collector import CollectConfig, collect
from vertiadaptor.dataset.sampler import upright_prefix
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.errors import ConfigError
from vertiadaptor.evaluate import EvalProtocol, load_eval_worlds
from vertiadaptor.evaluate.results import _world_entries
from vertiadaptor.parallel import LocalExecutor
from vertiadaptor.worlds import World

OTHER = EvalProtocol(examples=12, horizon=4, max_horizon=8, query_stride=3, max_queries=20)
SAME = EvalProtocol(examples=12, horizon=4, max_horizon=8, protocol="same-drive", score_seconds=2.0)


@pytest.fixture(scope="module")
def two_policies(_recorded_dataset_dir, tmp_path_factory) -> DatasetStore:
    """The recorded dataset (6 worlds, 2 sinusoid drives of 4 s each) with 2 identification drives a world."""
    path = shutil.copytree(_recorded_dataset_dir, tmp_path_factory.mktemp("two") / "data.zarr")
    worlds = [(f, World.load(f)) for f in sorted((_recorded_dataset_dir.parent / "worlds").glob("*.world.npz"))]
    cfg = CollectConfig(2, 4.0, seed=0, start_margin_m=4.0, policy="identification")
    list(collect(DatasetStore(path), worlds, cfg, LocalExecutor(1)))
    return DatasetStore(path)


def _drives(store: DatasetStore) -> dict[str, list[tuple[str, int]]]:
    """World name -> (policy, usable transitions) of its drives in store order, read from the episode attributes
    and poses (the drives the evaluation reads: trimmed at a flip, at least one transition)."""
    out: dict[str, list[tuple[str, int]]] = {}
    for eid, a in store.episode_attrs().items():
        n = upright_prefix(store.episode(eid).pose) - 1
        if n >= 1:
            out.setdefault(a["world_name"], []).append((a["policy"]["type"], n))
    return out


def _expected(store: DatasetStore, p: EvalProtocol) -> list[tuple[str, int, list[tuple[int, int]]]]:
    """(world, buffer drive, query starts) of every other-drive problem, computed from :func:`_drives` alone."""
    M, H = p.examples, p.max_horizon
    out = []
    for name, drives in sorted(_drives(store).items()):
        buffers = [b for b, (policy, n) in enumerate(drives) if n >= M and p.buffer_policy in (None, policy)]
        for b in buffers[:p.buffers]:
            sources = [i for i, (policy, _) in enumerate(drives) if p.query_policy in (None, policy)]
            others = [i for i in sources if i != b]
            starts = [(i, t0) for i in others for t0 in range(0, drives[i][1] - H + 1, p.query_stride)] if others \
                else [(b, t0) for t0 in range(M, drives[b][1] - H + 1, p.query_stride) if b in sources]
            if len(starts) > p.max_queries:
                starts = [starts[j] for j in np.linspace(0, len(starts) - 1, p.max_queries).round().astype(int)]
            if starts:
                out.append((name, b, starts))
    return out


def _problems(store: DatasetStore, p: EvalProtocol):
    problems, skipped = load_eval_worlds(store, store.world_hashes(), None, p)
    return [(w.name, w.buffer_episode, [tuple(s) for s in w.queries.source.tolist()]) for w in problems], skipped


def test_identification_buffers_are_scored_on_the_sinusoid_drives(two_policies):
    store, p = two_policies, dataclasses.replace(OTHER, buffer_policy="identification", query_policy="sinusoid")
    drives = _drives(store)
    assert all(sorted(d for d, _ in ds) == ["identification"] * 2 + ["sinusoid"] * 2 for ds in drives.values())
    problems, skipped = load_eval_worlds(store, store.world_hashes(), None, p)
    assert problems and not skipped
    for w in problems:
        assert drives[w.name][w.buffer_episode][0] == "identification"
        assert w.episodes[w.buffer_episode].policy == "identification"
        assert {drives[w.name][int(e)][0] for e in w.queries.source[:, 0]} == {"sinusoid"}
        assert w.query_policies() == ["sinusoid"] and not w.buffer_steps(12) & w.query_steps()
    got, _ = _problems(store, p)
    assert got == _expected(store, p)
    assert len(got) == sum(n >= 12 for ds in drives.values() for d, n in ds if d == "identification")
    assert sum(len(q) for *_, q in got) == sum(len(q) for *_, q in _expected(store, p)) > 0


@pytest.mark.parametrize("policies", [(None, None), ("sinusoid", None), (None, "identification"),
                                      ("sinusoid", "sinusoid"), ("identification", "identification")])
def test_every_choice_of_policies_gives_the_problems_counted_from_the_attributes(two_policies, policies):
    p = dataclasses.replace(OTHER, buffer_policy=policies[0], query_policy=policies[1])
    got, skipped = _problems(two_policies, p)
    assert got == _expected(two_policies, p) and not skipped


def test_no_policy_asked_gives_the_problems_of_every_drive(recorded_dataset, two_policies):
    """None/None reads every drive alike: on a one-policy store the same problems as asking for its policy, and
    on the two-policy store the problems over all four drives of a world."""
    one, _ = _problems(recorded_dataset, OTHER)
    assert one == _expected(recorded_dataset, OTHER)
    assert one == _problems(recorded_dataset, dataclasses.replace(OTHER, buffer_policy="sinusoid",
                                                                  query_policy="sinusoid"))[0]
    both, _ = _problems(two_policies, OTHER)
    assert len(both) == sum(n >= 12 for ds in _drives(two_policies).values() for _, n in ds) > len(one)


def test_a_world_without_a_drive_of_the_asked_policy_is_skipped_with_the_reason(two_policies):
    problems, skipped = load_eval_worlds(two_policies, two_policies.world_hashes(), None,
                                         dataclasses.replace(OTHER, buffer_policy="constant"))
    assert not problems and set(skipped.values()) == {"no episode of policy constant with 12 usable transitions"}
    problems, skipped = load_eval_worlds(two_policies, two_policies.world_hashes(), None,
                                         dataclasses.replace(OTHER, buffer_policy="sinusoid", query_policy="constant"))
    assert not problems and set(skipped.values()) == {
        "no query window of 8 transitions in an episode of policy constant outside the buffer"}


def test_same_drive_adapts_and_scores_the_drives_of_the_buffer_policy(two_policies):
    p = dataclasses.replace(SAME, buffer_policy="identification")
    problems, _ = load_eval_worlds(two_policies, two_policies.world_hashes(), None, p)
    drives = _drives(two_policies)
    want = sorted((name, b) for name, ds in drives.items() for b, (d, n) in enumerate(ds)
                  if d == "identification" and n >= 12 + 8)
    assert sorted((w.name, w.buffer_episode) for w in problems) == want and want
    assert all({int(e) for e in w.queries.source[:, 0]} == {w.buffer_episode} for w in problems)


@pytest.mark.parametrize("protocol", ["same-drive", "streaming"])
def test_a_query_policy_is_refused_where_the_queries_are_the_buffer_drive(protocol, tmp_path, capsys):
    with pytest.raises(ConfigError) as e:
        EvalProtocol(protocol=protocol, query_policy="sinusoid")
    assert e.value.fields == ("query_policy",)
    argv = ["--data", str(tmp_path / "d"), "--runs", str(tmp_path / "r"), "--out", str(tmp_path / "o"),
            "--protocol", protocol, "--query-policy", "sinusoid"]
    for command in ("evaluate", "ceiling"):
        assert cli.main([command, *argv]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("error: --query-policy 'sinusoid' is for other-drive")


def test_the_world_entries_name_the_policies_of_buffers_and_queries(two_policies):
    p = dataclasses.replace(OTHER, buffer_policy="identification", query_policy="sinusoid")
    problems, _ = load_eval_worlds(two_policies, two_policies.world_hashes(), None, p)
    entries = _world_entries(problems)
    assert len(entries) == 6 and sum(len(e["buffer_episodes"]) for e in entries) == len(problems)
    assert all(e["buffer_policies"] == ["identification"] * len(e["buffer_episodes"]) and
               e["query_policies"] == ["sinusoid"] for e in entries)
    mixed, _ = load_eval_worlds(two_policies, two_policies.world_hashes(), None, OTHER)
    assert {p for e in _world_entries(mixed) for p in e["buffer_policies"]} == {"identification", "sinusoid"}
    assert all(e["query_policies"] == ["identification", "sinusoid"] for e in _world_entries(mixed))


@pytest.mark.slow
def test_results_record_the_policies_of_buffers_and_queries(two_policies, tmp_path, capsys):
    store = DatasetStore(shutil.copytree(two_policies.path, tmp_path / "data.zarr"))
    assert cli.main(["dataset", "split", str(store.path), "--test-fraction", "0.34", "--val-fraction", "0.17",
                     "--allow-missing-classes", "--json"]) == 0
    run = tmp_path / "va"
    assert cli.main(["train", "--data", str(store.path), "--embeddings", "none", "--out", str(run),
                     "--preset", "tiny", "--steps", "1", "--num-trajectories", "5", "--num-examples", "2",
                     "--no-progress"]) == 0
    capsys.readouterr()
    out = tmp_path / "eval"
    assert cli.main(["evaluate", "--runs", str(run), "--data", str(store.path), "--out", str(out),
                     "--embeddings", "none", "--examples", "12", "--horizon", "4", "--max-horizon", "8",
                     "--query-stride", "3", "--no-tuned", "--buffer-policy", "identification",
                     "--query-policy", "sinusoid", "--json"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["protocol"]["buffer_policy"] == "identification" and res["protocol"]["query_policy"] == "sinusoid"
    assert res["worlds"]
    for w in res["worlds"]:
        assert w["buffer_policies"] == ["identification"] * len(w["buffer_episodes"])
        assert w["query_policies"] == ["sinusoid"]
    capsys.readouterr()  # the saved results are of these roles: a rerun with others is refused naming the field
    assert cli.main(["evaluate", "--runs", str(run), "--data", str(store.path), "--out", str(out),
                     "--embeddings", "none", "--examples", "12", "--horizon", "4", "--max-horizon", "8",
                     "--query-stride", "3", "--no-tuned", "--buffer-policy", "sinusoid",
                     "--query-policy", "sinusoid", "--json"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "protocol.buffer_policy: identification there, sinusoid here" in err
