"""``collect --policy``: the exploration each episode drives, recorded with it and checked on resume."""

import hashlib
import json

import numpy as np
import pytest

from vertiadaptor.cli import main
from vertiadaptor.collect.collector import CollectConfig
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.errors import ConfigError
from vertiadaptor.sim import IdentificationExploration
from vertiadaptor.worlds import generate_world


@pytest.fixture(scope="module")
def worlds(tmp_path_factory):
    d = tmp_path_factory.mktemp("worlds")
    generate_world("low", "rigid", 1, size_m=20.0).save(d / "low")
    return d


def _args(worlds, out, *extra):
    return ["collect", "--worlds", str(worlds), "--out", str(out), "--episodes-per-world", "2", "--seconds", "2",
            "--start-margin-m", "2", "--no-progress", "--json", *extra]


def test_identification_episodes_record_their_policy_and_drive_it(worlds, tmp_path, capsys):
    out = tmp_path / "ident.zarr"
    assert main(_args(worlds, out, "--policy", "identification")) == 0
    store = DatasetStore(out)
    assert store.attrs["collect"]["policy"] == "identification"
    assert len(store.episode_ids()) == 2
    for eid in store.episode_ids():
        ep = store.episode(eid)
        policy = IdentificationExploration.sample(np.random.default_rng([ep.attrs["seed"], 0]))
        assert ep.attrs["policy"] == json.loads(json.dumps(policy.to_dict()))
        assert ep.attrs["policy"]["type"] == "identification"
        expected = np.array([policy(k * 0.1) for k in range(len(ep.control))], np.float32)
        np.testing.assert_allclose(ep.control, expected, atol=1e-6)  # the nominal robot logs what it was told


def _seed(base: str, world_hash: str, k: int) -> int:
    """The episode seed formula (an independent statement of ``collector.episode_seed``)."""
    return int.from_bytes(hashlib.sha256(f"{base}/{world_hash}/{k}".encode()).digest()[:8], "little") >> 1


def _episodes(out) -> dict[str, dict]:
    """Episode id -> (policy name, seed) of a store."""
    return {eid: (a["policy"]["type"], a["seed"]) for eid, a in DatasetStore(out).episode_attrs().items()}


def _error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_a_second_policy_adds_its_drives_and_each_policy_resumes_and_refuses_alone(worlds, tmp_path, capsys):
    """The sinusoid drives keep the ids and seeds of a one-policy store; the identification drives of a second
    run get their own ids and seeds, on every world; each policy's plan is recorded and checked on its own."""
    out = tmp_path / "two.zarr"
    assert main(_args(worlds, out)) == 0
    sinusoid = _episodes(out)
    (key,) = DatasetStore(out).world_hashes()
    name = DatasetStore(out).world_meta(key)["name"]
    assert sinusoid == {f"{name}-{key[:8]}-{k:04d}": ("sinusoid", _seed("0", key, k)) for k in range(2)}
    capsys.readouterr()
    assert main(_args(worlds, out, "--policy", "identification")) == 0
    assert json.loads(capsys.readouterr().out)["new_sim_s"] == 4.0  # 2 new drives of 2 s
    both = _episodes(out)
    ident = {f"{name}-{key[:8]}-identification-{k:04d}": ("identification", _seed("0/identification", key, k))
             for k in range(2)}
    assert both == {**sinusoid, **ident}
    store = DatasetStore(out)
    assert store.info()["policies"] == {"identification": 2, "sinusoid": 2}
    for eid in ident:
        ep = store.episode(eid)
        policy = IdentificationExploration.sample(np.random.default_rng([ep.attrs["seed"], 0]))
        np.testing.assert_allclose(ep.control, [policy(k * 0.1) for k in range(len(ep.control))], atol=1e-6)
    assert store.attrs["collect"]["policy"] == "sinusoid"
    assert store.attrs["collect_policies"]["identification"]["policy"] == "identification"
    for policy in ("sinusoid", "identification"):  # each resumes: nothing new
        assert main(_args(worlds, out, "--policy", policy)) == 0
        assert json.loads(capsys.readouterr().out)["new_sim_s"] == 0.0
    assert _episodes(out) == both
    assert main(_args(worlds, out, "--policy", "identification", "--seconds", "3")) == 2
    assert "seconds: 2.0 there, 3.0 here" in _error(capsys)
    assert main(_args(worlds, out, "--seed", "1")) == 2
    assert "seed: 0 there, 1 here" in _error(capsys)
    assert main(_args(worlds, out, "--policy", "identification", "--seed", "1", "--no-resume")) == 0
    capsys.readouterr()  # --no-resume starts that policy's drives again, the other's stay
    again = _episodes(out)
    assert {e: v for e, v in again.items() if v[0] == "sinusoid"} == sinusoid
    assert {e: v[1] for e, v in again.items() if v[0] == "identification"} == {
        e: _seed("1/identification", key, int(e[-4:])) for e in ident}
    assert DatasetStore(out).attrs["collect_policies"]["identification"]["seed"] == 1
    assert main(_args(worlds, out)) == 0  # the sinusoid plan is unchanged


