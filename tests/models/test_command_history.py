"""The command history input (``ConditioningConfig.command_history``: the -hist methods) against hand-built inputs,
step-by-step loops and a linear system with a one-step command latency."""

import dataclasses

import numpy as np
import pytest
import torch

from vertiadaptor.dataset import RAW_EMBED_DIM, TrajectoryBatch
from vertiadaptor.dataset.contract import COMMAND_HISTORY, Transitions, commands_before
from vertiadaptor.dataset.sampler import DatasetSampler, EpisodeArrays, episode_window
from vertiadaptor.errors import ConfigError, InputError
from vertiadaptor.files import write_json
from vertiadaptor.frames import world_to_body_delta
from vertiadaptor.models import METHODS, VA, Baseline, MLPConfig, TrainConfig, VAConfig
from vertiadaptor.models.api import episode_transitions
from vertiadaptor.models.checkpoint import load_run, read_model_json, save_model
from vertiadaptor.models.conditioning import HISTORY_COMMANDS, ConditioningConfig
from vertiadaptor.models.normalization import NormalizerStats
from vertiadaptor.models.registry import method_of
from vertiadaptor.models.va.model import VAObjective
from vertiadaptor.report.labels import method_of as label_method
from vertiadaptor.report.labels import name as label_name


def _episode(T: int, seed: int) -> EpisodeArrays:
    rng = np.random.default_rng(seed)
    return EpisodeArrays(rng.normal(size=(T + 1, 6)), rng.normal(size=(T, 2)).astype(np.float32),
                         rng.normal(size=(T + 1, RAW_EMBED_DIM)).astype(np.float32))


def _before(control: np.ndarray, step: int, n: int) -> np.ndarray:
    """Oracle: the n commands before ``step``, zeros before the first, by a loop."""
    return np.array([control[s] if s >= 0 else np.zeros(2) for s in range(step - n, step)], np.float32)


def test_config_width_bound_and_registry():
    """Input 24 + 6 motion + 2 n; n bounded; -hist = motion + HISTORY_COMMANDS for every method, names round trip."""
    assert HISTORY_COMMANDS == 2
    assert [ConditioningConfig(motion_input=m, command_history=n).input_dim
            for m, n in ((False, 0), (True, 0), (False, 3), (True, 2))] == [24, 30, 30, 34]
    for bad in (-1, COMMAND_HISTORY + 1, 1.5, True):
        with pytest.raises(ConfigError, match="command_history"):
            ConditioningConfig(command_history=bad)
    for name in ("va", "mlp", "node", "maml"):
        plain, hist = METHODS[name].preset("tiny"), METHODS[f"{name}-hist"].preset("tiny")
        assert hist.motion_input and hist.command_history == 2
        assert dataclasses.replace(hist, motion_input=False, command_history=0) == plain
        assert (method_of(plain), method_of(hist), method_of(METHODS[f"{name}-vel"].preset("tiny"))) == \
            (name, f"{name}-hist", f"{name}-vel")
        assert hist.layer_sizes[0] == 34
        results = {"methods": {}}
        assert label_method(results, f"{name}-hist-tuned") == f"{name}-hist"
        assert label_name(results, f"{name}-hist-tuned").endswith("-hist (tuned)")
        for n in (1, 4, 10):  # n is the -hist methods' own setting, chosen on validation
            assert method_of(dataclasses.replace(hist, command_history=n)) == f"{name}-hist"
    with pytest.raises(InputError, match="not the config of a registered method"):
        method_of(VAConfig(command_history=3))  # commands without the motion: no method's
    with pytest.raises(InputError, match=r"command_history any value but 0"):
        method_of(VAConfig(command_history=3))


