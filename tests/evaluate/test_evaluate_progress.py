"""``evaluate``'s bar counts world evaluations (each run on each world problem, again when tuned), advanced as
each is done, so that one slow run moves it; a resumed evaluation starts it where the saved runs leave it."""

from __future__ import annotations

import pytest

from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.errors import ConfigError
from vertiadaptor.evaluate.config import EvaluateConfig
from vertiadaptor.evaluate.protocol import EvalProtocol
from vertiadaptor.evaluate.results import evaluate_runs
from vertiadaptor.progress import Progress

pytestmark = pytest.mark.usefixtures("one_thread")


class Recorded(Progress):
    """The counts at every start, advance and note."""

    def __init__(self):
        super().__init__("evaluate", "world", enabled=False)
        self.starts, self.advances, self.notes = [], [], []

    def start(self, total, initial=0):
        self.starts.append((total, initial))
        return super().start(total, initial)

    def advance(self, n=1, **postfix):
        super().advance(n, **postfix)
        self.advances.append((n, self.done))

    def note(self, line):
        self.notes.append(self.done)


def test_the_bar_advances_per_world_and_resumes_where_the_saved_runs_leave_it(tiny_runs, tmp_path):
    """va (and va-tuned) then the bicycle on the test split, whose world problems are its drives (the buffer
    rotates over them): 3 problems-worths of ticks, one at a time, the notes at each run's end."""
    data = DatasetStore(tiny_runs / "data.zarr")
    test_worlds = set(data.splits()["test"])
    problems = sum(a["world"] in test_worlds for a in data.episode_attrs().values())
    cfg = EvaluateConfig(protocol=EvalProtocol(examples=12, horizon=4, max_horizon=8, query_stride=3))
    progress = Recorded()
    results = evaluate_runs([tiny_runs / "va"], data.path, cfg, saved=tmp_path / "saved", progress=progress)
    assert problems > 1 and results["problems"] == problems
    assert set(results["methods"]) == {"va", "va-tuned", "bicycle"}
    assert progress.starts == [(3 * problems, 0)]
    assert progress.advances == [(1, k) for k in range(1, 3 * problems + 1)]
    assert progress.notes == [2 * problems, 3 * problems]

    again = Recorded()
    evaluate_runs([tiny_runs / "va"], data.path, cfg, saved=tmp_path / "saved", progress=again)
    assert again.starts == [(3 * problems, 3 * problems)] and again.advances == [] and again.notes == []


def test_no_paper_scores_only_the_tuned_configuration(tiny_runs, tmp_path):
    """``--no-paper``: va-tuned and the bicycle only, one pass of ticks, and va-tuned's rows (its prior computed
    in its own pass) those of the evaluation that scores the paper configuration too."""
    data = DatasetStore(tiny_runs / "data.zarr")
    protocol = EvalProtocol(examples=12, horizon=4, max_horizon=8, query_stride=3)
    both = evaluate_runs([tiny_runs / "va"], data.path, EvaluateConfig(protocol=protocol))
    progress = Recorded()
    tuned = evaluate_runs([tiny_runs / "va"], data.path, EvaluateConfig(protocol=protocol, paper=False),
                          progress=progress)
    assert set(tuned["methods"]) == {"va-tuned", "bicycle"}
    assert progress.starts == [(2 * tuned["problems"], 0)]
    for world, row in both["per_world"]["va-tuned"]["0"].items():
        got = tuned["per_world"]["va-tuned"]["0"][world]
        for key in ("mse", "loss"):
            assert got[key] == pytest.approx(row[key], rel=1e-6)
            assert got["prior"][key] == pytest.approx(row["prior"][key], rel=1e-6)
    assert tuned["paired_vs_va_anchor"] == {"bicycle": "va-tuned"}
    assert tuned["tuning"]["va-tuned"]["0"]["overrides"] == both["tuning"]["va-tuned"]["0"]["overrides"]


def test_no_paper_needs_the_tuned_configurations():
    with pytest.raises(ConfigError, match="tuned=True"):
        EvaluateConfig(paper=False, tuned=False)
