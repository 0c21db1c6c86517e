"""DatasetSampler: episodes cut at the onset of a flip, pairwise disjoint windows per world,
determinism given the generator."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch

from vertiadaptor.control import FLIP_TILT_DEG
from vertiadaptor.dataset.sampler import DatasetSampler, disjoint_windows, upright_prefix
from vertiadaptor.errors import InputError
from vertiadaptor.sim.simulator import SimConfig


def _tilt_deg_oracle(roll: float, pitch: float, yaw: float) -> float:
    """Angle between body z and world z from the full ZYX rotation matrix R = Rz Ry Rx."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    body_z = (Rz @ Ry @ Rx) @ np.array([0.0, 0.0, 1.0])
    return math.degrees(math.acos(np.clip(body_z[2], -1, 1)))


def _flipping_pose(n: int = 40) -> np.ndarray:
    """Roll and pitch rising together by 0.05 rad a step (tilt > 70 deg from step 19), yaw spinning."""
    pose = np.zeros((n, 6))
    pose[:, 0] = np.arange(n) * 0.1
    pose[:, 3] = pose[:, 4] = 0.05 * np.arange(n)
    pose[:, 5] = np.angle(np.exp(1j * 0.3 * np.arange(n)))
    return pose


def test_flip_threshold_is_the_simulators():
    assert FLIP_TILT_DEG == SimConfig().flip_tilt_deg == 70.0


def test_episode_cut_at_the_onset_of_a_flip():
    pose = _flipping_pose()
    tilts = [_tilt_deg_oracle(*p[3:]) for p in pose]
    first_tilted = next(t for t, a in enumerate(tilts) if a > 70.0)
    assert first_tilted == 19  # hand check: cos(0.95)^2 = 0.3376 < cos(70 deg) = 0.3420 < cos(0.90)^2
    assert upright_prefix(pose) == first_tilted
    # a later NaN does not matter; an earlier one cuts first
    pose[30, 2] = np.nan
    assert upright_prefix(pose) == 19
    pose[7, 0] = np.nan
    assert upright_prefix(pose) == 7
    # upside down (roll near pi) is tilted; a tilt that recovers still cuts at its onset
    up = np.zeros((10, 6))
    up[4:6, 3] = [3.1, -3.1]
    assert upright_prefix(up) == 4
    # the threshold is a parameter; an upright episode is kept whole
    assert upright_prefix(_flipping_pose(), flip_tilt_deg=30.0) == next(t for t, a in enumerate(tilts) if a > 30)
    assert upright_prefix(np.zeros((12, 6))) == 12


@dataclass
class _Episode:
    pose: np.ndarray
    control: np.ndarray


class _MemoryStore:
    """The part of DatasetStore the sampler reads, from hand-made episodes."""

    path = Path("memory.zarr")

    def __init__(self, episodes: dict[str, tuple[str, np.ndarray]]):
        self._eps = episodes  # id -> (world, pose (T+1, 6))

    def splits(self):
        return {"train": sorted({w for w, _ in self._eps.values()}), "val": [], "test": []}

    def episode_attrs(self):
        return {eid: {"world": w, "world_name": f"name-{w}"} for eid, (w, _) in self._eps.items()}

    def episode(self, eid):
        pose = self._eps[eid][1]
        control = np.stack([np.full(len(pose) - 1, len(eid)), np.arange(len(pose) - 1)], -1)
        return _Episode(pose, control.astype(np.float32))


def test_sampler_trims_flipping_episodes():
    flip = _flipping_pose(40)
    ok = np.zeros((25, 6))
    ok[:, 0] = np.arange(25)
    sampler = DatasetSampler(_MemoryStore({"a": ("w", flip), "b": ("w", ok)}), "train")
    lengths = sorted(len(e.pose) for e in sampler.episodes["w"])
    assert lengths == [19, 25]
    flipped = next(e for e in sampler.episodes["w"] if len(e.pose) == 19)
    assert len(flipped.control) == 18 and len(flipped.embedding) == 19
    np.testing.assert_array_equal(flipped.pose, flip[:19])
    tr = sampler.transitions("w")
    assert len(tr["target"]) == 18 + 24
    # a flip before min_length transitions drops the episode
    sampler = DatasetSampler(_MemoryStore({"a": ("w", flip), "b": ("w", ok)}), "train", min_length=20)
    assert [len(e.pose) for e in sampler.episodes["w"]] == [25]


def _tagged(sampler: DatasetSampler) -> dict[int, tuple[str, int]]:
    """Tag every episode: embedding[t, 0] = episode tag, embedding[t, 1] = t (exact in float32)."""
    tags = {}
    for w in sampler.world_keys:
        for i, e in enumerate(sampler.episodes[w]):
            tag = len(tags) + 1
            tags[tag] = (w, i)
            e.embedding = e.embedding.copy()
            e.embedding[:, 0] = tag
            e.embedding[:, 1] = np.arange(len(e.embedding))
    return tags


def _check_batch(sampler: DatasetSampler, tags, batch, length: int) -> None:
    F, N = batch.control.shape[:2]
    worlds = [sampler.world_keys[int(i)] for i in batch.world_ids]
    assert len(set(worlds)) == F
    for f in range(F):
        used: set[tuple[int, int]] = set()
        for n in range(N):
            tag = batch.embedding[f, n, :, 0].long()
            step = batch.embedding[f, n, :, 1].long()
            assert (tag == tag[0]).all() and torch.equal(step, step[0] + torch.arange(length))
            w, i = tags[int(tag[0])]
            assert w == worlds[f]
            ep, t0 = sampler.episodes[w][i], int(step[0])
            np.testing.assert_allclose(batch.pose[f, n].numpy(), ep.pose[t0:t0 + length + 1].astype(np.float32))
            np.testing.assert_array_equal(batch.control[f, n].numpy(), ep.control[t0:t0 + length])
            steps = {(int(tag[0]), int(t)) for t in step}
            assert used.isdisjoint(steps), "two windows of one world share a transition"
            used |= steps