def test_inputs_are_the_standardised_commands_after_the_motion(stats):
    """Held inputs (B, 18 + 6 + 4) = [the 18, motion / sigma, (u_{t-2} - mean) / std, (u_{t-1} - mean) / std]."""
    cond = VAConfig(embed_hidden=4, motion_input=True, command_history=2).conditioning(stats)
    g = torch.Generator().manual_seed(0)
    pose, prev = torch.randn(5, 6, generator=g), torch.randn(5, 6, generator=g)
    u, e = torch.randn(5, 2, generator=g), torch.randn(5, RAW_EMBED_DIM, generator=g)
    commands = torch.randn(5, 2, 2, generator=g)
    _, held, _ = cond.inputs(pose, u, e, prev, commands)
    mean, std = np.array(stats.control_mean), np.array(stats.control_std)
    want = np.concatenate([cond.held_inputs(u, e).detach().numpy(),
                           world_to_body_delta(prev, pose).numpy() / np.array(stats.delta_scale),
                           (commands[:, 0].numpy() - mean) / std, (commands[:, 1].numpy() - mean) / std], 1)
    np.testing.assert_allclose(held.detach().numpy(), want, rtol=1e-5, atol=1e-6)


def test_windows_and_transitions_carry_the_commands_before_them():
    """The sampler's previous_controls (F, N, H, 2) and each transition's (M, H, 2) are the episode's control
    slices before them, zeros before its first step."""
    eps = [_episode(23, 1), _episode(17, 2)]
    sampler = object.__new__(DatasetSampler)
    sampler.split, sampler.episodes, sampler.world_keys = "train", {"w": eps}, ["w"]
    batch = sampler.sample(1, 6, 5, torch.Generator().manual_seed(3))
    assert batch.previous_controls.shape == (1, 6, COMMAND_HISTORY, 2)
    steps = batch.transitions()
    for n in range(6):
        first = batch.pose[0, n, 0].double().numpy()
        (i, start), = [(i, t) for i, ep in enumerate(eps) for t in range(len(ep.control))
                       if np.allclose(ep.pose[t], first, atol=1e-5)]
        np.testing.assert_array_equal(batch.previous_controls[0, n].numpy(),
                                      _before(eps[i].control, start, COMMAND_HISTORY))
        for t in range(5):
            np.testing.assert_array_equal(steps.previous_controls[0, n * 5 + t].numpy(),
                                          _before(eps[i].control, start + t, COMMAND_HISTORY))
    np.testing.assert_array_equal(episode_window(eps[0], 0, 4).previous_controls, np.zeros((COMMAND_HISTORY, 2)))
    np.testing.assert_array_equal(episode_window(eps[0], 3, 4).previous_controls, _before(eps[0].control, 3, 10))
    # a batch without them spends its first n transitions as the history
    bare = TrajectoryBatch(batch.pose, batch.control, batch.embedding)
    spent = bare.with_history(3)
    torch.testing.assert_close(spent.previous_controls, batch.control[:, :, :3])
    torch.testing.assert_close(spent.previous_pose, batch.pose[:, :, 2])


def _history_va(stats, n: int, motion: bool = True) -> VA:
    torch.manual_seed(4)
    return VA(VAConfig(k=3, hidden=12, embed_hidden=4, motion_input=motion, command_history=n), stats)


def test_rollout_reads_the_given_history_then_its_own_controls(stats):
    """Step j of a rollout sees [given history, controls 0 .. j-1][-n:] (oracle: step-by-step predict calls)."""
    model = _history_va(stats, 2)
    predictor = model.prior()
    g = torch.Generator().manual_seed(1)
    x0, before = torch.randn(4, 6, generator=g) * 0.1, torch.randn(4, 6, generator=g) * 0.1
    controls, codes = torch.randn(4, 5, 2, generator=g), torch.randn(4, 5, RAW_EMBED_DIM, generator=g)
    given = torch.randn(4, 3, 2, generator=g)  # longer than n: the last 2 are read
    with torch.no_grad():
        traj = predictor.rollout(x0, controls, codes, before, given)
        poses, previous = [x0], before
        for j in range(5):
            history = torch.cat([given, controls[:, :j]], 1)[:, -2:]
            poses.append(predictor.predict(poses[-1], controls[:, j], codes[:, j], previous, history))
            previous = poses[-2]
    torch.testing.assert_close(traj, torch.stack(poses, 1), rtol=0, atol=0)
    np.testing.assert_array_equal(commands_before(given, controls, 2)[:, 3].numpy(),
                                  torch.cat([given[:, -2:], controls], 1)[:, 3:5].numpy())
    with torch.no_grad():  # the history matters: other commands before the start, another rollout
        assert not torch.allclose(predictor.rollout(x0, controls, codes, before, given + 1), traj)


