"""Rollout-consistent adaptation (``rollout_fit.py``) and VA's per-buffer ridge, against independent oracles."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.optimize
import torch

from vertiadaptor.dataset.contract import Transitions
from vertiadaptor.errors import ConfigError
from vertiadaptor.frames import compose_body_delta
from vertiadaptor.models.adaptation.least_squares import ridge_solve
from vertiadaptor.models.adaptation.rollout_fit import RolloutWindows, first_increments, gauss_newton_alpha, linearise
from vertiadaptor.models.adaptation.settings import VAAdaptation
from vertiadaptor.models.losses import pose_error
from vertiadaptor.models.tuning_grids import RIDGE_LAMBDAS
from vertiadaptor.models.va.ceiling import rollout_mse
from vertiadaptor.models.va.model import VA, VAConfig


def _drive(M: int, seed: int = 0, E: int = 128) -> Transitions:
    """A contiguous drive of M transitions: curving, rolling and pitching, with random controls."""
    g = torch.Generator().manual_seed(seed)
    pose = torch.zeros(M + 1, 6)
    for t in range(M):
        turn = 0.05 + 0.03 * np.sin(t / 7)
        pose[t + 1] = compose_body_delta(pose[t], torch.tensor([0.2, 0.01, 0.002, 0.004 * np.cos(t / 5),
                                                                -0.003 * np.sin(t / 4), turn]))
    previous = torch.cat([pose[:1], pose[:-2]])
    return Transitions(pose[:-1], 0.3 * torch.randn(M, 2, generator=g), torch.randn(M, E, generator=g), pose[1:],
                       previous)


def _fixed_increments(k: int, seed: int = 1):
    """Increments ``(W, k, 6)`` that depend on the control and embedding only (not on the pose): the rollout
    is then exactly x_{t+1} = compose(x_t, D_t alpha) and the Jacobian of ``linearise`` is exact."""
    g = torch.Generator().manual_seed(seed)
    A = 0.05 * torch.randn(2 + 4, k * 6, generator=g, dtype=torch.float64)

    def increments(pose, control, embedding, previous=None):
        z = torch.cat([control, embedding[..., :4]], -1).to(A)
        return (torch.tanh(z) @ A + 0.1).reshape(*pose.shape[:-1], k, 6).to(pose.dtype)
    return increments


def test_jacobian_is_the_rollouts_with_frozen_increments():
    """linearise's Jacobian = autograd's of the same rollout with each step's increments held at their values."""
    torch.manual_seed(0)
    model = VA(VAConfig.preset("tiny")).double().eval()
    drive = _drive(24)
    drive = Transitions(*(t.double() for t in (drive.pose, drive.control, drive.embedding, drive.next_pose)))
    windows = RolloutWindows.of(drive, 8, False)
    alpha = 0.3 * torch.randn(model.config.k, dtype=torch.float64)
    lin = linearise(model.pose_increments, alpha, windows)
    increments = []  # D_t at the rollout with alpha

    def frozen(a: torch.Tensor) -> torch.Tensor:
        x, errs = windows.pose[:, 0], []
        for t in range(windows.control.shape[1]):
            if len(increments) <= t:
                with torch.no_grad():
                    increments.append(model.pose_increments(x, windows.control[:, t], windows.embedding[:, t]))
            x = compose_body_delta(x, torch.einsum("k,wkd->wd", a, increments[t]))
            errs.append(pose_error(x, windows.pose[:, t + 1]))
        return torch.stack(errs, 1).reshape(-1)

    frozen(alpha)
    want = torch.autograd.functional.jacobian(frozen, alpha)
    torch.testing.assert_close(lin.jacobian, want, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(lin.residual, frozen(alpha), rtol=1e-12, atol=1e-12)
    assert lin.loss == pytest.approx(float(frozen(alpha).square().mean()), rel=1e-12)


def test_levenberg_marquardt_reaches_scipys_least_squares_optimum():
    """With increments that do not depend on the pose the Jacobian is exact: a few iterations reach the
    minimum scipy's Levenberg-Marquardt finds on the same residuals."""
    k = 4
    increments = _fixed_increments(k)
    windows = RolloutWindows.of(_drive(32, E=8), 8, False)
    windows = dataclasses.replace(windows, pose=windows.pose.double())
    start = torch.zeros(k, dtype=torch.float64)
    found, info = gauss_newton_alpha(increments, start, windows, steps=20)
    oracle = scipy.optimize.least_squares(
        lambda a: linearise(increments, torch.from_numpy(a), windows).residual.numpy(), start.numpy(), method="lm",
        xtol=1e-14, ftol=1e-14, gtol=1e-14)
    assert info["mse"] == pytest.approx(float(np.mean(oracle.fun ** 2)), rel=1e-8)
    np.testing.assert_allclose(found.numpy(), oracle.x, rtol=1e-5, atol=1e-7)
    assert info["mse"] < info["start_mse"] and info["accepted"] >= 1


def test_va_rollout_steps_lower_the_buffers_rollout_mse_and_never_raise_it():
    torch.manual_seed(0)
    model = VA(VAConfig.preset("tiny")).eval()
    drive = _drive(48)
    one_step = model.adapt(drive)
    fitted = model.with_adaptation(VAAdaptation(rollout_steps=3)).adapt(drive)
    windows = RolloutWindows.of(drive, 8, False)
    queries = type("Q", (), {"pose": windows.pose, "control": windows.control, "embedding": windows.embedding,
                             "previous_pose": None, "previous_controls": None})
    before, after = (rollout_mse(model, a.alpha, queries, 8) for a in (one_step, fitted))
    info = fitted.info["rollout"]
    assert info["start_mse"] == pytest.approx(before, rel=1e-4)
    assert after == pytest.approx(info["mse"], rel=1e-4) and after <= before
    assert fitted.adapt_steps == info["rollouts"] - 1 == 3
    # velocity-aware: the windows start from the logged previous pose
    vel = VA(dataclasses.replace(VAConfig.preset("tiny"), motion_input=True,
                                 adaptation=VAAdaptation(rollout_steps=2))).eval()
    out = vel.adapt(drive)
    assert out.info["rollout"]["mse"] <= out.info["rollout"]["start_mse"]


def test_cv_rule_picks_the_lambda_and_centre_a_hand_written_cross_validation_picks():
    torch.manual_seed(0)
    config = dataclasses.replace(VAConfig.preset("tiny"), adaptation=VAAdaptation(rule="cv"))
    model = VA(config).double().eval()
    model.alpha_prior.copy_(0.2 * torch.randn(config.k, dtype=torch.float64))
    drive = _drive(50)
    drive = Transitions(*(t.double() for t in (drive.pose, drive.control, drive.embedding, drive.next_pose)))
    adapted = model.adapt(drive)
    with torch.no_grad():
        G, y = model.least_squares_terms(drive.pose, drive.control, drive.embedding, drive.next_pose)
    X = G.transpose(1, 2).numpy()  # (M, 6, k)
    Y = y.numpy()
    M = X.shape[0]
    folds = np.array_split(np.arange(M), 5)
    scored = []
    for name, centre in (("zero", np.zeros(config.k)), ("prior", model.alpha_prior.numpy())):
        for lam in RIDGE_LAMBDAS:
            err = 0.0
            for held in folds:
                train = np.setdiff1d(np.arange(M), held)
                if np.isinf(lam):
                    a = centre
                else:  # mean over samples of the sum over DoFs + lam ||a - centre||^2, as an augmented lstsq
                    r = np.sqrt(len(train) * lam)
                    A = np.concatenate([X[train].reshape(-1, config.k), r * np.eye(config.k)])
                    b = np.concatenate([Y[train].reshape(-1), r * centre])
                    a = np.linalg.lstsq(A, b, rcond=None)[0]
                err += float(((X[held] @ a - Y[held]) ** 2).sum())
            scored.append((err / M, name != "prior", -lam, name, lam))
    best = min(scored)
    *_, centre, lam = best
    assert (adapted.info["centre"], adapted.info["ridge"]) == (centre, lam)
    want = ridge_solve(G.transpose(1, 2), y[..., None],
                       (model.alpha_prior if centre == "prior" else torch.zeros(config.k, dtype=torch.float64))[:, None],
                       lam)[:, 0]
    torch.testing.assert_close(adapted.alpha, want, rtol=1e-10, atol=1e-12)


def test_per_problem_adaptation_equals_one_problem_at_a_time():
    torch.manual_seed(0)
    config = dataclasses.replace(VAConfig.preset("tiny"), adaptation=VAAdaptation(rule="cv", rollout_steps=1))
    model = VA(config).eval()
    a, b = _drive(24, seed=1), _drive(24, seed=2)
    both = Transitions(*(torch.stack([getattr(a, f), getattr(b, f)])
                         for f in ("pose", "control", "embedding", "next_pose", "previous_pose")))
    joint = model.adapt(both).alpha
    torch.testing.assert_close(joint, torch.stack([model.adapt(a).alpha, model.adapt(b).alpha]))


def test_config_refuses_bad_rollout_settings():
    for bad in ({"rollout_steps": -1}, {"rollout_steps": 1.5}, {"rollout_steps": True}, {"rollout_horizon": 0},
                {"rule": "gcv"}):
        with pytest.raises(ConfigError, match=f"adaptation.{next(iter(bad))} must be"):
            VAAdaptation(**bad)


def test_first_step_increments_are_computed_once_for_all_iterations():
    """The rollouts start at logged poses: gauss_newton_alpha evaluates the bases there once, not once a rollout,
    and linearise with them given equals linearise computing them (a VA with a command history, whose
    increments read the pose, the previous pose and the commands)."""
    torch.manual_seed(0)
    model = VA(dataclasses.replace(VAConfig.preset("tiny"), command_history=2)).eval()
    drive = _drive(30)
    previous_controls = torch.cat([torch.zeros(2, 2), drive.control])
    drive = dataclasses.replace(drive, previous_controls=torch.stack(
        [previous_controls[t:t + 2] for t in range(len(drive))]))
    windows = RolloutWindows.of(drive, 6, history=True)
    calls = []

    def counting(*args, **kwargs):
        calls.append(args[0].shape[0])
        return model.pose_increments(*args, **kwargs)

    with torch.no_grad():
        _, info = gauss_newton_alpha(counting, model.alpha_prior, windows, steps=3)
        T = windows.control.shape[1]
        assert len(calls) == 1 + info["rollouts"] * (T - 1) and info["rollouts"] == 4
        alpha = 0.3 * torch.randn(model.config.k)
        given = linearise(model.pose_increments, alpha, windows, first_increments(model.pose_increments, windows))
        computed = linearise(model.pose_increments, alpha, windows)
    assert given.loss == computed.loss and torch.equal(given.jacobian, computed.jacobian)
