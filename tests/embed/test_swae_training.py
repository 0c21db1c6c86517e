"""The SWAE training config: the network is one ``SWAEConfig`` in it; runs recorded before that still resume."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
from recorded_runs import rewrite_recorded_config

from vertiadaptor import checkpoints, cli
from vertiadaptor.dataset.patches import PatchConfig
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.embed.swae import SWAEConfig, load_swae
from vertiadaptor.embed.training import SWAETrainConfig, current_record, train_swae
from vertiadaptor.errors import ConfigError, InputError
from vertiadaptor.resume import differing_fields

PRIOR = Path(__file__).resolve().parents[2] / "src" / "vertiadaptor" / "models" / "pretrained"


def test_the_training_config_holds_the_network_and_repeats_none_of_its_fields():
    network = {f.name for f in dataclasses.fields(SWAEConfig)}
    training = {f.name for f in dataclasses.fields(SWAETrainConfig)}
    assert not network & training, network & training
    cfg = SWAETrainConfig(swae=SWAEConfig("semantic", PatchConfig(size=32), channels=(8, 16, 32), final_size=2))
    assert cfg.model_config(0.3) == SWAEConfig("semantic", PatchConfig(size=32), channels=(8, 16, 32), final_size=2,
                                               elevation_scale_m=0.3)
    with pytest.raises(ConfigError, match="estimated from the training patches"):
        SWAETrainConfig(swae=SWAEConfig(elevation_scale_m=0.5))


def test_the_network_flags_are_the_swae_configs_and_the_estimated_scale_is_none(capsys):
    assert cli.main(["embed", "train", "--help"]) == 0
    text = capsys.readouterr().out
    for flag in ("--modality", "--latent-dim", "--channels", "--stem-stride", "--final-size", "--patch.size",
                 "--batch-size", "--scale-samples"):
        assert flag in text, flag
    assert "--elevation-scale-m" not in text and "--swae." not in text


def _flat_record(cfg: SWAETrainConfig, worlds: dict) -> dict:
    """The record a run of ``cfg`` got before the network was nested: the network fields beside the loop's."""
    loop = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg) if f.name != "swae"}
    net = cfg.swae
    return json.loads(json.dumps({**loop, "modality": net.modality, "patch": dataclasses.asdict(net.patch),
                                  "latent_dim": net.latent_dim, "channels": net.channels,
                                  "stem_stride": net.stem_stride, **worlds}))


def test_a_run_recorded_with_the_network_fields_at_the_top_level_resumes(dataset, tmp_path, tiny_config):
    store = DatasetStore(dataset)
    cfg = tiny_config("elevation", steps=4, checkpoint_every=4)
    train_swae(store, cfg, tmp_path / "run")
    state = checkpoints.load_latest(tmp_path / "run").trainer_state["config"]
    worlds = {k: state[k] for k in ("train_worlds", "val_worlds")}
    rewrite_recorded_config(tmp_path / "run", _flat_record(cfg, worlds))
    resumed = train_swae(store, dataclasses.replace(cfg, steps=6), tmp_path / "run")
    assert resumed["resumed_from"] == 4 and load_swae(tmp_path / "run").step == 6
    other = dataclasses.replace(cfg, swae=dataclasses.replace(cfg.swae, latent_dim=32))
    rewrite_recorded_config(tmp_path / "run", _flat_record(other, worlds))
    with pytest.raises(InputError, match="swae.latent_dim: 32 there, 64 here"):
        train_swae(store, dataclasses.replace(cfg, steps=8), tmp_path / "run")


def test_the_shipped_swaes_training_records_read_as_the_configs_they_were_trained_with():
    """The shipped prior's SWAEs were recorded in the flat layout: read now, they are the demo's configs."""
    for modality in ("elevation", "semantic"):
        recorded = json.loads((PRIOR / f"swae-{modality}" / "model.json").read_text())["training"]
        assert "swae" not in recorded and recorded["modality"] == modality
        cfg = SWAETrainConfig(swae=SWAEConfig(modality, PatchConfig(size=128)), steps=recorded["steps"],
                              precision="auto")
        assert differing_fields(current_record(recorded), cfg.to_dict()) == []
        network = load_swae(PRIOR / f"swae-{modality}").config
        assert network == cfg.model_config(network.elevation_scale_m)
