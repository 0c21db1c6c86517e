"""The test protocol: per unseen world, adaptation buffers and query windows that never overlap them.

Per test world (docs/evaluation.md):

* episodes are read as the trainer reads them (``dataset.sampler``: trimmed at
  the first non-finite pose and at the onset of a flip);
* the **adaptation buffer** is contiguous driving: the first ``examples``
  transitions (default 281 = the paper's 28.1 s; ``adapt_seconds`` says the
  same in seconds) of a drive;
* ``other-drive`` (default): the buffer rotates over the world's drives:
  each episode that has ``examples`` transitions (episodes in store order; the
  first ``buffers`` of them, default all) is the buffer of one problem, whose
  **queries** are windows of ``max_horizon`` transitions starting every
  ``query_stride`` steps in the world's *other* episodes (if it has only one,
  in that episode after the buffer), evenly thinned to at most
  ``max_queries``; the world's numbers are the mean over its problems, so no
  one drive's command spectrum decides what adaptation is credited with;
  ``buffer_policy`` keeps the buffers to drives of that exploration policy
  and ``query_policy`` the queries (the one-episode case included) to drives
  of that one, so a buffer of identification drives can be scored on the
  sinusoid drives;
* ``same-drive`` (the paper's physical test): one problem per episode that
  has ``examples + max_horizon`` transitions, each adapted on its own first
  ``examples`` transitions and scored on windows starting at every pose
  (stride 1) of the next ``score_steps`` (or of what the drive has, when it
  ended earlier: a drive that stalled or flipped is kept, not selected away)
  whose ``max_horizon`` transitions lie in that scored stretch; the world's
  numbers are the mean over its problems; ``buffer_policy`` keeps the drives
  of that policy (``query_policy`` is refused: the queries are the buffer's
  drive).

A world without a qualifying episode (of the buffer policy) or query (of the
query policy) is skipped and listed in
``skipped``. No query step is a buffer step of its problem (tested). Every
method sees the same buffers and the same queries.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np
import torch

from ..control import DT_S
from ..dataset.contract import COMMAND_HISTORY, TrajectoryBatch, Transitions
from ..dataset.sampler import EpisodeArrays, episode_window, load_world_episodes, stack_windows
from ..dataset.store import DatasetStore
from ..errors import ConfigError
from ..models.api import episode_transitions

DEFAULT_EXAMPLES = 281
"""the paper's 28.1 s adaptation buffer, in transitions"""


