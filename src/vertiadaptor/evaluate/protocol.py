"""The test protocol: per unseen world, one adaptation buffer and query windows that never overlap it.

Per test world (docs/evaluation.md):

* episodes are read as the trainer reads them (``dataset.sampler``: trimmed at
  the first non-finite pose and at the onset of a flip);
* the **adaptation buffer** is contiguous driving: the first ``examples``
  transitions (default 281 = the paper's 28.1 s) of the world's first episode
  that has that many (episodes in store order); a world without such an
  episode is skipped and listed in ``skipped``;
* the **queries** are windows of ``max_horizon`` transitions starting every
  ``query_stride`` steps in the world's *other* episodes (if it has only one,
  in that episode after the buffer), evenly thinned to at most
  ``max_queries``. No query step is a buffer step (tested).

Every method sees the same buffer and the same queries.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from ..dataset.contract import Transitions
from ..dataset.sampler import EpisodeArrays, episode_window, load_world_episodes, stack_windows
from ..dataset.store import DatasetStore
from ..errors import ConfigError
from ..models.api import episode_transitions


@dataclasses.dataclass
class EvalProtocol:
    """How buffers and queries are cut from a test world."""

    examples: int = 281
    """M: adaptation buffer transitions (contiguous, from one episode)"""
    horizon: int = 8
    """T_pred: rollout steps of the MSE (the paper's Table II quantity)"""
    max_horizon: int = 64
    """query windows are this many transitions long: error vs step is measured out to it"""
    query_stride: int = 10
    """steps between the starts of consecutive query windows"""
    max_queries: int = 64
    """query windows per world (an evenly spaced subset when there are more)"""

    def __post_init__(self) -> None:
        if self.examples < 1 or not 1 <= self.horizon <= self.max_horizon or self.query_stride < 1 \
                or self.max_queries < 1:
            raise ConfigError(f"invalid EvalProtocol: need examples, query_stride, max_queries >= 1 and "
                              f"1 <= horizon <= max_horizon; got {self}")


@dataclasses.dataclass
class QueryWindows:
    """Q windows of H transitions: pose ``(Q, H+1, 6)``, control ``(Q, H, 2)``, embedding ``(Q, H, E)``;
    ``source`` ``(Q, 2)`` = (episode index in the world, start step); ``previous_pose`` ``(Q, 6)``: the pose
    one step before each window (its first pose at an episode start), for velocity-aware methods."""

    pose: torch.Tensor
    control: torch.Tensor
    embedding: torch.Tensor
    source: np.ndarray
    previous_pose: torch.Tensor | None = None

    def __len__(self) -> int:
        return self.pose.shape[0]

    def head(self, steps: int) -> "QueryWindows":
        """The same windows cut to their first ``steps`` transitions."""
        return dataclasses.replace(self, pose=self.pose[:, :steps + 1], control=self.control[:, :steps],
                                   embedding=self.embedding[:, :steps])

    def transitions(self) -> Transitions:
        """All one-step samples of the windows, ``(Q*H, ·)``."""
        Q, H = self.control.shape[:2]
        previous = None if self.previous_pose is None else \
            torch.cat([self.previous_pose[:, None], self.pose[:, :-2]], dim=1).reshape(Q * H, 6)
        return Transitions(self.pose[:, :-1].reshape(Q * H, 6), self.control.reshape(Q * H, 2),
                           self.embedding.reshape(Q * H, -1), self.pose[:, 1:].reshape(Q * H, 6), previous)


@dataclasses.dataclass
class EvalWorld:
    """One unseen world: its adaptation buffer and its query windows."""

    key: str
    name: str
    level: str
    kind: str
    episodes: list[EpisodeArrays]
    buffer_episode: int
    """index (in ``episodes``) of the episode the buffer comes from"""
    queries: QueryWindows

    def buffer(self, examples: int | None) -> Transitions:
        """The first ``examples`` transitions of the buffer episode (None: the whole episode), ``(M, ·)``."""
        n = len(self.episodes[self.buffer_episode].control) if examples is None else examples
        return self.stretch(self.buffer_episode, 0, n)

    def stretch(self, episode: int, start: int, n: int) -> Transitions:
        """Transitions ``start .. start + n - 1`` of episode ``episode`` (an index into ``episodes``), ``(n, ·)``."""
        return episode_transitions(self.episodes[episode], start, n)

    def buffer_steps(self, examples: int) -> set[tuple[int, int]]:
        """(episode, step) of every transition in the buffer."""
        return {(self.buffer_episode, t) for t in range(examples)}

    def query_steps(self) -> set[tuple[int, int]]:
        """(episode, step) of every transition in a query window."""
        H = self.queries.control.shape[1]
        return {(int(e), int(t0) + t) for e, t0 in self.queries.source for t in range(H)}


def _query_windows(episodes: list[EpisodeArrays], buffer_episode: int, protocol: EvalProtocol) -> QueryWindows:
    H = protocol.max_horizon
    others = [i for i in range(len(episodes)) if i != buffer_episode]
    starts = []
    for i in others or [buffer_episode]:
        first = protocol.examples if i == buffer_episode else 0  # one episode only: after the buffer
        starts += [(i, t0) for t0 in range(first, len(episodes[i].control) - H + 1, protocol.query_stride)]
    if len(starts) > protocol.max_queries:
        starts = [starts[j] for j in np.linspace(0, len(starts) - 1, protocol.max_queries).round().astype(int)]
    E = episodes[0].embedding.shape[-1]
    if not starts:
        return QueryWindows(torch.zeros(0, H + 1, 6), torch.zeros(0, H, 2), torch.zeros(0, H, E),
                            np.zeros((0, 2), int), torch.zeros(0, 6))
    pose, control, embedding, previous = stack_windows([episode_window(episodes[i], t0, H) for i, t0 in starts])
    return QueryWindows(pose, control, embedding, np.array(starts, int), previous)


def load_eval_worlds(store: DatasetStore, worlds: list[str], embeddings: str | None,
                protocol: EvalProtocol) -> tuple[list[EvalWorld], dict[str, str]]:
    """The test worlds of ``worlds`` (keys) under ``protocol``, in name order, and the skipped ones
    (name -> reason)."""
    episodes = load_world_episodes(store, worlds, embeddings)
    out, skipped = [], {}
    for key in worlds:
        meta = store.world_meta(key)
        eps = episodes.get(key, [])
        long_enough = [i for i, e in enumerate(eps) if len(e.control) >= protocol.examples]
        if not long_enough:
            skipped[meta["name"]] = f"no episode with {protocol.examples} usable transitions"
            continue
        queries = _query_windows(eps, long_enough[0], protocol)
        if not len(queries):
            skipped[meta["name"]] = f"no query window of {protocol.max_horizon} transitions outside the buffer"
            continue
        out.append(EvalWorld(key, meta["name"], meta["level"], meta["kind"], eps, long_enough[0], queries))
    return sorted(out, key=lambda w: w.name), skipped
