import dataclasses
import json

import pytest
import torch
from recorded_runs import rewrite_recorded_config

from vertiadaptor import checkpoints, cli
from vertiadaptor.dataset import SamplerSplits, SyntheticWorlds, Transitions, open_sampler
from vertiadaptor.errors import InputError
from vertiadaptor.models import (RolloutProtocol, TrainConfig, VAConfig, load_model, load_run, protocol_metrics,
                                 save_model, train)

SMALL = VAConfig(k=3, hidden=12, embed_hidden=8)


def _cfg(steps=4, **kw):
    return TrainConfig(**{**dict(steps=steps, num_worlds=3, num_trajectories=5, num_examples=2, trajectory_length=10,
                                 validate_every=2, validation_batches=1, checkpoint_every=2, stats_batches=1),
                          **kw})


def test_checkpoint_round_trip_gives_identical_predictions(small_model, batch, tmp_path):
    with torch.no_grad():
        small_model.alpha_prior.copy_(torch.tensor([0.1, 0.2, 0.3, 0.4]))
    save_model(small_model, tmp_path, step=7)
    loaded = load_model(tmp_path)
    full = batch.transitions()
    ex = Transitions(full.pose[0], full.control[0], full.embedding[0], full.next_pose[0])
    a, b = small_model.adapt(ex), loaded.adapt(ex)
    assert torch.equal(a.alpha, b.alpha)
    x0, u, e = batch.pose[0, :, 0], batch.control[0], batch.embedding[0]
    with torch.no_grad():
        assert torch.equal(a.rollout(x0, u, e), b.rollout(x0, u, e))
    assert torch.equal(loaded.prior().alpha, small_model.prior().alpha)
    assert loaded.conditioning.stats() == small_model.conditioning.stats()
    meta = json.loads((tmp_path / "model.json").read_text())
    assert meta["step"] == 7 and meta["model"]["k"] == 4
    # a safetensors file from another step is detected
    save_model(small_model, tmp_path / "other", step=8)
    (tmp_path / "model.safetensors").write_bytes((tmp_path / "other" / "model.safetensors").read_bytes())
    with pytest.raises(InputError, match="step"):
        load_model(tmp_path)


def test_resume_continues_from_saved_step(splits, tmp_path):
    data = SamplerSplits(*splits)
    full = train(SMALL, _cfg(steps=4), data, tmp_path / "full", progress=False)
    part = train(SMALL, _cfg(steps=4), data, tmp_path / "part", progress=False, stop_after=2)  # "interrupted"
    assert part["steps"] == 2 and part["resumed_from"] is None
    resumed = train(SMALL, _cfg(steps=4), data, tmp_path / "part", progress=False)  # resuming is the default
    assert resumed["resumed_from"] == 2 and resumed["steps"] == 4
    a, b = load_model(tmp_path / "full"), load_model(tmp_path / "part")
    for (n, p), (_, q) in zip(a.state_dict().items(), b.state_dict().items()):
        torch.testing.assert_close(p, q, atol=1e-6, rtol=1e-5, msg=n)
    assert full["train_loss"] == pytest.approx(resumed["train_loss"], rel=1e-4)
    ckpt = checkpoints.load_latest(tmp_path / "part")
    assert ckpt.step == 4 and ckpt.trainer_state["scheduler"]["steps"] == 4
    assert [h["step"] for h in ckpt.trainer_state["history"]] == [2, 4]
    assert [json.loads(line)["step"] for line in (tmp_path / "part" / "metrics.jsonl").read_text().splitlines()] \
        == [2, 4]
    assert [p.name for p in (tmp_path / "part").glob("trainer-*")] == ["trainer-00000004.safetensors"]
    assert (tmp_path / "part" / "tensorboard").is_dir()



def test_a_run_recorded_with_flat_adaptation_settings_resumes(splits, tmp_path):
    """A run whose trainer state recorded the adaptation settings flat (``adapt_ridge``, ``adapt_towards_prior``,
    ...: model.json versions 1 and 2) resumes; a flat setting that differs is named by its field now."""
    data = SamplerSplits(*splits)
    train(SMALL, _cfg(steps=4), data, tmp_path / "run", progress=False, stop_after=2)
    record = checkpoints.load_latest(tmp_path / "run").trainer_state["config"]
    settings = record.pop("adaptation")
    assert settings["centre"] == "zero"
    flat = {**record, "adapt_ridge": settings["ridge"], "adapt_towards_prior": False,
            "adapt_ridge_rule": settings["rule"], "adapt_rollout_steps": settings["rollout_steps"],
            "adapt_rollout_horizon": settings["rollout_horizon"]}
    rewrite_recorded_config(tmp_path / "run", flat)
    assert train(SMALL, _cfg(steps=4), data, tmp_path / "run", progress=False)["resumed_from"] == 2
    rewrite_recorded_config(tmp_path / "run", {**flat, "adapt_towards_prior": True})
    with pytest.raises(InputError, match="adaptation.centre"):
        train(SMALL, _cfg(steps=6), data, tmp_path / "run", progress=False)

