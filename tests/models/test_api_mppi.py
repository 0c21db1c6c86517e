"""The planner path of the Python API: ``api.MPPIDynamics`` driven by pytorch_mppi against the project's rollouts,
in closed loop on the bicycle, and ``api.terrain_field`` against exact encodings."""

import json
import runpy
import sys
from pathlib import Path

import pytest
import torch
from pytorch_mppi import MPPI as ReferenceMPPI

from vertiadaptor.control import SPEED_RANGE_MPS
from vertiadaptor.dataset import RAW_EMBED_DIM
from vertiadaptor.dataset.contract import COMMAND_HISTORY
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.embed.field import EmbeddingField, FieldConfig
from vertiadaptor.models import VA, KinematicBicycle, VAConfig, api

pytestmark = pytest.mark.usefixtures("one_thread")
EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "plan_with_pytorch_mppi.py"
U_MIN, U_MAX = torch.tensor([-1.0, SPEED_RANGE_MPS[0]]), torch.tensor([1.0, SPEED_RANGE_MPS[1]])


def _va(stats, motion: bool, commands: int):
    torch.manual_seed(4)
    return VA(VAConfig(k=3, hidden=12, embed_hidden=4, motion_input=motion, command_history=commands), stats).prior()


def _field() -> EmbeddingField:
    """Random codes on a 1 m x 8-heading lattice over [-4, 8] x [-6, 6] m."""
    codes = torch.randn(13, 13, 8, RAW_EMBED_DIM, generator=torch.Generator().manual_seed(2))
    return EmbeddingField(codes, -4.0, -6.0, 1.0)


def _sampled(dynamics, start, K=24, H=7):
    """One pytorch_mppi planning step from ``start``: its sampled actions (K, H, 2) and states (K, H, nx)."""
    reference = ReferenceMPPI(dynamics, lambda state, u: torch.zeros(len(state)), nx=dynamics.nx,
                              noise_sigma=torch.diag(torch.tensor([0.5, 1.0]) ** 2), num_samples=K, horizon=H,
                              u_min=U_MIN, u_max=U_MAX, U_init=torch.full((H, 2), 0.8),
                              terminal_state_cost=lambda states, actions: torch.zeros(states.shape[1]))
    reference.command(start, shift_nominal_trajectory=False)
    return reference.perturbed_action, reference.states[0]


@pytest.mark.parametrize("config", ["bicycle", "va", "va-vel", "va-hist"])
def test_pytorch_mppi_through_the_adapter_predicts_the_projects_rollout(config, stats):
    """Every sampled state is the rollout's pose at that step (codes from the field at the predicted poses), the
    pose before it and the last n commands (the given ones, then the sample's own actions)."""
    predictor = KinematicBicycle().prior() if config == "bicycle" else \
        _va(stats, config != "va", 2 if config == "va-hist" else 0)
    terrain = None if config == "bicycle" else _field()
    dynamics = api.MPPIDynamics(predictor, terrain)
    n = dynamics.commands
    assert dynamics.nx == {"bicycle": 6, "va": 6, "va-vel": 12, "va-hist": 12 + 2 * n}[config]
    g = torch.Generator().manual_seed(5)
    pose = torch.tensor([0.5, -0.3, 0.1, 0.02, -0.03, 0.4])
    before = pose - torch.tensor([0.2, 0.05, 0.0, 0.0, 0.0, 0.03])
    given = torch.rand(COMMAND_HISTORY, 2, generator=g)
    torch.manual_seed(0)  # pytorch_mppi's noise
    actions, states = _sampled(dynamics, dynamics.state(pose, before, given))
    K, H = actions.shape[:2]

    if terrain is None:
        expected = predictor.rollout(pose.expand(K, 6), actions, torch.zeros(K, H, RAW_EMBED_DIM))
    else:
        expected = api.rollout(predictor, pose, actions, terrain, before, previous_controls=given)
    torch.testing.assert_close(dynamics.pose(states), expected[:, 1:], rtol=1e-5, atol=1e-5)
    assert float((expected[:, -1, :2] - pose[:2]).norm(dim=-1).min()) > 0.01  # every sample moved
    if terrain is not None:  # the codes looked up matter
        assert not torch.allclose(api.rollout(predictor, pose, actions, None, before, previous_controls=given),
                                  expected, atol=1e-4)
    if dynamics.motion:
        torch.testing.assert_close(dynamics.previous_pose(states), expected[:, :-1], rtol=1e-5, atol=1e-5)
        at_rest = api.rollout(predictor, pose, actions, terrain, None, previous_controls=given)
        assert not torch.allclose(at_rest, expected, atol=1e-4)  # the carried previous pose matters
    if n:
        applied = torch.cat([given.expand(K, -1, -1), actions], 1)  # (K, 8 + H, 2)
        for t in range(H):
            torch.testing.assert_close(dynamics.previous_controls(states[:, t]),
                                       applied[:, COMMAND_HISTORY + t + 1 - n:COMMAND_HISTORY + t + 1])
        other = api.rollout(predictor, pose, actions, terrain, before, previous_controls=given + 0.5)
        assert not torch.allclose(other, expected, atol=1e-4)  # the carried commands matter


