"""``collect --policy``: the exploration each episode drives, recorded with it and checked on resume."""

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


def test_resuming_with_the_other_policy_is_refused_naming_the_field(worlds, tmp_path, capsys):
    out = tmp_path / "resume.zarr"
    assert main(_args(worlds, out, "--policy", "identification")) == 0
    capsys.readouterr()
    assert main(_args(worlds, out)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "policy: identification there, sinusoid here" in err[0]
    assert main(_args(worlds, out, "--policy", "identification")) == 0  # the same policy resumes


def test_a_store_that_records_no_policy_was_collected_by_the_sinusoid(worlds, tmp_path, capsys):
    out = tmp_path / "old.zarr"
    assert main(_args(worlds, out)) == 0
    store = DatasetStore(out)
    assert store.episode(store.episode_ids()[0]).attrs["policy"]["type"] == "sinusoid"
    old = {k: v for k, v in store.attrs["collect"].items() if k != "policy"}
    store.update_attrs(collect=old)  # as a version without --policy recorded it
    capsys.readouterr()
    assert main(_args(worlds, out, "--policy", "identification")) == 2
    assert "policy: sinusoid there, identification here" in capsys.readouterr().err
    assert main(_args(worlds, out)) == 0


def test_an_unknown_policy_is_a_config_error():
    with pytest.raises(ConfigError, match="^policy must be one of sinusoid, identification"):
        CollectConfig(policy="chirp")