@pytest.mark.parametrize("crash_after", [1, 2])
def test_resume_after_a_crash_between_checkpoint_writes(splits, tmp_path, monkeypatch, kill_checkpoint, crash_after):
    """A kill after the trainer state (1) or after the weights (2) of step 4: resuming continues exactly."""
    data = SamplerSplits(*splits)
    full = train(SMALL, _cfg(steps=6), data, tmp_path / "full", progress=False)
    kill_checkpoint(4, crash_after)
    with pytest.raises(KeyboardInterrupt):
        train(SMALL, _cfg(steps=6), data, tmp_path / "part", progress=False)
    monkeypatch.undo()
    meta = json.loads((tmp_path / "part" / "model.json").read_text())
    assert meta["step"] == 2  # model.json of step 4 was never written
    resumed = train(SMALL, _cfg(steps=6), data, tmp_path / "part", progress=False)
    assert resumed["resumed_from"] == (2 if crash_after == 1 else 4)
    a, b = load_model(tmp_path / "full"), load_model(tmp_path / "part")
    for (n, p), (_, q) in zip(a.state_dict().items(), b.state_dict().items()):
        torch.testing.assert_close(p, q, atol=1e-6, rtol=1e-5, msg=n)
    assert full["train_loss"] == pytest.approx(resumed["train_loss"], rel=1e-4)


def test_resume_refuses_a_trainer_state_of_other_weights(splits, tmp_path):
    data = SamplerSplits(*splits)
    train(SMALL, _cfg(steps=2), data, tmp_path / "a", progress=False)
    train(SMALL, _cfg(steps=2, seed=5), data, tmp_path / "b", progress=False)
    (tmp_path / "a" / "model.safetensors").write_bytes((tmp_path / "b" / "model.safetensors").read_bytes())
    with pytest.raises(InputError, match="does not belong"):
        train(SMALL, _cfg(steps=4), data, tmp_path / "a", progress=False)
    (tmp_path / "a" / "trainer-00000002.safetensors").unlink()
    with pytest.raises(InputError, match="optimizer state"):
        train(SMALL, _cfg(steps=4), data, tmp_path / "a", progress=False)