def test_the_state_helpers_lay_out_pose_previous_pose_and_the_last_commands(stats):
    """state() then pose(), previous_pose(), previous_controls() give back what went in (the last n commands);
    None: at rest under zero commands; a state's dtype and device are kept by a step."""
    dynamics = api.MPPIDynamics(_va(stats, True, 2))
    pose, before = torch.arange(6.0), -torch.arange(6.0)
    commands = torch.arange(10.0).reshape(5, 2)
    state = dynamics.state(pose, before, commands)
    assert state.tolist() == [*range(6), *(-torch.arange(6.0)).tolist(), 6.0, 7.0, 8.0, 9.0]
    assert dynamics.pose(state).tolist() == pose.tolist() and dynamics.previous_pose(state).tolist() == before.tolist()
    assert dynamics.previous_controls(state).tolist() == [[6.0, 7.0], [8.0, 9.0]]
    rest = dynamics.state(pose.expand(3, 6))
    assert rest.shape == (3, 16) and torch.equal(rest[:, 6:12], rest[:, :6]) and not rest[:, 12:].any()
    step = dynamics(rest.double(), torch.zeros(3, 2, dtype=torch.float64))
    assert step.dtype == torch.float64 and step.shape == (3, 16)
    with pytest.raises(ValueError, match="m >= 2"):
        dynamics.state(pose, before, commands[:1])
    with pytest.raises(ValueError, match=r"state \(\.\.\., 16\)"):
        dynamics(torch.zeros(3, 12), torch.zeros(3, 2))
    assert api.MPPIDynamics(KinematicBicycle().prior()).state(pose).tolist() == pose.tolist()


def test_closed_loop_pytorch_mppi_with_the_adapter_drives_the_bicycle_to_the_goal():
    """pytorch_mppi over the adapter, each action applied to the bicycle (the world): the distance to the goal
    shrinks from 5.4 m to within 0.5 m."""
    bicycle = KinematicBicycle().prior()
    dynamics = api.MPPIDynamics(bicycle)
    goal = torch.tensor([5.0, 2.0])

    def running_cost(state, action):  # (K, nx), (K, 2) -> (K,)
        return torch.linalg.vector_norm(dynamics.pose(state)[:, :2] - goal, dim=-1)

    torch.manual_seed(0)
    planner = ReferenceMPPI(dynamics, running_cost, nx=dynamics.nx, noise_sigma=torch.diag(torch.tensor([0.3, 0.6])),
                            num_samples=128, horizon=15, lambda_=0.5, u_min=U_MIN, u_max=U_MAX,
                            U_init=torch.zeros(15, 2))
    pose, distances = torch.zeros(6), []
    for _ in range(40):
        action = planner.command(dynamics.state(pose))
        pose = bicycle.predict(pose[None], action[None], torch.zeros(1, RAW_EMBED_DIM))[0]
        distances.append(float(torch.linalg.vector_norm(pose[:2] - goal)))
    start = float(torch.linalg.vector_norm(goal))
    assert distances[9] < start - 1.0 and distances[19] < distances[9]
    assert min(distances) < 0.5, f"closest {min(distances):.2f} m"