def test_a_missing_history_is_a_clear_error(stats):
    """A model of n = 2 refuses none or one previous command, naming the method."""
    x, u, e = torch.zeros(2, 6), torch.zeros(2, 2), torch.zeros(2, RAW_EMBED_DIM)
    for model, name in ((_history_va(stats, 2), "VA"),
                        (Baseline(MLPConfig(hidden=8, embed_hidden=4, command_history=2), stats), "mlp")):
        for commands in (None, torch.zeros(2, 1, 2)):
            with pytest.raises(ValueError, match=f"{name} reads the 2 commands"):
                model.prior().predict(x, u, e, None, commands)


def test_no_history_is_bit_identical_with_or_without_the_commands(stats, splits):
    """n = 0 ignores the commands the data carries: the same predictions, adaptation and training loss."""
    for motion in (False, True):
        model = _history_va(stats, 0, motion)
        batch = splits[0].sample(2, 4, 8, torch.Generator().manual_seed(2)).with_history()
        with_commands = dataclasses.replace(batch, previous_controls=torch.randn(2, 4, COMMAND_HISTORY, 2))
        a, b = (model.adapt(bt.transitions()) for bt in (batch, with_commands))
        torch.testing.assert_close(a.alpha, b.alpha, rtol=0, atol=0)
        q = with_commands.transitions()
        torch.testing.assert_close(a.predict(q.pose, q.control, q.embedding, q.previous_pose),
                                   a.predict(q.pose, q.control, q.embedding, q.previous_pose, q.previous_controls),
                                   rtol=0, atol=0)
        cfg = TrainConfig.preset("tiny")
        cfg = dataclasses.replace(cfg, num_trajectories=4, num_examples=2, trajectory_length=8, horizon=4)
        objective = VAObjective(model, cfg)
        losses = [objective.loss(bt, torch.Generator().manual_seed(9)) for bt in (batch, with_commands)]
        assert float(losses[0].detach()) == float(losses[1].detach())


def _linear_bases(model: VA, inputs: list[int]) -> None:
    """Make basis (d, j) of ``model`` the constant rate ``input_j`` on output d in {x, y} (ReLU pair: relu(v) -
    relu(-v) = v), so its increment G/sigma over a step is exactly input j: the span of the chosen inputs."""
    w0, b0, w1, b1 = model.basis.weights[0], model.basis.biases[0], model.basis.weights[1], model.basis.biases[1]
    with torch.no_grad():
        for p in (w0, b0, w1, b1):
            p.zero_()
        for i, (d, j) in enumerate((d, j) for d in (0, 1) for j in inputs):
            w0[i, j, 0], w0[i, j, 1] = 1.0, -1.0
            w1[i, 0, d], w1[i, 1, d] = 1.0, -1.0


def test_least_squares_recovers_a_one_step_latency_only_with_the_history():
    """Data of a linear system with one step of command latency, body delta [a speed_{t-1}, b steer_{t-1}, 0...]:
    a VA with n = 2 whose bases span the commands recovers it (error ~0, alpha = the coefficients), one with
    n = 0 (bases on the current command) cannot."""
    a, b = 0.3, -0.2
    rng = np.random.default_rng(0)
    T = 60
    control = rng.uniform(-1, 1, size=(T, 2)).astype(np.float32)
    lagged = np.vstack([np.zeros((1, 2), np.float32), control[:-1]])  # the zero command before the start
    pose = np.zeros((T + 1, 6))
    pose[1:, 0] = np.cumsum(a * lagged[:, 1])
    pose[1:, 1] = np.cumsum(b * lagged[:, 0])  # yaw stays 0: body and world frame agree
    ep = EpisodeArrays(pose, control, np.zeros((T + 1, RAW_EMBED_DIM), np.float32))
    from vertiadaptor.models.api import episode_transitions
    examples = episode_transitions(ep, 0, T)
    identity = NormalizerStats.identity(RAW_EMBED_DIM)
    errors, alphas = {}, {}
    for n, inputs in ((2, [22, 23, 24, 25, 26, 27]), (0, [22, 23])):  # steer, speed; u_{t-2}; u_{t-1}
        cfg = VAConfig(k=2 * len(inputs), hidden=2, hidden_layers=1, embed_hidden=4, use_elevation=False,
                       use_semantic=False, ridge=0.0, command_history=n)
        model = VA(cfg, identity)
        _linear_bases(model, inputs)
        adapted = model.adapt(examples)
        pred = adapted.predict(examples.pose, examples.control, examples.embedding, examples.previous_pose,
                               examples.previous_controls)
        errors[n] = float((pred - examples.next_pose).pow(2).mean().detach())
        alphas[n] = adapted.alpha
    assert errors[2] < 1e-10 and errors[0] > 1e-3
    want = torch.zeros(12)
    want[5], want[6 + 4] = a, b  # basis (x, speed_{t-1}) and (y, steer_{t-1})
    torch.testing.assert_close(alphas[2], want, rtol=0, atol=1e-4)