def test_the_resume_rule_same_config_resumes_another_is_refused_no_resume_restarts(splits, tmp_path, capsys):
    data = SamplerSplits(*splits)
    out = tmp_path / "run"
    first = train(SMALL, _cfg(steps=2), data, out, progress=False)
    with pytest.raises(InputError, match=r"lr: 0\.001 there, 0\.003 here") as refused:
        train(SMALL, _cfg(steps=4, lr=3e-3), data, out, progress=False)
    assert "lr_min" not in str(refused.value) and "steps" not in str(refused.value)
    with pytest.raises(InputError, match="k: 3 there, 4 here"):
        train(dataclasses.replace(SMALL, k=4), _cfg(steps=4), data, out, progress=False)
    with pytest.raises(InputError, match=r"method: va there, mlp here"):
        from vertiadaptor.models import MLPConfig
        train(MLPConfig(hidden=12, embed_hidden=8), _cfg(steps=4), data, out, progress=False)
    again = train(SMALL, _cfg(steps=2, lr=3e-3), data, out, resume=False, progress=False)
    assert again["resumed_from"] is None and again["steps"] == 2 and again["train_loss"] != first["train_loss"]
    assert json.loads((out / "model.json").read_text())["training"]["lr"] == 3e-3
    assert [json.loads(line)["step"] for line in (out / "metrics.jsonl").read_text().splitlines()] == [2]
    rc = cli.main(["train", "--method", "va", "--data", "synthetic:8,4", "--out", str(out), "--preset", "tiny",
                   "--steps", "3", "--lr", "0.002", "--json"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith("error: ") and "lr: " in err[-1] and len(err) == 1


def test_a_trainer_state_without_its_schedule_or_history_is_one_error_naming_the_file(splits, tmp_path):
    from safetensors import safe_open
    from safetensors.torch import save_file

    data = SamplerSplits(*splits)
    out = tmp_path / "run"
    train(SMALL, _cfg(steps=2), data, out, progress=False)
    trainer_file = out / "trainer-00000002.safetensors"
    with safe_open(str(trainer_file), framework="pt") as f:
        meta, tensors = f.metadata(), {k: f.get_tensor(k) for k in f.keys()}
    state = json.loads(meta["state"])
    for key in ("scheduler", "history"):
        save_file(tensors, str(trainer_file), metadata={**meta, "state": json.dumps(
            {k: v for k, v in state.items() if k != key})})
        with pytest.raises(InputError, match=f"trainer-00000002.safetensors: .*no {key}"):
            train(SMALL, _cfg(steps=4), data, out, progress=False)


def test_a_checkpoint_write_killed_midway_leaves_no_temporary_behind(splits, tmp_path):
    data = SamplerSplits(*splits)
    out = tmp_path / "run"
    train(SMALL, _cfg(steps=2), data, out, progress=False)
    stale = [out / ".model.safetensors.abc123.tmp", out / ".model.json.x.tmp",
             out / ".trainer-00000004.safetensors.y.tmp"]
    for path in stale:
        path.write_bytes(b"")  # what a SIGKILL during a write leaves
    (out / ".unrelated.tmp").write_bytes(b"")
    train(SMALL, _cfg(steps=4), data, out, progress=False)
    assert not any(p.exists() for p in stale) and (out / ".unrelated.tmp").exists()


def test_training_reduces_the_validation_loss(splits, tmp_path):
    cfg = _cfg(steps=40, lr=3e-3, validate_every=5, validation_batches=2)
    r = train(VAConfig(k=4, hidden=32, embed_hidden=16), cfg, SamplerSplits(*splits), tmp_path, progress=False)
    hist = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert hist[-1]["val"]["loss"] < 0.7 * hist[0]["val"]["loss"], [h["val"]["loss"] for h in hist]
    assert r["steps"] == 40


def _va_vs_fixed(splits, family, tmp_path, steps, hidden):
    data = SamplerSplits(*splits)
    unseen = family.sampler(range(1000, 1032))  # never in train/validation
    results = {}
    for adaptive in (True, False):
        cfg = dataclasses.replace(TrainConfig.preset("tiny"), steps=steps, validate_every=10 ** 6,
                                  checkpoint_every=10 ** 6)
        model = dataclasses.replace(VAConfig.preset("tiny"), hidden=hidden, adaptive=adaptive)
        train(model, cfg, data, tmp_path / str(adaptive), progress=False)
        run = load_run(tmp_path / str(adaptive))
        results[adaptive] = protocol_metrics(run.model, unseen, RolloutProtocol.of_training(run.training, 4, 7))
    return results[True], results[False]


def test_tiny_va_beats_fixed_model_on_unseen_worlds(splits, family, tmp_path):
    va, fixed = _va_vs_fixed(splits, family, tmp_path, steps=60, hidden=32)
    assert va["loss"] < fixed["loss"], (va, fixed)
    assert va["loss"] < va["loss_prior"]  # adaptation itself helps


@pytest.mark.slow
def test_va_beats_fixed_model_by_a_margin(splits, family, tmp_path):
    va, fixed = _va_vs_fixed(splits, family, tmp_path, steps=400, hidden=48)
    assert va["loss"] < 0.7 * fixed["loss"], (va, fixed)
    assert va["pos_err_m"] < fixed["pos_err_m"]


def test_cli_train_command(tmp_path, capsys):
    out = tmp_path / "run"
    rc = cli.main(["train", "--method", "va", "--data", "synthetic:8,4", "--out", str(out), "--preset", "tiny",
                   "--steps", "3", "--json"])
    assert rc == 0
    captured = capsys.readouterr()
    result = json.loads(captured.out.strip().splitlines()[-1])
    assert "train va" in captured.err and "3/3" in captured.err  # the bar goes to stderr, --json or not
    assert result["steps"] == 3 and (out / "model.safetensors").exists() and (out / "result.json").exists()
    rc = cli.main(["train", "--data", "/nonexistent/ds", "--out", str(tmp_path / "x"), "--preset", "tiny"])
    assert rc == 2
    assert "/nonexistent/ds" in capsys.readouterr().err


def test_open_sampler_hook():
    s = open_sampler(SyntheticWorlds.from_flag("synthetic:5,3"))
    assert s.train.num_worlds == 5 and s.validation.num_worlds == 3
    assert SyntheticWorlds.from_flag("synthetic") == SyntheticWorlds(64, 16)
    with pytest.raises(InputError, match="data: expected synthetic:TRAIN,VAL") as refused:
        SyntheticWorlds.from_flag("synthetic:x")
    assert refused.value.field == "data"
    with pytest.raises(ValueError):  # not synthetic: the command line tries it as a path next
        SyntheticWorlds.from_flag("runs/store")


def test_loss_weighting_and_the_basis_norm_regulariser(small_model, batch):
    """Oracles: both losses from rollout errors composed by hand (sigma-weighted and with unit weights);
    the regulariser adds weight * mean (diag<G, G> - 1)^2 computed from the basis increments."""
    import dataclasses as dc

    from vertiadaptor.models.losses import query_windows, rollout_errors, weighted_loss
    from vertiadaptor.models.va.model import VAObjective

    cfg = _cfg(num_trajectories=6, num_examples=3, horizon=4)
    with torch.no_grad():
        ex = batch.select(slice(0, 3)).transitions()
        alpha = small_model.coefficients(ex)
        windows = query_windows(batch.select(slice(3, None)), 4, cfg.rollouts_per_query, torch.Generator().manual_seed(1))
        err = rollout_errors(lambda x, u, e: small_model.predict_delta(x, u, e, alpha), *windows)
        for weighting, scale in (("sigma", small_model.delta_scale), ("unweighted", torch.ones(6))):
            objective = VAObjective(small_model, dc.replace(cfg, loss_weighting=weighting))
            torch.testing.assert_close(objective.loss(batch, torch.Generator().manual_seed(1)),
                                       weighted_loss(err, scale))
        scalars = objective.scalars()
        assert scalars["gram_cond"] >= 1 and scalars["gram_diag_min"] <= scalars["gram_diag_mean"]
        plain = objective.loss(batch, torch.Generator().manual_seed(1))
        small_model.config = dc.replace(small_model.config, basis_norm_reg=0.5)
        regularised = objective.loss(batch, torch.Generator().manual_seed(1))
        G = small_model.basis_increments(ex.pose, ex.control, ex.embedding).double()  # (F, M, k, 6)
        diag = (G ** 2).sum(-1).mean(-2)  # <G_i, G_i>: mean over samples, sum over outputs
    torch.testing.assert_close(regularised - plain, 0.5 * (diag - 1).pow(2).mean().float(), rtol=1e-4, atol=1e-6)


def test_bf16_training_follows_fp32_and_keeps_fp32_weights(splits, tmp_path):
    """bf16 autocast changes the matrix products of the training loss only: the training loop's first loss is
    the fp32 loss to bfloat16's precision and the saved weights stay fp32."""
    data = SamplerSplits(*splits)
    full = train(SMALL, _cfg(steps=1), data, tmp_path / "fp32", progress=False)
    half = train(SMALL, _cfg(steps=1, precision="bf16"), data, tmp_path / "bf16", progress=False)
    assert half["train_loss"] == pytest.approx(full["train_loss"], rel=3e-2)
    assert half["train_loss"] != full["train_loss"]  # the products did run in bfloat16
    a, b = load_model(tmp_path / "fp32"), load_model(tmp_path / "bf16")
    assert all(q.dtype == p.dtype == torch.float32 for p, q in zip(a.state_dict().values(), b.state_dict().values())
               if p.is_floating_point())


def test_the_bf16_gradient_of_the_va_loss_points_where_the_fp32_one_does(small_model, batch):
    from vertiadaptor.models.va.model import VAObjective

    cfg = TrainConfig(num_trajectories=6, num_examples=2, trajectory_length=10, horizon=4)
    grads = []
    for enabled in (False, True):
        small_model.zero_grad()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=enabled):
            loss = VAObjective(small_model, cfg).loss(batch, torch.Generator().manual_seed(0))
        loss.backward()
        grads.append(torch.cat([p.grad.flatten() for p in small_model.parameters() if p.grad is not None]))
    cosine = torch.nn.functional.cosine_similarity(grads[0], grads[1], dim=0)
    assert cosine > 0.99 and not torch.equal(grads[0], grads[1])