@dataclasses.dataclass
class EvalProtocol:
    """How buffers and queries are cut from a test world."""

    examples: int | None = None
    """M: adaptation buffer transitions (contiguous, from the start of one episode; default 281 = 28.1 s)"""
    adapt_seconds: float | None = None
    """the buffer in seconds instead: sets examples = round(adapt_seconds / 0.1 s) (an --examples other than that
    and the default is refused); the protocol records examples and clears this"""
    protocol: Literal["other-drive", "same-drive", "streaming"] = "other-drive"
    """other-drive: one buffer per world, queries from its other episodes; same-drive: each long enough episode
    adapted on its first --examples transitions and scored from every pose of its next --score-seconds;
    streaming: same-drive's windows, each scored by every adaptation mode as it stands when the window starts
    (``streaming.py``: once, dagger, rls)"""
    score_seconds: float = 42.2
    """same-drive: seconds after the buffer whose poses start the query windows (the paper's 42.2 s)"""
    terrain_at: Literal["logged", "predicted"] = "logged"
    """logged: rollouts read the codes at the logged poses (along the true path); predicted: the run's SWAEs at
    the predicted pose of every rollout step, as a planner does (the deployment number)"""
    horizon: int = 8
    """T_pred: rollout steps of the MSE (the paper's Table II quantity)"""
    max_horizon: int = 64
    """query windows are this many transitions long: error vs step is measured out to it"""
    buffers: int | None = None
    """other-drive: how many of a world's long enough drives (of buffer_policy) are the buffer in turn, each scored
    on the world's other drives (None: every one; 1: the first only)"""
    stream_period_s: float = 5.0
    """streaming: seconds between the dagger mode's re-adaptations (each on the last ``examples`` transitions)"""
    stream_forgetting: float = 0.99
    """streaming: the rls mode's forgetting factor (``models.va.rls.RLSConfig``)"""
    buffer_policy: str | None = None
    """the exploration policy of the buffer drives (an episode's policy.type, e.g. sinusoid or identification;
    None: any); same-drive and streaming: of the drives adapted and scored"""
    query_policy: str | None = None
    """other-drive: the exploration policy of the drives the queries come from (None: any); refused by
    same-drive and streaming, whose queries lie in the buffer's drive"""
    query_stride: int = 10
    """other-drive: steps between the starts of consecutive query windows"""
    max_queries: int = 64
    """other-drive: query windows per world (an evenly spaced subset when there are more)"""

    def __post_init__(self) -> None:
        if self.adapt_seconds is not None:
            steps = round(self.adapt_seconds / DT_S)
            if self.examples not in (None, DEFAULT_EXAMPLES, steps):  # the default: not given
                raise ConfigError(f"examples {self.examples} and adapt_seconds {self.adapt_seconds:g} "
                                  f"({steps} transitions) disagree: give one of them",
                                  field=("examples", "adapt_seconds"))
            self.examples, self.adapt_seconds = steps, None
        elif self.examples is None:
            self.examples = DEFAULT_EXAMPLES
        if self.examples < 1 or not 1 <= self.horizon <= self.max_horizon or self.query_stride < 1 \
                or self.max_queries < 1 or (self.buffers is not None and self.buffers < 1):
            raise ConfigError(f"invalid EvalProtocol: need examples, query_stride, max_queries, buffers >= 1 and "
                              f"1 <= horizon <= max_horizon; got {self}")
        if not (self.stream_period_s >= DT_S and 0 < self.stream_forgetting <= 1):
            raise ConfigError(f"invalid EvalProtocol: need stream_period_s >= {DT_S} and 0 < stream_forgetting <= 1; "
                              f"got {self.stream_period_s!r}, {self.stream_forgetting!r}")
        if self.same_drive and self.query_policy is not None:
            raise ConfigError(f"query_policy {self.query_policy!r} is for other-drive: the {self.protocol} "
                              "protocol scores each drive on itself (buffer_policy chooses the drives)",
                              field="query_policy")
        if self.same_drive and self.score_steps < self.max_horizon:
            raise ConfigError(f"score_seconds {self.score_seconds:g} ({self.score_steps} transitions) is shorter "
                              f"than a query window (max_horizon {self.max_horizon})",
                              field=("score_seconds", "max_horizon"))

    @property
    def same_drive(self) -> bool:
        """Problems and windows of the same-drive protocol (same-drive and streaming)."""
        return self.protocol in ("same-drive", "streaming")

    @property
    def stream_period(self) -> int:
        """streaming: steps between re-adaptations, ``round(stream_period_s / 0.1 s)``."""
        return round(self.stream_period_s / DT_S)

    @property
    def score_steps(self) -> int:
        """same-drive: the scored transitions after the buffer, ``round(score_seconds / 0.1 s)``."""
        return round(self.score_seconds / DT_S)


@dataclasses.dataclass
class QueryWindows:
    """Q windows of H transitions: pose ``(Q, H+1, 6)``, control ``(Q, H, 2)``, embedding ``(Q, H, E)``;
    ``source`` ``(Q, 2)`` = (episode index in the world, start step); ``previous_pose`` ``(Q, 6)``: the pose
    one step before each window (its first pose at an episode start), for velocity-aware methods;
    ``previous_controls`` ``(Q, C, 2)``: the C commands before each window, oldest first (zeros before an
    episode's start), for methods with a command history."""

    pose: torch.Tensor
    control: torch.Tensor
    embedding: torch.Tensor
    source: np.ndarray
    previous_pose: torch.Tensor | None = None
    previous_controls: torch.Tensor | None = None

    def __len__(self) -> int:
        return self.pose.shape[0]

    def head(self, steps: int) -> "QueryWindows":
        """The same windows cut to their first ``steps`` transitions."""
        return dataclasses.replace(self, pose=self.pose[:, :steps + 1], control=self.control[:, :steps],
                                   embedding=self.embedding[:, :steps])

    def transitions(self) -> Transitions:
        """All one-step samples of the windows, ``(Q*H, ·)`` (``TrajectoryBatch.transitions`` of one world)."""
        first = lambda t: None if t is None else t[None]  # noqa: E731
        return TrajectoryBatch(self.pose[None], self.control[None], self.embedding[None], None,
                               first(self.previous_pose), first(self.previous_controls)).transitions().problem(0)


