"""The batched MPPI (plan/mppi.py): closed loop on the kinematic bicycle, pytorch-mppi as an oracle,
warm start, bounds, terrain lookups at predicted poses."""

import math

import numpy as np
import pytest
import torch
from pytorch_mppi import MPPI as ReferenceMPPI
from scipy.signal import lfilter

from vertiadaptor.embed.field import EmbeddingField
from vertiadaptor.errors import ConfigError, DivergedError
from vertiadaptor.frames import world_to_body_delta
from vertiadaptor.models import VA, AdaptedBicycle, DeltaPredictor, KinematicBicycle, VAConfig
from vertiadaptor.plan import MPPI, CostConfig, MPPIConfig, smooth_noise, trajectory_cost

BOUNDS = (-10.0, 20.0, -10.0, 10.0)
NO_TERRAIN = torch.zeros(1, 128)


class Recording:
    """A predictor that forwards to ``inner`` and records what it was called with."""

    adapt_steps = 0

    def __init__(self, inner, output=None):
        self.inner, self.output, self.calls = inner, output, []

    def predict(self, state, control, embedding, previous_pose=None, previous_controls=None):
        self.calls.append(dict(state=state.clone(), control=control.clone(), embedding=embedding.clone(),
                               previous_pose=previous_pose, previous_controls=previous_controls,
                               autocast=torch.is_autocast_enabled("cpu"), dtype=torch.get_autocast_dtype("cpu")))
        out = self.inner.predict(state, control, embedding, previous_pose, previous_controls)
        return out if self.output is None else self.output(out)

    def rollout(self, x0, controls, embeddings, previous_pose=None, previous_controls=None):
        self.calls.append(dict(controls=controls.clone(), embeddings=embeddings.clone(), previous_pose=previous_pose,
                               previous_controls=previous_controls))
        return self.inner.rollout(x0, controls, embeddings, previous_pose, previous_controls)


class ConstantMotion(DeltaPredictor):
    """A velocity-aware stand-in: each step repeats the previous step's body-frame motion (controls ignored)."""

    motion_input = True

    def predict_delta(self, state, control, embedding, previous):
        return world_to_body_delta(previous, state)


def drive(planner, world, pose, goal, steps, radius=0.3):
    """Closed loop: apply each action through ``world`` (a predictor); poses (N, 6) until within radius."""
    poses = [pose]
    for _ in range(steps):
        u = planner.act(poses[-1], goal)
        poses.append(world.predict(poses[-1][None], u[None], NO_TERRAIN)[0])
        if torch.linalg.vector_norm(poses[-1][:2] - goal[:2]) < radius:
            break
    return torch.stack(poses)


def test_closed_loop_on_the_bicycle_reaches_the_goal_around_an_obstacle_without_entering_it():
    bicycle = KinematicBicycle().prior()
    obstacle = (4.0, 0.0, 1.0)  # a keep-out circle on the straight line from the start to the goal
    config = MPPIConfig(samples=256, horizon=20, costs=CostConfig(obstacles=(obstacle,)))
    planner = MPPI(bicycle, None, BOUNDS, config)
    goal = torch.tensor([8.0, 0.0])
    poses = drive(planner, bicycle, torch.zeros(6), goal, steps=60)
    assert torch.linalg.vector_norm(poses[-1, :2] - goal) < 0.3, f"ended at {poses[-1, :2].tolist()}"
    clearance = torch.hypot(poses[:, 0] - obstacle[0], poses[:, 1] - obstacle[1])
    assert float(clearance.min()) > obstacle[2]
    assert float(poses[:, 1].abs().max()) > obstacle[2]  # it went around, not through
    assert len(poses) <= 61


