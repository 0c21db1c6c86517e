"""World splits (dataset/splits.py): drawing them, and the one rule for held-out worlds; windows of episodes."""

from pathlib import Path

import numpy as np
import pytest
import torch

from vertiadaptor.dataset.sampler import EpisodeArrays, episode_window, stack_windows
from vertiadaptor.dataset.splits import HeldOut, draw_splits, held_out_worlds
from vertiadaptor.errors import InputError
from vertiadaptor.evaluate.protocol import EvalProtocol, EvalWorld, _query_windows


class _Splits:
    """The part of DatasetStore that the split rule reads."""

    path = Path("memory.zarr")

    def __init__(self, **splits):
        self._splits = {"train": [], "val": [], "test": [], **splits}

    def splits(self):
        return self._splits


def test_the_first_nonempty_preferred_split_is_held_out():
    store = _Splits(train=["b", "a"], val=["v"], test=["t2", "t1"])
    assert held_out_worlds(store) == HeldOut(["a", "b"], ["v"], "val split")
    assert held_out_worlds(store, ("test", "val")) == HeldOut(["a", "b"], ["t1", "t2"], "test split")
    assert held_out_worlds(_Splits(train=["a"], val=["v"]), ("test", "val"), seed=3).held == ["v"]


def test_without_the_split_it_is_an_error_or_one_train_world_held_out():
    store = _Splits(train=["a", "b", "c", "d"])
    with pytest.raises(InputError, match="no val worlds; run `vertiadaptor dataset split`"):
        held_out_worlds(store)
    split = held_out_worlds(store, seed=5)
    assert split.source == "one train world held out" and split.unseen and len(split.held) == 1
    assert sorted(split.train + split.held) == ["a", "b", "c", "d"]
    assert held_out_worlds(store, seed=5) == split  # deterministic given the seed
    assert {held_out_worlds(store, seed=s).held[0] for s in range(40)} == {"a", "b", "c", "d"}
    assert all(held_out_worlds(store, seed=s, avoid=["a", "b", "c"]).held == ["d"] for s in range(10))
    assert held_out_worlds(store, seed=5, avoid=["a", "b", "c", "d"]).held[0] in "abcd"  # nothing else to hold
    one = held_out_worlds(_Splits(train=["a"]), seed=0)
    assert one.train == one.held == ["a"] and not one.unseen and "nothing held out" in one.source
    with pytest.raises(InputError, match="train split has no worlds"):
        held_out_worlds(_Splits(val=["v"]), seed=0)


def test_draw_splits_covers_every_world_once():
    keys = [f"w{i}" for i in range(10)]
    splits = draw_splits(keys, None, None, 0.2, 0.1, seed=1)
    assert [len(splits[s]) for s in ("train", "val", "test")] == [7, 1, 2]
    assert sorted(sum(splits.values(), [])) == sorted(keys)
    assert splits == draw_splits(keys, [], [], 0.2, 0.1, seed=1)
    named = draw_splits(keys, ["w3"], ["w0", "w9"], 0.5, 0.5, seed=1)
    assert named["test"] == ["w3"] and named["val"] == ["w0", "w9"] and len(named["train"]) == 7
    assert draw_splits(keys, None, None, 0.5, 0.5, seed=0)["train"] == []


def _episode(n: int, seed: int = 0) -> EpisodeArrays:
    rng = np.random.default_rng(seed)
    return EpisodeArrays(rng.normal(size=(n + 1, 6)), rng.normal(size=(n, 2)).astype(np.float32),
                         rng.normal(size=(n + 1, 4)).astype(np.float32))


def test_episode_window_is_the_slice_with_the_pose_before():
    ep = _episode(20)
    w = episode_window(ep, 5, 8)
    np.testing.assert_array_equal(w.pose, ep.pose[5:14])
    np.testing.assert_array_equal(w.control, ep.control[5:13])
    np.testing.assert_array_equal(w.embedding, ep.embedding[5:13])
    np.testing.assert_array_equal(w.previous_pose, ep.pose[4])
    np.testing.assert_array_equal(episode_window(ep, 0, 3).previous_pose, ep.pose[0])  # at rest at the start
    assert episode_window(ep, 12, 8).pose.shape == (9, 6)
    for start, length in ((13, 8), (-1, 3), (0, 0)):
        with pytest.raises(ValueError, match="outside an episode"):
            episode_window(ep, start, length)


def test_evaluation_buffers_and_queries_are_the_same_windows():
    """The evaluation's buffer transitions and query windows equal windows cut by episode_window."""
    eps = [_episode(40, 1), _episode(30, 2)]
    protocol = EvalProtocol(examples=12, horizon=4, max_horizon=8, query_stride=5, max_queries=50)
    queries = _query_windows(eps, 0, protocol)
    world = EvalWorld("k", "name", "low", "mixed", eps, 0, queries)
    for q, (e, t0) in enumerate(queries.source):
        pose, control, embedding, previous, commands = stack_windows([episode_window(eps[e], int(t0), 8)])
        torch.testing.assert_close(queries.pose[q], pose[0], rtol=0, atol=0)
        torch.testing.assert_close(queries.control[q], control[0], rtol=0, atol=0)
        torch.testing.assert_close(queries.embedding[q], embedding[0], rtol=0, atol=0)
        torch.testing.assert_close(queries.previous_pose[q], previous[0], rtol=0, atol=0)
        torch.testing.assert_close(queries.previous_controls[q], commands[0], rtol=0, atol=0)
    buffer = world.buffer(12)
    w = episode_window(eps[0], 0, 12)
    np.testing.assert_array_equal(buffer.pose.numpy(), w.pose[:-1].astype(np.float32))
    np.testing.assert_array_equal(buffer.next_pose.numpy(), w.pose[1:].astype(np.float32))
    np.testing.assert_array_equal(buffer.previous_pose.numpy(),
                                  np.concatenate([w.previous_pose[None], w.pose[:-2]]).astype(np.float32))
    stretch = world.stretch(1, 7, 5)
    np.testing.assert_array_equal(stretch.previous_pose[0].numpy(), eps[1].pose[6].astype(np.float32))