@dataclasses.dataclass
class EvalWorld:
    """One problem of an unseen world: its adaptation buffer and its query windows (other-drive: the world's
    only problem; same-drive: one episode's)."""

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

    def query_policies(self) -> list[str]:
        """The exploration policies of the episodes the query windows come from, sorted."""
        return sorted({self.episodes[int(e)].policy for e in self.queries.source[:, 0]})

    def query_steps(self) -> set[tuple[int, int]]:
        """(episode, step) of every transition in a query window."""
        H = self.queries.control.shape[1]
        return {(int(e), int(t0) + t) for e, t0 in self.queries.source for t in range(H)}


def of_policy(episode: EpisodeArrays, policy: str | None) -> bool:
    """Whether ``episode`` was driven by the exploration ``policy`` (None: any)."""
    return policy is None or episode.policy == policy


def query_starts(episodes: list[EpisodeArrays], buffer_episode: int, protocol: EvalProtocol) -> list[tuple[int, int]]:
    """(episode, first step) of the query windows of the problem adapted on the start of ``buffer_episode``:
    other-drive, every ``query_stride`` steps of the other episodes of ``query_policy`` (none: after the buffer
    in the buffer's episode, if it is of ``query_policy``), evenly thinned to ``max_queries``; same-drive, every
    step of ``buffer_episode`` from ``examples`` on whose window ends by ``examples + score_steps`` and inside
    the episode."""
    H, M = protocol.max_horizon, protocol.examples
    if protocol.same_drive:
        end = min(M + protocol.score_steps, len(episodes[buffer_episode].control))
        return [(buffer_episode, t0) for t0 in range(M, end - H + 1)]
    sources = [i for i, e in enumerate(episodes) if of_policy(e, protocol.query_policy)]
    others = [i for i in sources if i != buffer_episode]
    starts = []
    for i in others or [i for i in sources if i == buffer_episode]:
        first = M if i == buffer_episode else 0  # one episode only: after the buffer
        starts += [(i, t0) for t0 in range(first, len(episodes[i].control) - H + 1, protocol.query_stride)]
    if len(starts) > protocol.max_queries:
        starts = [starts[j] for j in np.linspace(0, len(starts) - 1, protocol.max_queries).round().astype(int)]
    return starts


def _query_windows(episodes: list[EpisodeArrays], buffer_episode: int, protocol: EvalProtocol) -> QueryWindows:
    H = protocol.max_horizon
    starts = query_starts(episodes, buffer_episode, protocol)
    E = episodes[0].embedding.shape[-1]
    if not starts:
        return QueryWindows(torch.zeros(0, H + 1, 6), torch.zeros(0, H, 2), torch.zeros(0, H, E),
                            np.zeros((0, 2), int), torch.zeros(0, 6), torch.zeros(0, COMMAND_HISTORY, 2))
    pose, control, embedding, previous, commands = stack_windows([episode_window(episodes[i], t0, H)
                                                                  for i, t0 in starts])
    return QueryWindows(pose, control, embedding, np.array(starts, int), previous, commands)


def load_eval_worlds(store: DatasetStore, worlds: list[str], embeddings: str | None,
                     protocol: EvalProtocol) -> tuple[list[EvalWorld], dict[str, str]]:
    """The problems of the test worlds ``worlds`` (keys) under ``protocol``, in name order (one per buffer
    drive, in episode order, sharing the world's name: same-drive every long enough episode of ``buffer_policy``,
    other-drive the first ``buffers`` of them), and the skipped worlds (name -> reason)."""
    episodes = load_world_episodes(store, worlds, embeddings)
    same = protocol.same_drive
    need = protocol.examples + protocol.max_horizon if same else protocol.examples
    out, skipped = [], {}
    for key in worlds:
        meta = store.world_meta(key)
        eps = episodes.get(key, [])
        long_enough = [i for i, e in enumerate(eps) if len(e.control) >= need and of_policy(e, protocol.buffer_policy)]
        if not long_enough:
            of = "" if protocol.buffer_policy is None else f" of policy {protocol.buffer_policy}"
            skipped[meta["name"]] = f"no episode{of} with {need} usable transitions"
            continue
        buffers = long_enough if same else long_enough[:protocol.buffers]
        problems = [EvalWorld(key, meta["name"], meta["level"], meta["kind"], eps, i, _query_windows(eps, i, protocol))
                    for i in buffers]
        problems = [p for p in problems if len(p.queries)]
        if not problems:
            of = "" if protocol.query_policy is None else f" in an episode of policy {protocol.query_policy}"
            skipped[meta["name"]] = f"no query window of {protocol.max_horizon} transitions{of} outside the buffer"
            continue
        out += problems
    return sorted(out, key=lambda w: w.name), skipped