def test_first_action_agrees_with_pytorch_mppi_on_the_same_problem_and_noise():
    K, H, sigma, lam = 256, 15, (0.5, 1.0), 10.0
    costs = CostConfig(obstacles=((2.5, 1.5, 0.7),), roll=0.0, pitch=0.0)
    config = MPPIConfig(samples=K, horizon=H, noise_sigma=sigma, temperature=lam, costs=costs)
    bicycle = KinematicBicycle().prior()
    x0 = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 0.3])
    goal = torch.tensor([5.0, 3.0])
    planner = MPPI(bicycle, None, BOUNDS, config)
    noise = planner.sample_noise()
    noise[0] = 0  # the planner's nominal sample; the reference gets the same unperturbed row

    def dynamics(state, u):
        return bicycle.predict(state, u, NO_TERRAIN.expand(len(state), 128))

    def whole_trajectory_cost(states, actions):  # (1, K, H, 6), (1, K, H, 2) -> (K,)
        poses = torch.cat([x0.expand(K, 1, 6), states[0]], 1)
        return trajectory_cost(poses, actions[0], goal, BOUNDS, costs)

    reference = ReferenceMPPI(dynamics, lambda state, u: torch.zeros(len(state)), nx=6,
                              noise_sigma=torch.diag(torch.tensor(sigma) ** 2), num_samples=K, horizon=H,
                              lambda_=lam, u_min=torch.tensor(config.control_min),
                              u_max=torch.tensor(config.control_max), U_init=torch.zeros(H, 2),
                              terminal_state_cost=whole_trajectory_cost)
    reference._sample_noise = lambda shape: noise.clone()
    expected = reference.command(x0, shift_nominal_trajectory=False)
    action = planner.act(x0, goal, noise=noise)
    assert float(torch.linalg.vector_norm(expected)) > 0.3  # a non-trivial first action
    cosine = torch.nn.functional.cosine_similarity(action, expected, dim=0)
    assert float(cosine) > 0.999
    torch.testing.assert_close(action, expected, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(planner.plan, reference.U, atol=1e-4, rtol=1e-4)


def _weighted_mean_tolerance(samples: int) -> dict:
    """assert_close bounds for a plan that is the weights-averaged sum of ``samples`` identical float32 rows:
    the sum of the normalised weights is 1 within (samples - 1) roundings, relative to the plan's size."""
    return {"rtol": samples * torch.finfo(torch.float32).eps, "atol": torch.finfo(torch.float32).tiny}


def test_without_noise_it_returns_the_warm_start():
    bicycle = KinematicBicycle().prior()
    goal = torch.tensor([6.0, 2.0])
    planner = MPPI(bicycle, None, BOUNDS, MPPIConfig(samples=64, horizon=10))
    planner.act(torch.zeros(6), goal)
    first = planner.plan.clone()
    assert float(first.abs().sum()) > 0
    action = planner.act(torch.zeros(6), goal, noise=torch.zeros(64, 10, 2))
    warm = torch.cat([first[1:], first[-1:]])  # shifted by one step, last control repeated
    torch.testing.assert_close(planner.plan, warm, **_weighted_mean_tolerance(64))
    torch.testing.assert_close(action, first[1], **_weighted_mean_tolerance(64))
    # sigma 0 in the config: the same
    still = MPPI(bicycle, None, BOUNDS, MPPIConfig(samples=64, horizon=10, noise_sigma=(0.0, 0.0)))
    torch.testing.assert_close(still.act(torch.zeros(6), goal), torch.zeros(2))  # the reset plan: zeros
    still.act(torch.zeros(6), goal, noise=planner.sample_noise())
    seeded = still.plan.clone()
    still.act(torch.zeros(6), goal)
    torch.testing.assert_close(still.plan, torch.cat([seeded[1:], seeded[-1:]]), **_weighted_mean_tolerance(64))


@pytest.mark.parametrize("elapsed", [3, 10, 25])
def test_the_warm_start_moves_on_by_the_steps_that_passed_since_the_last_plan(elapsed):
    """A realtime trial calls a slow planner every few steps: without noise the plan is the last one shifted by
    ``elapsed`` rows, its last row repeated (all rows past the horizon)."""
    bicycle = KinematicBicycle().prior()
    goal = torch.tensor([6.0, 2.0])
    planner = MPPI(bicycle, None, BOUNDS, MPPIConfig(samples=64, horizon=10))
    planner.act(torch.zeros(6), goal)
    first = planner.plan.clone()
    planner.act(torch.zeros(6), goal, noise=torch.zeros(64, 10, 2), elapsed_steps=elapsed)
    shift = min(elapsed, 10)
    warm = torch.cat([first[shift:], first[-1:].expand(shift, 2)])
    torch.testing.assert_close(planner.plan, warm, **_weighted_mean_tolerance(64))
    with pytest.raises(ValueError, match="elapsed_steps"):
        planner.act(torch.zeros(6), goal, elapsed_steps=0)


def test_the_unperturbed_nominal_is_always_a_candidate():
    bicycle = KinematicBicycle().prior()
    goal = torch.tensor([6.0, 0.0])
    planner = MPPI(bicycle, None, BOUNDS, MPPIConfig(samples=16, horizon=10, temperature=1e-3))
    planner.act(torch.zeros(6), goal)
    warm = torch.cat([planner.plan[1:], planner.plan[-1:]])
    assert float(warm[:, 1].sum()) > 2.0  # it drives towards the goal
    # every row of this noise stops the car (speed clamped to 0); row 0 is replaced by the nominal,
    # which is then the cheapest candidate and, at this temperature, the plan
    stop = torch.tensor([0.3, -10.0]).expand(16, 10, 2)
    planner.act(torch.zeros(6), goal, noise=stop)
    torch.testing.assert_close(planner.plan, warm, atol=1e-6, rtol=0)


def test_sampled_and_planned_controls_stay_inside_the_bounds():
    lo, hi = (-0.3, 0.5), (0.5, 1.5)
    recorder = Recording(KinematicBicycle().prior())
    config = MPPIConfig(samples=128, horizon=8, noise_sigma=(3.0, 5.0), control_min=lo, control_max=hi)
    planner = MPPI(recorder, None, BOUNDS, config)
    for _ in range(3):
        action = planner.act(torch.zeros(6), torch.tensor([15.0, -5.0]))
        for c, (a, b) in enumerate(zip(lo, hi)):
            assert a <= float(action[c]) <= b
            assert float(planner.plan[:, c].min()) >= a and float(planner.plan[:, c].max()) <= b
    sampled = torch.cat([call["controls"].reshape(-1, 2) for call in recorder.calls])
    for c, (a, b) in enumerate(zip(lo, hi)):  # the huge noise is clamped: both bounds are reached exactly
        assert float(sampled[:, c].min()) == pytest.approx(a) and float(sampled[:, c].max()) == pytest.approx(b)


def test_terrain_codes_are_looked_up_at_the_predicted_poses():
    def terrain(poses):  # (..., 6) -> (..., 128): depends on x, y and yaw
        return torch.cat([poses[..., [0, 1, 5]], torch.ones(*poses.shape[:-1], 125)], -1)

    recorder = Recording(KinematicBicycle().prior())
    planner = MPPI(recorder, terrain, BOUNDS, MPPIConfig(samples=32, horizon=6))
    x0 = torch.tensor([1.0, 2.0, 0.0, 0.0, 0.0, 0.5])
    planner.act(x0, torch.tensor([5.0, 5.0]))
    assert len(recorder.calls) == 6  # the candidates only: the plan's own path waits until it is read
    planner.rollouts  # noqa: B018 -- reading it rolls the plan out
    sampled, nominal = recorder.calls[:6], recorder.calls[6:]
    assert len(nominal) == 6 and all(call["state"].shape == (32, 6) for call in sampled)
    for t, call in enumerate(sampled):
        torch.testing.assert_close(call["embedding"], terrain(call["state"]))
        if t:  # the pose a step starts from is the previous step's prediction
            previous = sampled[t - 1]
            torch.testing.assert_close(call["state"], recorder.inner.predict(previous["state"], previous["control"],
                                                                             previous["embedding"]))
    # the reported path is the optimised plan rolled out with codes at its own poses
    pose, path = x0, [x0]
    for t in range(6):
        pose = recorder.inner.predict(pose[None], planner.plan[t][None], terrain(pose[None]))[0]
        path.append(pose)
    torch.testing.assert_close(planner.rollouts, torch.stack(path))
    assert planner.last_cost == pytest.approx(float(trajectory_cost(
        planner.rollouts[None], planner.plan[None], torch.tensor([5.0, 5.0]), BOUNDS, planner.config.costs)[0]))


def test_the_planner_rolls_out_through_the_apis_rollout(monkeypatch):
    """One rollout path: the planner's candidates and ``models.api.rollout`` are the same function
    (``models.metrics.lookup_rollout``); every call the planner makes goes through it, and the reported path is
    what ``api.rollout`` gives for the plan."""
    from vertiadaptor.models import api, metrics
    from vertiadaptor.plan import mppi as mppi_module

    assert mppi_module.lookup_rollout is metrics.lookup_rollout is api.lookup_rollout
    calls = []

    def counting(*args, **kwargs):
        calls.append(args[1].shape)
        return metrics.lookup_rollout(*args, **kwargs)

    monkeypatch.setattr(mppi_module, "lookup_rollout", counting)

    def terrain(poses):
        return torch.cat([poses[..., [0, 1, 5]], torch.ones(*poses.shape[:-1], 125)], -1)

    bicycle = KinematicBicycle().prior()
    planner = MPPI(bicycle, terrain, BOUNDS, MPPIConfig(samples=16, horizon=5))
    x0 = torch.tensor([1.0, 2.0, 0.0, 0.0, 0.0, 0.5])
    planner.act(x0, torch.tensor([5.0, 5.0]))
    assert calls == [(16, 6)]  # the candidates; the plan's reported path is rolled out when it is read
    torch.testing.assert_close(planner.rollouts, api.rollout(bicycle, x0, planner.plan[None], terrain)[0])
    assert calls == [(16, 6), (1, 6)]


@pytest.mark.parametrize("with_terrain", [False, True])
def test_velocity_aware_predictors_get_the_previous_pose_and_then_their_own_predictions(with_terrain):
    terrain = (lambda p: torch.zeros(*p.shape[:-1], 128)) if with_terrain else None
    planner = MPPI(ConstantMotion(), terrain, BOUNDS, MPPIConfig(samples=8, horizon=5))
    x0 = torch.tensor([1.0, 2.0, 0.1, 0.0, 0.0, 0.5])
    previous = x0 - torch.tensor([0.2 * math.cos(0.5), 0.2 * math.sin(0.5), 0.01, 0.0, 0.0, 0.0])
    planner.act(x0, torch.tensor([5.0, 5.0]), previous_pose=previous)
    steps = torch.arange(6.0)[:, None]
    expected = x0 + steps * (x0 - previous)  # constant motion: 0.2 m a step along the heading, 1 cm up
    torch.testing.assert_close(planner.rollouts, expected)
    planner.act(x0, torch.tensor([5.0, 5.0]))  # no previous pose: at rest
    torch.testing.assert_close(planner.rollouts, x0.expand(6, 6))


class LatentSpeed(DeltaPredictor):
    """A command-history stand-in: each step moves forward by the speed commanded one step earlier."""

    command_history = 2

    def predict_delta(self, state, control, embedding, previous_controls=None):
        if previous_controls is None or previous_controls.shape[-2] < 2:
            raise ValueError("LatentSpeed reads 2 commands")
        delta = torch.zeros_like(state)
        delta[..., 0] = 0.1 * previous_controls[..., -1, 1]
        return delta


@pytest.mark.parametrize("with_terrain", [False, True])
def test_history_predictors_get_the_given_commands_and_then_the_candidates_own(with_terrain):
    """Step t of every candidate sees [previous_controls, v_0 .. v_{t-1}][-2:] (oracle: the one-step-late speed
    summed by hand); no previous controls: zeros."""
    terrain = (lambda p: torch.zeros(*p.shape[:-1], 128)) if with_terrain else None
    planner = MPPI(LatentSpeed(), terrain, BOUNDS, MPPIConfig(samples=8, horizon=5))
    x0 = torch.zeros(6)
    given = torch.tensor([[0.0, 0.7], [0.0, 1.3]])
    planner.act(x0, torch.tensor([5.0, 0.0]), noise=torch.zeros(8, 5, 2), previous_controls=given)
    speeds = torch.cat([given[-1:, 1], planner.plan[:-1, 1]])  # the speed applied before each step
    torch.testing.assert_close(planner.rollouts[1:, 0], torch.cumsum(0.1 * speeds, 0))
    planner.reset()
    planner.act(x0, torch.tensor([5.0, 0.0]), noise=torch.zeros(8, 5, 2))
    assert float(planner.rollouts[1, 0]) == 0.0


def test_va_on_an_embedding_field_plans_with_the_codes_of_the_field_and_bf16_stays_close():
    torch.manual_seed(0)
    va = VA(VAConfig.preset("tiny")).eval()
    predictor = va.prior()
    codes = torch.randn(11, 11, 8, 128)
    field = EmbeddingField(codes, -5.0, -5.0, 1.0)
    x0 = torch.tensor([0.5, -0.5, 0.0, 0.05, -0.02, 1.0])
    goal = torch.tensor([3.0, 3.0])
    runs = {}
    for precision in ("fp32", "bf16"):
        planner = MPPI(predictor, field, BOUNDS, MPPIConfig(samples=16, horizon=5, precision=precision))
        planner.act(x0, goal, noise=torch.zeros(16, 5, 2))
        runs[precision] = planner
    # oracle: the predictor stepped by hand, codes at each predicted pose
    pose, path = x0[None], [x0[None]]
    with torch.no_grad():
        for t in range(5):
            pose = predictor.predict(pose, runs["fp32"].plan[t][None], field(pose))
            path.append(pose)
    torch.testing.assert_close(runs["fp32"].rollouts, torch.cat(path), atol=1e-5, rtol=1e-5)
    assert runs["bf16"].rollouts.dtype == torch.float32
    moved = (runs["fp32"].rollouts[-1, :2] - x0[:2]).norm()
    gap = float((runs["bf16"].rollouts - runs["fp32"].rollouts).abs().max())
    assert 0 < gap < 0.05 * max(float(moved), 0.1)  # bf16 really ran, and stays within 5 % of the distance moved


def test_bf16_autocast_is_on_only_when_asked_and_poses_stay_float32():
    for precision in ("fp32", "bf16"):
        recorder = Recording(KinematicBicycle().prior(), output=lambda p: p.to(torch.bfloat16))
        planner = MPPI(recorder, lambda p: torch.zeros(*p.shape[:-1], 128), BOUNDS,
                       MPPIConfig(samples=8, horizon=3, precision=precision))
        planner.act(torch.zeros(6), torch.tensor([3.0, 0.0]))
        assert all(call["autocast"] == (precision == "bf16") for call in recorder.calls)
        assert all(call["dtype"] == torch.bfloat16 for call in recorder.calls if precision == "bf16")
        assert all(call["state"].dtype == torch.float32 for call in recorder.calls)


def test_auto_precision_is_resolved_once_on_the_planners_device(cpu_bf16):
    """auto is fp32 on a CPU without bf16 hardware and bf16 on one with it, decided when the planner is built."""
    for fast, want in ((False, "fp32"), (True, "bf16")):
        cpu_bf16(fast)
        recorder = Recording(KinematicBicycle().prior())
        planner = MPPI(recorder, lambda p: torch.zeros(*p.shape[:-1], 128), BOUNDS,
                       MPPIConfig(samples=8, horizon=3, precision="auto"))
        assert planner.precision == want and planner.config.precision == "auto"
        cpu_bf16(not fast)
        planner.act(torch.zeros(6), torch.tensor([3.0, 0.0]))
        assert recorder.calls and all(call["autocast"] == (want == "bf16") for call in recorder.calls)


def test_set_predictor_swaps_the_model_and_keeps_the_warm_start():
    bicycle = KinematicBicycle()
    planner = MPPI(bicycle.prior(), None, BOUNDS, MPPIConfig(samples=32, horizon=8))
    goal = torch.tensor([6.0, 0.0])
    planner.act(torch.zeros(6), goal)
    first = planner.plan.clone()
    slow = bicycle.prior()
    slow.speed_gain = torch.tensor(0.5, dtype=torch.float64)  # half the speed for the same command
    planner.set_predictor(slow)
    planner.act(torch.zeros(6), goal, noise=torch.zeros(32, 8, 2))
    torch.testing.assert_close(planner.plan, torch.cat([first[1:], first[-1:]]), **_weighted_mean_tolerance(32))
    expected = slow.rollout(torch.zeros(1, 6), planner.plan[None], torch.zeros(1, 8, 128))[0]
    torch.testing.assert_close(planner.rollouts, expected)
    halved = planner.plan * torch.tensor([1.0, 0.5])  # the nominal bicycle with half the speed commands
    oracle = bicycle.prior().rollout(torch.zeros(1, 6), halved[None], torch.zeros(1, 8, 128))[0]
    torch.testing.assert_close(planner.rollouts, oracle)
    assert float(planner.rollouts[-1, 0]) > 0.1


def test_reset_restarts_the_noise_stream_and_forgets_the_warm_start():
    bicycle = KinematicBicycle().prior()
    goal = torch.tensor([6.0, 3.0])
    planner = MPPI(bicycle, None, BOUNDS, MPPIConfig(samples=32, horizon=8, seed=3))
    first = [planner.act(torch.zeros(6), goal) for _ in range(3)]
    planner.reset()
    torch.testing.assert_close(planner.plan, torch.zeros(8, 2))
    again = [planner.act(torch.zeros(6), goal) for _ in range(3)]
    torch.testing.assert_close(torch.stack(first), torch.stack(again), atol=0, rtol=0)


def test_smoothed_noise_is_an_ar1_filter_with_unit_variance():
    g = torch.Generator().manual_seed(0)
    white = torch.randn(4000, 12, 2, generator=g, dtype=torch.float64)
    s = 0.8
    smooth = smooth_noise(white, s)
    # oracle: scipy's IIR filter y_t = s y_{t-1} + sqrt(1 - s^2) x_t, started at y_0 = x_0
    x = white.numpy()
    rest = lfilter([math.sqrt(1 - s * s)], [1.0, -s], x[:, 1:], axis=1, zi=s * x[:, :1])[0]
    np.testing.assert_allclose(smooth.numpy(), np.concatenate([x[:, :1], rest], 1), atol=1e-12)
    assert float(smooth.std(dim=0).max()) < 1.05 and float(smooth.std(dim=0).min()) > 0.95
    lag1 = (smooth[:, 1:] * smooth[:, :-1]).mean()
    assert float(lag1) == pytest.approx(s, abs=0.03)
    assert smooth_noise(white, 0.0) is white


def test_sampled_noise_has_the_configured_sigma_per_channel():
    planner = MPPI(KinematicBicycle().prior(), None, BOUNDS, MPPIConfig(samples=512, horizon=20,
                                                                         noise_sigma=(0.2, 1.5), smoothing=0.5))
    std = planner.sample_noise().reshape(-1, 2).std(dim=0)
    torch.testing.assert_close(std, torch.tensor([0.2, 1.5]), rtol=0.05, atol=0)


def test_a_diverged_predictor_is_reported():
    nan = Recording(KinematicBicycle().prior(), output=lambda p: torch.full_like(p, math.nan))
    planner = MPPI(nan, lambda p: torch.zeros(*p.shape[:-1], 128), BOUNDS, MPPIConfig(samples=8, horizon=3))
    with pytest.raises(DivergedError):
        planner.act(torch.zeros(6), torch.tensor([3.0, 0.0]))


@pytest.mark.parametrize("bad", [dict(samples=0), dict(horizon=0), dict(noise_sigma=(-0.1, 1.0)),
                                 dict(temperature=0.0), dict(control_min=(0.5, 0.0), control_max=(0.4, 3.0)),
                                 dict(smoothing=1.0)])
def test_invalid_planner_configs_are_refused(bad):
    with pytest.raises(ConfigError):
        MPPIConfig(**bad)


def test_invalid_bounds_are_refused():
    with pytest.raises(ConfigError):
        MPPI(KinematicBicycle().prior(), None, (0.0, -1.0, 0.0, 1.0))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_on_cuda_a_planning_step_matches_the_cpu():
    """The same VA, field, noise and start on the GPU: the same plan and predicted path (fp32 rounding)."""
    torch.manual_seed(0)
    va = VA(VAConfig.preset("tiny")).eval()
    codes = torch.randn(11, 11, 8, 128)
    x0, goal, noise = torch.tensor([0.5, -0.5, 0.0, 0.05, -0.02, 1.0]), torch.tensor([3.0, 3.0]), torch.randn(16, 5, 2)
    planned = {}
    for device in ("cpu", "cuda"):
        field = EmbeddingField(codes.to(device), -5.0, -5.0, 1.0)
        planner = MPPI(va.to(device).prior(), field, BOUNDS, MPPIConfig(samples=16, horizon=5), device)
        u = planner.act(x0, goal, noise=noise.to(device))
        assert u.device.type == "cpu"
        planned[device] = (planner.plan.cpu(), planner.rollouts.cpu())
    for cpu, gpu in zip(planned["cpu"], planned["cuda"]):
        torch.testing.assert_close(gpu, cpu, atol=1e-4, rtol=1e-4)


def test_the_plans_path_is_the_one_of_the_step_that_planned_it():
    """``rollouts`` and ``last_cost`` read after the predictor changed (RLS hands a new one every step) are still
    those of the step's own predictor, start, goal and previous control: equal to reading them at once."""
    x0, goal = torch.tensor([1.0, 2.0, 0.0, 0.0, 0.0, 0.5]), torch.tensor([5.0, 5.0])
    eager, lazy = (MPPI(KinematicBicycle().prior(), None, BOUNDS, MPPIConfig(samples=16, horizon=5)) for _ in "ab")
    for planner in (eager, lazy):
        planner.act(x0, goal)
    expected = eager.rollouts.clone(), eager.last_cost
    prior = KinematicBicycle().prior()
    lazy.set_predictor(AdaptedBicycle(prior.model, 2.0 * prior.speed_gain, prior.steer_gain, prior.tau_s))
    assert torch.equal(lazy.rollouts, expected[0]) and lazy.last_cost == expected[1]
    lazy.act(x0, goal, elapsed_steps=1)  # the next step plans with the new predictor
    assert not torch.allclose(lazy.rollouts, expected[0])
