"""RecoveringPlanner (plan/recovery.py) on scripted pose sequences: when it takes over and what it commands."""

import math

import pytest
import torch

from vertiadaptor.control import SPEED_RANGE_MPS
from vertiadaptor.errors import ConfigError
from vertiadaptor.plan import RecoveringPlanner, RecoveryConfig

GOAL = torch.tensor([20.0, 0.0])


class Scripted:
    """A planner stand-in: returns ``command`` and records every call."""

    def __init__(self, command=(0.3, 1.0)):
        self.command = torch.tensor(command)
        self.acts, self.resets, self.predictors = [], 0, []

    def reset(self):
        self.resets += 1

    def set_predictor(self, predictor):
        self.predictors.append(predictor)

    def act(self, pose, goal, previous_pose=None, **options):
        self.acts.append((pose.clone(), previous_pose, options))
        return self.command.clone()


def pose_at(x, y=0.0):
    return torch.tensor([x, y, 0.0, 0.0, 0.0, 0.0])


def drive(recovering, xs):
    """Commands (N, 2) for the poses at x = xs (one call a control step) and whether the planner gave each."""
    out, by_planner = [], []
    for x in xs:
        before = len(recovering.planner.acts)
        out.append(recovering.act(pose_at(x), GOAL))
        by_planner.append(len(recovering.planner.acts) > before)
    return torch.stack(out), by_planner


def test_a_car_that_stands_still_while_commanded_forward_turns_away_then_replans():
    planner = Scripted((0.3, 1.0))
    recovering = RecoveringPlanner(planner)  # 2 s window (20 steps), 0.25 m, 1.5 s manoeuvre (15 steps)
    assert planner.resets == 1
    commands, by_planner = drive(recovering, [3.0] * 60)
    # calls 0-19 fill the window (poses 0..19, 20 commands); call 20 sees 21 poses 0 m apart: stuck
    assert by_planner[:20] == [True] * 20 and by_planner[20:35] == [False] * 15
    assert torch.equal(commands[20:35], torch.tensor([[-1.0, 3.0]] * 15))  # opposite lock, full speed
    # call 35 hands back: the planner is reset (its warm start) and acts; the windows start again there
    assert planner.resets == 2 and by_planner[35:55] == [True] * 20
    assert by_planner[55] is False and recovering.recoveries == 2
    assert torch.equal(commands[:20], torch.tensor([[0.3, 1.0]] * 20))


def test_progress_at_the_threshold_decides():
    # 20 steps of d m: 0.0126 m a step is 0.252 m in 2 s (enough), 0.0124 is 0.248 m (stuck at call 20)
    for step_m, stuck in ((0.0126, False), (0.0124, True)):
        recovering = RecoveringPlanner(Scripted())
        _, by_planner = drive(recovering, [step_m * t for t in range(40)])
        first_taken = by_planner.index(False) if False in by_planner else None
        assert first_taken == (20 if stuck else None)


def test_the_displacement_counts_not_the_path_length():
    # 0.2 m back and forth every step: 4 m of path in 2 s, but back where it started
    recovering = RecoveringPlanner(Scripted())
    _, by_planner = drive(recovering, [0.2 * (t % 2) for t in range(21)])
    assert by_planner[20] is False


def test_a_car_told_to_wait_is_not_stuck():
    # mean command 0.1 m/s < 0.2 m/s: standing still is what it was told
    recovering = RecoveringPlanner(Scripted((0.0, 0.1)))
    _, by_planner = drive(recovering, [3.0] * 40)
    assert all(by_planner) and recovering.recoveries == 0
    # a moving car never triggers
    recovering = RecoveringPlanner(Scripted((0.0, 2.0)))
    _, by_planner = drive(recovering, [0.2 * t for t in range(60)])
    assert all(by_planner)


@pytest.mark.parametrize("last_steer, turn", [(-0.4, 0.6), (0.0, 0.6), (0.9, -0.6)])
def test_the_manoeuvre_steers_opposite_to_the_last_command(last_steer, turn):
    config = RecoveryConfig(window_s=0.5, min_progress_m=0.1, manoeuvre_s=0.3, steer=0.6, speed_mps=2.0)
    recovering = RecoveringPlanner(Scripted((last_steer, 1.0)), config)
    commands, by_planner = drive(recovering, [1.0] * 10)
    assert by_planner == [True] * 5 + [False] * 3 + [True] * 2
    assert torch.equal(commands[5:8], torch.tensor([[turn, 2.0]] * 3))


def test_reset_forgets_the_window_and_a_manoeuvre_in_progress():
    planner = Scripted()
    recovering = RecoveringPlanner(planner)
    drive(recovering, [3.0] * 22)  # stuck at call 20, manoeuvring
    recovering.reset()
    assert planner.resets == 2 and recovering.recoveries == 0
    _, by_planner = drive(recovering, [3.0] * 21)
    assert by_planner == [True] * 20 + [False]


def test_the_planner_gets_the_arguments_and_the_predictor():
    planner = Scripted()
    recovering = RecoveringPlanner(planner)
    before = pose_at(0.5)
    recovering.act(pose_at(1.0), GOAL, previous_pose=before, history="h")
    pose, previous, options = planner.acts[0]
    assert torch.equal(pose, pose_at(1.0)) and previous is before and options == {"history": "h", "elapsed_steps": 1}
    recovering.set_predictor("model")
    assert planner.predictors == ["model"]


def test_a_slow_planner_called_every_few_steps_is_judged_over_the_same_seconds():
    """Called every 4 control steps (a realtime trial whose plans take 4 periods): the 20-step window is 5
    calls, the 15-step manoeuvre ends on the 4th call after it starts (16 steps), and plan shows it."""
    planner = Scripted((0.3, 1.0))
    planner.plan = torch.tensor([[0.3, 1.0]] * 10)
    recovering = RecoveringPlanner(planner)
    by_planner = []
    for call in range(12):
        before = len(planner.acts)
        recovering.act(pose_at(3.0), GOAL, elapsed_steps=4)
        by_planner.append(len(planner.acts) > before)
        if call == 5:  # the manoeuvre started at this call, at t = 24: 15 steps of it left
            assert torch.equal(recovering.plan, torch.tensor([[-1.0, 3.0]] * 15))
    # t = 4, 8, ..., 20: 5 poses; at t = 24 the pose at t = 4 is 20 steps old and 0 m away: stuck
    assert by_planner[:5] == [True] * 5 and by_planner[5] is False
    # the manoeuvre: 15 steps left at t = 24, 11 at 28, 7 at 32, 3 at 36, 0 at 40: the planner again
    assert by_planner[6:9] == [False] * 3 and by_planner[9] is True
    assert [options["elapsed_steps"] for _, _, options in planner.acts] == [4] * 5 + [1, 4, 4]
    assert torch.equal(recovering.plan, planner.plan)


def test_no_reverse_the_speed_range_starts_at_zero():
    assert SPEED_RANGE_MPS[0] == 0.0
    with pytest.raises(ConfigError, match="speed range"):
        RecoveryConfig(speed_mps=-1.0)


@pytest.mark.parametrize("bad", [dict(window_s=0.05), dict(manoeuvre_s=0.0), dict(min_progress_m=-0.1),
                                 dict(min_command_mps=math.nan), dict(steer=1.5), dict(speed_mps=4.0)])
def test_invalid_recovery_configs_are_refused(bad):
    with pytest.raises(ConfigError):
        RecoveryConfig(**bad)