def test_recorded_windows_of_a_world_never_share_a_step(recorded_dataset):
    sampler = DatasetSampler(recorded_dataset, "train")
    tags = _tagged(sampler)
    L = 12
    rooms = {w: sampler.room(w, L) for w in sampler.world_keys}
    assert rooms == {w: sum(len(e.control) // L for e in sampler.episodes[w]) for w in sampler.world_keys}
    N = min(rooms.values())  # every world is filled to (or close to) its room
    for seed in range(40):
        batch = sampler.sample(sampler.num_worlds, N, L, torch.Generator().manual_seed(seed))
        _check_batch(sampler, tags, batch, L)
    # a demo-like draw, where overlapping windows were once measured: 4 example + 6 query windows of 8 steps
    for seed in range(40):
        _check_batch(sampler, tags, sampler.sample(3, 6, 8, torch.Generator().manual_seed(100 + seed)), 8)


def test_sampling_is_deterministic_given_the_generator(recorded_dataset):
    sampler = DatasetSampler(recorded_dataset, "train")
    a = sampler.sample(4, 5, 7, torch.Generator().manual_seed(3))
    b = sampler.sample(4, 5, 7, torch.Generator().manual_seed(3))
    c = sampler.sample(4, 5, 7, torch.Generator().manual_seed(4))
    for f in ("pose", "control", "embedding", "world_ids"):
        assert torch.equal(getattr(a, f), getattr(b, f))
    assert not torch.equal(a.pose, c.pose)
    # the generator's state after a draw is the same too (resumed training replays exactly)
    g1, g2 = torch.Generator().manual_seed(9), torch.Generator().manual_seed(9)
    sampler.sample(2, 3, 5, g1), sampler.sample(2, 3, 5, g2)
    assert torch.equal(g1.get_state(), g2.get_state())


def _memory_sampler(lengths_by_world: dict[str, list[int]]) -> DatasetSampler:
    eps = {}
    for w, lengths in lengths_by_world.items():
        for i, n in enumerate(lengths):
            pose = np.zeros((n + 1, 6))
            pose[:, 0] = np.arange(n + 1)
            pose[:, 1] = i
            eps[f"{w}-{i}"] = (w, pose)
    return DatasetSampler(_MemoryStore(eps), "train")


def test_tight_packing_always_succeeds():
    # room 10//3 + 7//3 + 5//3 = 6 windows of 3: only few arrangements exist, greedy draws would jam
    sampler = _memory_sampler({"w": [10, 7, 5]})
    tags = _tagged(sampler)
    starts = set()
    for seed in range(300):
        batch = sampler.sample(1, 6, 3, torch.Generator().manual_seed(seed))
        _check_batch(sampler, tags, batch, 3)
        starts |= {(int(batch.embedding[0, n, 0, 0]), int(batch.embedding[0, n, 0, 1])) for n in range(6)}
    assert len(starts) > 6  # more than one arrangement is drawn


def test_no_room_for_disjoint_windows_is_an_input_error_naming_split_and_world():
    sampler = _memory_sampler({"short": [10, 7, 5], "long": [100]})
    assert sampler.sample(2, 6, 3, torch.Generator().manual_seed(0)).pose.shape == (2, 6, 4, 6)
    with pytest.raises(InputError, match=r"'train'.*name-short \(short\): 6"):
        sampler.sample(2, 7, 3, torch.Generator().manual_seed(0))
    # a world without room is not drawn while others have room
    for seed in range(20):
        batch = sampler.sample(1, 7, 3, torch.Generator().manual_seed(seed))
        assert sampler.world_keys[int(batch.world_ids[0])] == "long"


def test_one_window_is_uniform_over_all_start_positions():
    # episodes of 20 and 50 transitions, windows of 10: 11 + 41 start positions, all equally likely
    g = torch.Generator().manual_seed(0)
    counts = np.zeros((2, 41))
    n = 20000
    for _ in range(n):
        (i, t0), = disjoint_windows([20, 50], 1, 10, g)
        counts[i, t0] += 1
    assert counts[0, 11:].sum() == 0
    p = 1 / 52
    expected = np.concatenate([np.full(11, p), np.full(41, p)]) * n
    observed = np.concatenate([counts[0, :11], counts[1]])
    chi2 = ((observed - expected) ** 2 / expected).sum()
    assert chi2 < 90  # 51 degrees of freedom: p < 1e-3 above ~ 87


def test_with_slack_later_windows_are_uniform_over_free_starts():
    # one episode of 30 transitions, windows of 10, two windows: the second is uniform over the
    # starts that do not overlap the first (exactly what rejection sampling would give)
    g = torch.Generator().manual_seed(1)
    n, pairs = 20000, {}
    for _ in range(n):
        (_, a), (_, b) = disjoint_windows([30], 2, 10, g)
        assert abs(a - b) >= 10
        pairs[(a, b)] = pairs.get((a, b), 0) + 1
    # oracle: a uniform over 0..20; b uniform over the free starts that keep room (all of them here)
    oracle = {}
    for a in range(21):
        free = [b for b in range(21) if abs(a - b) >= 10]
        for b in free:
            oracle[(a, b)] = 1 / 21 / len(free)
    assert set(pairs) == set(oracle)
    chi2 = sum((pairs[k] - n * p) ** 2 / (n * p) for k, p in oracle.items())
    assert chi2 < len(oracle) + 6 * math.sqrt(2 * len(oracle))