def test_the_adapter_takes_auto_and_its_bf16_steps_follow_the_fp32_ones(stats, cpu_bf16):
    """auto is fp32 on a CPU without bf16 hardware (the fp32 steps exactly) and bf16 on one with it; a bf16
    step's pose is the fp32 step's (the oracle) to within 5 % of the distance the step moves."""
    predictor, field = _va(stats, True, 2), _field()
    fp32 = api.MPPIDynamics(predictor, field)
    g = torch.Generator().manual_seed(6)
    poses = torch.cat([torch.rand(32, 2, generator=g) * 4, torch.zeros(32, 3), torch.rand(32, 1, generator=g)], 1)
    state = fp32.state(poses, poses - 0.05, torch.rand(32, COMMAND_HISTORY, 2, generator=g))
    action = torch.stack([torch.rand(32, generator=g) * 2 - 1, torch.rand(32, generator=g) * 2 + 0.5], 1)
    want = fp32(state, action)
    cpu_bf16(False)
    slow = api.MPPIDynamics(predictor, field, precision="auto")
    assert (fp32.precision, slow.precision) == ("fp32", "fp32") and torch.equal(slow(state, action), want)
    cpu_bf16(True)
    fast = api.MPPIDynamics(predictor, field, precision="auto")
    got = fast(state, action)
    assert fast.precision == "bf16" and got.dtype == torch.float32
    assert torch.equal(got, api.MPPIDynamics(predictor, field, precision="bf16")(state, action))
    assert torch.equal(got[:, 6:], want[:, 6:])  # the previous pose and the commands are carried, not computed
    moved = (want[:, :2] - state[:, :2]).norm(dim=-1).min()
    gap = (got[:, :6] - want[:, :6]).abs().max()
    assert 0 < gap < 0.05 * moved, (float(gap), float(moved))


def test_the_field_returns_the_exact_codes_at_its_lattice(tiny_runs):
    """At its lattice poses the run's field gives terrain_codes' exact encodings; a run without terrain gets None."""
    run = api.load(tiny_runs / "va")
    store = DatasetStore(tiny_runs / "data.zarr")
    world = store.world(store.episode(sorted(store.episode_attrs())[0]).attrs["world"])
    config = FieldConfig(spacing_m=2.0, yaw_bins=4, region=(-3.0, 1.0, -2.0, 2.0))
    field = api.terrain_field(run, world, config)
    lattice = torch.as_tensor(EmbeddingField.lattice_poses(world, config), dtype=torch.float32)
    assert field.codes.shape == (3, 3, 4, RAW_EMBED_DIM) and len(lattice) == 36
    torch.testing.assert_close(field(lattice), api.terrain_codes(run, world)(lattice), rtol=1e-5, atol=1e-5)
    run.meta["data"] = {**run.meta["data"], "embeddings": None}
    assert api.terrain_field(run, world, config) is None


def test_the_planner_example_plans_from_the_window_end_within_the_bounds(tiny_runs, capsys, monkeypatch):
    """The example's poses are the run's rollout of its actions from the pose the adaptation window ends at."""
    data = tiny_runs / "data.zarr"
    episode = sorted(DatasetStore(data).episode_attrs())[0]
    monkeypatch.setattr(sys, "argv", [str(EXAMPLE), "--run", str(tiny_runs / "va"), "--data", str(data),
                                      "--episode", episode, "--seconds", "2", "--samples", "16", "--horizon", "5",
                                      "--steps", "3", "--spacing-m", "2", "--yaw-bins", "4", "--margin-m", "2"])
    runpy.run_path(str(EXAMPLE), run_name="__main__")
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (result["method"], result["nx"], len(result["poses"]), len(result["actions"])) == ("va", 6, 4, 3)
    store = DatasetStore(data)
    start = torch.as_tensor(store.episode(episode).pose[20], dtype=torch.float32)
    torch.testing.assert_close(torch.tensor(result["poses"][0]), start)
    actions = torch.tensor(result["actions"])
    assert bool(((actions >= U_MIN) & (actions <= U_MAX)).all()) and result["field"]["poses"] > 0
    run = api.load(tiny_runs / "va")
    predictor, _ = api.adapt_episode(run, data, episode, seconds=2.0)
    world = store.world(store.episode(episode).attrs["world"])
    region = tuple(float(v) for v in result["field"]["region"])
    field = api.terrain_field(run, world, FieldConfig(2.0, 4, region))
    expected = api.rollout(predictor, start, actions[None], field)[0]
    torch.testing.assert_close(torch.tensor(result["poses"]), expected, rtol=1e-5, atol=1e-5)