def test_a_store_first_collected_with_identification_keeps_its_ids(worlds, tmp_path, capsys):
    """A one-policy identification store (as collected before stores held several policies) resumes with the
    same ids; the sinusoid drives added to it are the named ones."""
    out = tmp_path / "ident-first.zarr"
    assert main(_args(worlds, out, "--policy", "identification")) == 0
    first = _episodes(out)
    (key,) = DatasetStore(out).world_hashes()
    name = DatasetStore(out).world_meta(key)["name"]
    assert first == {f"{name}-{key[:8]}-{k:04d}": ("identification", _seed("0", key, k)) for k in range(2)}
    assert main(_args(worlds, out, "--policy", "identification")) == 0
    assert main(_args(worlds, out)) == 0
    added = {e: v for e, v in _episodes(out).items() if e not in first}
    assert added == {f"{name}-{key[:8]}-sinusoid-{k:04d}": ("sinusoid", _seed("0/sinusoid", key, k)) for k in range(2)}
    capsys.readouterr()
    assert main(_args(worlds, out, "--policy", "identification")) == 0
    assert json.loads(capsys.readouterr().out)["new_sim_s"] == 0.0


def test_a_store_that_records_no_policy_was_collected_by_the_sinusoid(worlds, tmp_path, capsys):
    out = tmp_path / "old.zarr"
    assert main(_args(worlds, out)) == 0
    store = DatasetStore(out)
    assert store.episode(store.episode_ids()[0]).attrs["policy"]["type"] == "sinusoid"
    old = {k: v for k, v in store.attrs["collect"].items() if k != "policy"}
    store.update_attrs(collect=old)  # as a version without --policy recorded it
    before = _episodes(out)
    capsys.readouterr()
    assert main(_args(worlds, out)) == 0  # resumes as the sinusoid's plan
    assert json.loads(capsys.readouterr().out)["new_sim_s"] == 0.0 and _episodes(out) == before
    assert main(_args(worlds, out, "--policy", "identification", "--seconds", "3")) == 0  # a policy of its own
    assert main(_args(worlds, out, "--seconds", "3")) == 2
    assert "seconds: 2.0 there, 3.0 here" in _error(capsys)
    assert len(_episodes(out)) == 4


def test_an_unknown_policy_is_a_config_error():
    with pytest.raises(ConfigError, match="^policy must be one of sinusoid, identification"):
        CollectConfig(policy="chirp")


def test_an_episode_policy_recorded_without_its_type_is_the_sinusoid():
    """Stores collected before policies recorded their type hold sinusoid drives (the only exploration then):
    the evaluation's drive roles and collect's per-policy resume read them as such; a log records none."""
    from vertiadaptor.dataset.store import episode_policy

    assert episode_policy({"policy": {"amplitude": 0.5, "frequency_hz": 0.2}}) == "sinusoid"
    assert episode_policy({"policy": {"type": "identification", "band_hz": [0.1, 2.5]}}) == "identification"
    assert episode_policy({"policy": {}}) == episode_policy({}) == ""
