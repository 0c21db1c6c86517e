"""Training samples from a dataset store: the ``TrajectorySampler`` of the models
(``contract.py``), and ``open_sampler``, the samplers of a store or of the synthetic family.

Episodes are read once into memory (poses and controls are small), trimmed at
the onset of a flip (the first pose that is non-finite or tilted beyond the
simulator's flip threshold, :func:`upright_prefix`), and grouped by world.
``sample`` draws F distinct worlds and N pairwise disjoint windows of L
transitions from each (no two windows of a world share a transition, so
example and query windows never overlap), the first ``examples`` of a world
from one drive and the rest from its other drives (``other-drive``, what the
test does), from later in the same drive (``same-drive``) or anywhere
(``any``). Embeddings come from a cache written by the embed stage
(``embeddings/<key>``), or are zeros with ``embeddings=None`` (for models
without terrain input).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from ..control import FLIP_TILT_DEG
from ..errors import InputError
from ..frames import world_to_body_delta
from .contract import COMMAND_HISTORY, EXAMPLE_SOURCES, RAW_EMBED_DIM, SamplerSplits, TrajectoryBatch
from .splits import TRAIN, VALIDATION, held_out_worlds
from .store import DatasetStore, episode_policy
from .synthetic import SyntheticFamily, SyntheticWorlds


@dataclass
class EpisodeArrays:
    pose: np.ndarray  # (T+1, 6) float64
    control: np.ndarray  # (T, 2) float32
    embedding: np.ndarray  # (T+1, E) float32
    world_name: str = ""
    policy: str = ""
    """the exploration policy that drove the episode (``store.episode_policy``)"""


class Window(NamedTuple):
    """L consecutive transitions of an episode: poses ``(L+1, 6)``, controls ``(L, 2)``, embeddings ``(L, E)``,
    the pose before the first, ``(6,)``, and the :data:`~.contract.COMMAND_HISTORY` commands before the first,
    oldest first ``(H, 2)``."""

    pose: np.ndarray
    control: np.ndarray
    embedding: np.ndarray
    previous_pose: np.ndarray
    previous_controls: np.ndarray


def episode_window(episode: EpisodeArrays, start: int, length: int) -> Window:
    """Transitions ``start .. start + length - 1`` of ``episode``: the one place windows (training example and
    query windows, evaluation buffers and queries) are cut from episodes. The pose before an episode's first
    is that pose itself and the commands before it are zeros (an episode starts at rest under a zero command,
    what the simulator's latency queue holds at the start)."""
    if start < 0 or length < 1 or start + length > len(episode.control):
        raise ValueError(f"window {start} .. {start + length - 1} outside an episode of {len(episode.control)} "
                         "transitions")
    return Window(episode.pose[start:start + length + 1], episode.control[start:start + length],
                  episode.embedding[start:start + length], episode.pose[max(start - 1, 0)],
                  commands_before_step(episode.control, start))


def commands_before_step(control: np.ndarray, step: int, count: int = COMMAND_HISTORY) -> np.ndarray:
    """The ``count`` commands of ``control`` ``(T, 2)`` applied before step ``step``, oldest first ``(count, 2)``;
    zeros before the first step."""
    out = np.zeros((count, 2), np.float32)
    taken = control[max(step - count, 0):step]
    out[count - len(taken):] = taken
    return out


def upright_prefix(pose: np.ndarray, flip_tilt_deg: float = FLIP_TILT_DEG) -> int:
    """Number of leading poses ``(T+1, 6)`` that are finite and not tilted beyond ``flip_tilt_deg``.

    The tilt is the angle between the body z axis and world z: ``cos(tilt) =
    cos(roll) cos(pitch)`` (ZYX Euler). A pose counts as tilted exactly when
    the simulator's flip check counts it (``cos(tilt) < cos(flip_tilt_deg)``),
    so an episode is cut at the onset of a flip, not ~1 s later when the
    simulator ends it, and not only at its first NaN.
    """
    pose = np.asarray(pose, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        cos_tilt = np.cos(pose[:, 3]) * np.cos(pose[:, 4])
        bad = ~np.isfinite(pose).all(-1) | ~(cos_tilt >= np.cos(np.radians(flip_tilt_deg)))
    return int(np.argmax(bad)) if bad.any() else len(pose)


def load_world_episodes(store: DatasetStore, worlds: list[str], embeddings: str | None,
                        min_transitions: int = 1) -> dict[str, list[EpisodeArrays]]:
    """World hash -> its episodes with at least ``min_transitions`` transitions before a flip
    (episodes trimmed by :func:`upright_prefix`)."""
    wanted = set(worlds)
    out: dict[str, list[EpisodeArrays]] = {w: [] for w in worlds}
    for eid, attrs in store.episode_attrs().items():
        if attrs["world"] not in wanted:
            continue
        ep = store.episode(eid)
        n = upright_prefix(ep.pose)
        if n - 1 < min_transitions:
            continue
        emb = (store.read_embeddings(embeddings, eid)[:n] if embeddings
               else np.zeros((n, RAW_EMBED_DIM), np.float32))
        out[attrs["world"]].append(EpisodeArrays(ep.pose[:n], ep.control[: n - 1], emb,
                                                 str(attrs.get("world_name", "")), episode_policy(attrs)))
    return {w: eps for w, eps in out.items() if eps}


class DatasetSampler:
    """Windows of consecutive transitions from the worlds of one split.

    ``sample`` gives F distinct worlds x N windows of L transitions; the N
    windows of a world are pairwise disjoint in time (no shared transition;
    two windows may meet at one pose, the last of one being the first of the
    next). Only worlds with room for N disjoint windows are drawn.
    """

    def __init__(self, store: DatasetStore, split: str = "train", embeddings: str | None = None,
                 min_length: int = 1):
        splits = store.splits()
        if split not in splits:
            raise InputError(f"unknown split {split!r}; have {sorted(splits)}", store.path)
        self.split = split
        self.episodes = load_world_episodes(store, splits[split], embeddings, min_length)
        self.world_keys = sorted(self.episodes)

    @property
    def num_worlds(self) -> int:
        return len(self.world_keys)

    def subset(self, worlds: list[str]) -> "DatasetSampler":
        """A sampler over some of this sampler's worlds (episodes shared, not reloaded)."""
        sub = object.__new__(DatasetSampler)
        sub.split, sub.episodes = self.split, {k: self.episodes[k] for k in worlds}
        sub.world_keys = sorted(sub.episodes)
        return sub

    def room(self, world: str, length: int, examples: int = 0, source: str = "any") -> int:
        """The most pairwise disjoint windows of ``length`` transitions that ``world`` holds with ``examples`` of
        them from ``source`` (:data:`~.contract.EXAMPLE_SOURCES`): ``any`` and ``same-drive`` count every window
        (same-drive: of the longest drive), other-drive the windows outside the drive the examples fit in
        best, plus ``examples``; 0 when no drive holds ``examples`` windows or (other-drive) no other drive
        holds one."""
        rooms = [len(e.control) // length for e in self.episodes[world]]
        if source == "any" or examples == 0:
            return sum(rooms)
        if source == "same-drive":
            return max(rooms)
        fits = [sum(rooms) - r for r in rooms if r >= examples]
        best = max(fits, default=0)
        return examples + best if best else 0

    def _world_label(self, world: str) -> str:
        name = next((e.world_name for e in self.episodes[world] if e.world_name), "")
        return f"{name} ({world})" if name else world

    def sample(self, num_worlds: int, num_trajectories: int, length: int, generator: torch.Generator,
               examples: int = 0, source: str = "any") -> TrajectoryBatch:
        """TrajectoryBatch of pose (F, N, L+1, 6), control (F, N, L, 2), embedding (F, N, L, E),
        previous_pose (F, N, 6) (the pose before each window; its first pose at an episode start) and
        previous_controls (F, N, H, 2) (the H = ``COMMAND_HISTORY`` commands before each window; zeros before an
        episode's start).

        F distinct worlds (uniformly, among those with room for N disjoint
        windows), then N pairwise disjoint windows of each, the first
        ``examples`` of them from ``source`` (:func:`world_windows`).
        ``world_ids[f]`` indexes ``world_keys``. Raises ``InputError`` (naming
        the split and the worlds without room) if fewer than F worlds have room.
        """
        if length < 1 or num_trajectories < 1:
            raise InputError(f"need length >= 1 and num_trajectories >= 1, got {length}, {num_trajectories}")
        if source not in EXAMPLE_SOURCES or not 0 <= examples < num_trajectories:
            raise InputError(f"need source in {EXAMPLE_SOURCES} and 0 <= examples < num_trajectories, got "
                             f"{source!r}, {examples}")
        rooms = {k: self.room(k, length, examples, source) for k in self.world_keys}
        eligible = [k for k in self.world_keys if rooms[k] >= num_trajectories]
        if len(eligible) < num_worlds:
            short = ", ".join(f"{self._world_label(k)}: {rooms[k]}" for k in self.world_keys
                              if rooms[k] < num_trajectories)
            where = "" if source == "any" or not examples else f" ({examples} of them from {source})"
            raise InputError(
                f"split {self.split!r} has {len(eligible)} worlds with room for {num_trajectories} disjoint "
                f"windows of {length} transitions{where}; {num_worlds} requested (worlds without room, and the "
                f"windows they hold: {short or 'none'})")
        order = torch.randperm(len(eligible), generator=generator)[:num_worlds].tolist()
        windows = []
        for w in order:
            eps = self.episodes[eligible[w]]
            windows += [episode_window(eps[i], t0, length)
                        for i, t0 in world_windows([len(e.control) for e in eps], num_trajectories, length,
                                                   generator, examples, source)]
        F, N, L = num_worlds, num_trajectories, length
        pose, control, embedding, previous, commands = stack_windows(windows)
        index = {k: i for i, k in enumerate(self.world_keys)}
        return TrajectoryBatch(pose=pose.view(F, N, L + 1, 6), control=control.view(F, N, L, 2),
                               embedding=embedding.view(F, N, L, -1),
                               world_ids=torch.tensor([index[eligible[w]] for w in order]),
                               previous_pose=previous.view(F, N, 6),
                               previous_controls=commands.view(F, N, COMMAND_HISTORY, 2))

    def transitions(self, world: str) -> dict[str, np.ndarray]:
        """All one-step samples of a world in the gravity-aligned body frame:
        ``state`` (M, 6) = [0, 0, 0, roll, pitch, 0], ``control`` (M, 2),
        ``embedding`` (M, E), ``target`` (M, 6) body-frame delta."""
        eps = self.episodes[world]
        pose = np.concatenate([e.pose[:-1] for e in eps])
        nxt = np.concatenate([e.pose[1:] for e in eps])
        state = np.zeros_like(pose)
        state[:, 3:5] = pose[:, 3:5]
        return {"state": state, "control": np.concatenate([e.control for e in eps]),
                "embedding": np.concatenate([e.embedding[:-1] for e in eps]),
                "target": world_to_body_delta(pose, nxt)}


def stack_windows(windows: list[Window]) -> tuple[torch.Tensor, ...]:
    """W windows of L transitions as float32 tensors: poses ``(W, L+1, 6)``, controls ``(W, L, 2)``,
    embeddings ``(W, L, E)``, previous poses ``(W, 6)``, previous commands ``(W, H, 2)``."""
    return tuple(torch.from_numpy(np.stack([w[f] for w in windows]).astype(np.float32))
                 for f in range(len(Window._fields)))


def world_windows(lengths: list[int], count: int, length: int, generator: torch.Generator, examples: int = 0,
                  source: str = "any") -> list[tuple[int, int]]:
    """``count`` pairwise disjoint windows ``(episode, start)`` of ``length`` transitions in one world's episodes
    of ``lengths`` transitions, the first ``examples`` from ``source``:

    - ``any``: :func:`disjoint_windows` over every episode, the examples being the first drawn;
    - ``other-drive``: one episode (uniform among those that hold ``examples`` windows while the others hold the
      queries) gives the examples, the other episodes the ``count - examples`` queries;
    - ``same-drive``: one episode (uniform among those that hold ``count`` windows) gives every window; sorted by
      start, the first ``examples`` are the examples, so every query lies after every example in the drive.
    """
    if source == "any" or examples == 0:
        return disjoint_windows(lengths, count, length, generator)
    rooms = [n // length for n in lengths]
    if source == "same-drive":
        fits = [i for i, r in enumerate(rooms) if r >= count]
    else:
        fits = [i for i, r in enumerate(rooms) if r >= examples and sum(rooms) - r >= count - examples]
    if not fits:
        raise ValueError(f"episodes of {lengths} transitions hold no {source} draw of {examples} example and "
                         f"{count - examples} query windows of {length}")
    drive = fits[int(torch.randint(0, len(fits), (1,), generator=generator))]
    if source == "same-drive":
        return sorted((drive, t0) for _, t0 in disjoint_windows([lengths[drive]], count, length, generator))
    others = [i for i in range(len(lengths)) if i != drive]
    queries = disjoint_windows([lengths[i] for i in others], count - examples, length, generator)
    return ([(drive, t0) for _, t0 in disjoint_windows([lengths[drive]], examples, length, generator)]
            + [(others[i], t0) for i, t0 in queries])


def disjoint_windows(lengths: list[int], count: int, length: int,
                     generator: torch.Generator) -> list[tuple[int, int]]:
    """``count`` pairwise disjoint windows ``(episode, start)`` of ``length`` transitions
    in episodes of ``lengths`` transitions: window ``(i, t0)`` covers transitions
    ``t0 .. t0 + length - 1`` of episode ``i``.

    Each window is uniform over the (episode, start) pairs that overlap no window
    drawn before it and leave room for the windows still to draw (when there is
    slack, that is rejection sampling of uniform starts, episodes weighted by
    their number of start positions); so it never fails when the episodes hold
    ``count`` disjoint windows, and raises ``ValueError`` when they do not.
    One ``torch.randint`` on ``generator`` per window: deterministic given it.
    """
    free = [[(0, n)] for n in lengths]  # per episode: free stretches [a, b) of transitions
    room = sum(n // length for n in lengths)
    if room < count:
        raise ValueError(f"episodes of {lengths} transitions hold {room} disjoint windows of {length}; "
                         f"{count} requested")
    out = []
    for j in range(count):
        needed_after = count - j - 1
        cands = []  # (episode, stretch index, allowed starts)
        for i, stretches in enumerate(free):
            for si, (a, b) in enumerate(stretches):
                if b - a < length:
                    continue
                t0 = np.arange(a, b - length + 1)
                left = room - (b - a) // length + (t0 - a) // length + (b - t0 - length) // length
                ok = t0[left >= needed_after]
                if len(ok):
                    cands.append((i, si, ok))
        total = sum(len(c[2]) for c in cands)
        pick = int(torch.randint(0, total, (1,), generator=generator))
        for i, si, ok in cands:
            if pick < len(ok):
                break
            pick -= len(ok)
        t0 = int(ok[pick])
        a, b = free[i][si]
        room += (t0 - a) // length + (b - t0 - length) // length - (b - a) // length
        free[i][si:si + 1] = [(a, t0), (t0 + length, b)]
        out.append((i, t0))
    return out


def open_sampler(data: Path | SyntheticWorlds, seed: int = 0, embeddings: str = "auto") -> SamplerSplits:
    """Train/validation samplers with disjoint world sets: of the synthetic family (``synthetic.py``), or of
    the dataset store at ``data``, over its 'train' and 'val' world splits with terrain codes from the embedding
    cache ``embeddings`` (``DatasetStore.resolve_embedding_key``).
    """
    if isinstance(data, SyntheticWorlds):
        train, val = SyntheticFamily(seed=seed).splits(data.train, data.val)
        return SamplerSplits(train, val, {"source": "synthetic", "seed": seed, "train_worlds": data.train,
                                          "validation_worlds": data.val})
    store = DatasetStore(data)
    key = store.resolve_embedding_key(embeddings)
    held_out_worlds(store, (VALIDATION,))  # validation worlds of the dataset's own, never drawn from train
    train, val = DatasetSampler(store, TRAIN, key), DatasetSampler(store, VALIDATION, key)
    for sampler in (train, val):
        if not sampler.num_worlds:
            raise InputError(f"no world of split {sampler.split!r} ({len(store.splits()[sampler.split])} worlds) has "
                             "an episode with a transition before a flip: collect episodes into the store "
                             "(`vertiadaptor collect`) or split it again", store.path)
    return SamplerSplits(train, val, {"source": "dataset", "path": str(data), "embeddings": key,
                                      "train_worlds": train.num_worlds, "validation_worlds": val.num_worlds})