def test_an_old_model_json_loads_without_a_history(tmp_path, stats):
    """A va-vel model.json written before command_history existed loads as n = 0; va-hist round trips."""
    save_model(VA(VAConfig(k=2, hidden=8, embed_hidden=4, motion_input=True), stats), tmp_path / "vel")
    meta = read_model_json(tmp_path / "vel")
    del meta["model"]["command_history"]
    write_json(tmp_path / "vel" / "model.json", meta)
    run = load_run(tmp_path / "vel")
    assert run.method == "va-vel" and run.model.command_history == 0
    save_model(_history_va(stats, 2), tmp_path / "hist")
    run = load_run(tmp_path / "hist")
    assert run.method == "va-hist" and run.model.command_history == 2 and run.model.config.layer_sizes[0] == 34


def test_online_adapters_keep_the_commands_they_observed(stats):
    """OnlineAdapter's samples carry the commands observed before each, zeros at the start and after a break."""
    from vertiadaptor.models import OnlineAdapter
    model = _history_va(stats, 2)
    ep = _episode(12, 5)
    drive = episode_window(ep, 0, 12)
    adapter = OnlineAdapter(model, window=20, period=100, min_samples=20)
    for t in range(12):
        adapter.observe(torch.as_tensor(drive.pose[t]), torch.as_tensor(drive.control[t]), torch.zeros(RAW_EMBED_DIM),
                        torch.as_tensor(drive.pose[t + 1]))
    got = adapter.examples().previous_controls
    for t in range(12):
        np.testing.assert_allclose(got[t].numpy(), _before(ep.control, t, COMMAND_HISTORY), atol=1e-6)
    adapter.observe(torch.ones(6) * 9, torch.ones(2), torch.zeros(RAW_EMBED_DIM), torch.ones(6))  # a new drive
    assert float(adapter.examples().previous_controls[-1].abs().sum()) == 0.0
    assert isinstance(adapter.examples(), Transitions)


def test_adapt_windows_is_adapting_on_each_window(stats):
    """``VA.adapt_windows`` (the bases once over the drive, each window a difference of running sums) gives each
    window the coefficients ``adapt`` finds on that window's own transitions, history included; rule cv adapts
    window by window."""
    model = _history_va(stats, 2)
    ep = _episode(40, 1)
    drive = episode_transitions(ep, 0, len(ep.control))
    windows = [(0, 40), (3, 10), (5, 6), (20, 40), (3, 10)]
    fits = model.adapt_windows(drive, windows)
    for (lo, hi), fit in zip(windows, fits):
        want = model.adapt(episode_transitions(ep, lo, hi - lo)).alpha
        torch.testing.assert_close(fit.alpha, want, rtol=1e-4, atol=1e-6)
    assert not torch.allclose(fits[0].alpha, fits[1].alpha)
    cv = model.with_adaptation(dataclasses.replace(model.config.adaptation, rule="cv"))
    for (lo, hi), fit in zip(windows[:2], cv.adapt_windows(drive, windows[:2])):
        torch.testing.assert_close(fit.alpha, cv.adapt(episode_transitions(ep, lo, hi - lo)).alpha)
