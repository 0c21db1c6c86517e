"""The data contract between datasets and models (docs/design.md sections 2, 5, 6).

A *sampler* draws windows of consecutive 10 Hz samples from several worlds:

    TrajectorySampler.sample(num_worlds, num_trajectories, length, generator)
        -> TrajectoryBatch(pose (F, N, L+1, 6), control (F, N, L, 2),
                           embedding (F, N, L, 128))

with F = num_worlds *distinct* worlds, N = num_trajectories windows from each
world and L = length transitions per window. ``pose[f, n, t]`` is the world pose
``[x, y, z, roll, pitch, yaw]`` (ZYX, yaw wrapped to (-pi, pi]) at step t;
``control[f, n, t] = [steer, speed]`` is applied from t to t+1;
``embedding[f, n, t]`` is the terrain code at pose t (64 elevation floats, then
64 semantic floats), held over the step. Windows of one world must come from
the same physical conditions (that is what adaptation assumes); windows may
come from different episodes of that world, and the N windows of one world are
pairwise disjoint in time: no transition (step t -> t+1 of an episode) is in
two of them, so the first N_ex windows (examples) and the others (queries)
never share a step (two windows may meet at one pose). All tensors float32 on the CPU;
the trainer moves them to its device. The ``generator`` is the only source of
randomness, so a sampler must be deterministic given its state.

Velocity-aware methods (``va-vel``, ``node-vel``) also read the motion of the
step *before* each transition, ``world_to_body_delta(pose_{t-1}, pose_t)``. Inside
a window that is in the window; for its first pose a batch may carry
``previous_pose`` ``(F, N, 6)``: the pose one step before ``pose[:, :, 0]``, or
``pose[:, :, 0]`` itself where the window starts an episode (the vehicle starts
at rest). Methods with a command history (``command_history = n``) read the
n commands applied before each transition; a batch may carry
``previous_controls`` ``(F, N, H, 2)``: the H = :data:`COMMAND_HISTORY` commands
applied before ``control[:, :, 0]``, oldest first, zeros before an episode's
first step (the robot starts at rest under a zero command, the value the
simulator's latency queue starts with). A sampler that does not provide them
leaves them None, and :meth:`TrajectoryBatch.with_history` then spends the
first transitions of each window as the history. Methods without a history
ignore both.

Implementations: ``sampler.DatasetSampler`` (a dataset store) and
``synthetic.SyntheticSampler`` (a synthetic family); ``sampler.open_sampler``
maps a ``--data`` argument to either.
"""

from __future__ import annotations

import dataclasses
from typing import Literal, Protocol, runtime_checkable

import torch

from ..errors import InputError

EMBED_DIM = 64
"""Raw embedding floats per modality (SWAE latent size)."""
RAW_EMBED_DIM = 2 * EMBED_DIM
"""Raw embedding floats per sample: elevation (first 64) then semantic (last 64)."""
COMMAND_HISTORY = 10
"""commands before each window or transition that the data carries (``previous_controls``); a model with a
command history of n <= this reads the last n"""


def commands_before(history: torch.Tensor, controls: torch.Tensor, n: int) -> torch.Tensor:
    """The ``n`` commands applied before each of ``controls`` ``(..., T, 2)``, oldest first, ``(..., T, n, 2)``:
    the last of ``history`` ``(..., H, 2)`` (the commands before ``controls[..., 0, :]``, H >= n) and then the
    earlier ``controls``."""
    if history.shape[-2] < n or history.shape[:-2] != controls.shape[:-2] or history.shape[-1] != 2:
        raise ValueError(f"a history of {n} commands before controls {tuple(controls.shape)} needs (..., >= {n}, 2) "
                         f"commands, got {tuple(history.shape)}")
    T = controls.shape[-2]
    full = torch.cat([history[..., history.shape[-2] - n:, :], controls], dim=-2)  # (..., n + T, 2)
    return full.unfold(-2, n, 1)[..., :T, :, :].transpose(-1, -2)


class NonFiniteDataError(InputError, ValueError):
    """Adaptation or training data (or a model's outputs on it) contain NaN or Inf."""


def check_finite(name: str, x: torch.Tensor) -> None:
    """Raise :class:`NonFiniteDataError` naming ``name`` if ``x`` has NaN/Inf."""
    bad = ~torch.isfinite(x)
    if bool(bad.any()):
        raise NonFiniteDataError(
            f"{name} contains {int(bad.sum())} non-finite value(s) (NaN/Inf) out of {x.numel()}; "
            "drop those samples before adapting")


@dataclasses.dataclass
class TrajectoryBatch:
    """Windows of F worlds x N trajectories x L steps (see the module docstring)."""

    pose: torch.Tensor  # (F, N, L+1, 6)
    control: torch.Tensor  # (F, N, L, 2)
    embedding: torch.Tensor  # (F, N, L, 128)
    world_ids: torch.Tensor | None = None  # (F,) optional, for logging
    previous_pose: torch.Tensor | None = None  # (F, N, 6) optional: the pose one step before pose[:, :, 0]
    previous_controls: torch.Tensor | None = None  # (F, N, H, 2) optional: the commands before control[:, :, 0]

    def __post_init__(self) -> None:
        F, N, L1, six = self.pose.shape
        if six != 6 or self.control.shape != (F, N, L1 - 1, 2) or \
                self.embedding.shape[:3] != (F, N, L1 - 1) or self.embedding.dim() != 4 or \
                (self.previous_pose is not None and self.previous_pose.shape != (F, N, 6)) or \
                (self.previous_controls is not None and (self.previous_controls.dim() != 4
                                                         or self.previous_controls.shape[:2] != (F, N)
                                                         or self.previous_controls.shape[-1] != 2)):
            raise ValueError(
                f"TrajectoryBatch shapes pose {tuple(self.pose.shape)}, control {tuple(self.control.shape)}, "
                f"embedding {tuple(self.embedding.shape)}, previous_pose "
                f"{None if self.previous_pose is None else tuple(self.previous_pose.shape)}, previous_controls "
                f"{None if self.previous_controls is None else tuple(self.previous_controls.shape)} do not match "
                "(F,N,L+1,6), (F,N,L,2), (F,N,L,E), (F,N,6), (F,N,H,2)")

    @property
    def length(self) -> int:
        return self.control.shape[2]

    def _map(self, fn) -> "TrajectoryBatch":
        return TrajectoryBatch(fn(self.pose), fn(self.control), fn(self.embedding), self.world_ids,
                               None if self.previous_pose is None else fn(self.previous_pose),
                               None if self.previous_controls is None else fn(self.previous_controls))

    def to(self, device: torch.device | str) -> "TrajectoryBatch":
        moved = self._map(lambda t: t.to(device))
        return moved if self.world_ids is None else dataclasses.replace(moved, world_ids=self.world_ids.to(device))

    def select(self, trajectories: slice) -> "TrajectoryBatch":
        return self._map(lambda t: t[:, trajectories])

    def with_history(self, commands: int = 0) -> "TrajectoryBatch":
        """This batch if it has ``previous_pose`` and at least ``commands`` previous commands; else the windows
        without their first s = max(1, ``commands``) transitions, which become the history: pose s - 1 the
        previous pose, controls 0 .. s - 1 the last previous commands (L - s transitions per window; needs
        L > s)."""
        if self.previous_pose is not None and (commands == 0 or (self.previous_controls is not None
                                                                 and self.previous_controls.shape[2] >= commands)):
            return self
        spent = max(1, commands)
        if self.length <= spent:
            raise ValueError(f"windows of {self.length} transitions have no history of {spent} to spare")
        history = self.control[:, :, :spent] if self.previous_controls is None else \
            torch.cat([self.previous_controls, self.control[:, :, :spent]], dim=2)
        return TrajectoryBatch(self.pose[:, :, spent:], self.control[:, :, spent:], self.embedding[:, :, spent:],
                               self.world_ids, self.pose[:, :, spent - 1], history)

    def transitions(self) -> "Transitions":
        """All one-step transitions, per world: fields shaped ``(F, N*L, ·)`` (with ``previous_pose`` and
        ``previous_controls`` ``(F, N*L, H, 2)`` when the batch has them)."""
        F, N, L = self.control.shape[:3]
        previous = None if self.previous_pose is None else \
            torch.cat([self.previous_pose[:, :, None], self.pose[:, :, :-2]], dim=2).reshape(F, N * L, 6)
        commands = None if self.previous_controls is None else \
            commands_before(self.previous_controls, self.control, self.previous_controls.shape[2]).reshape(
                F, N * L, -1, 2)
        return Transitions(
            pose=self.pose[:, :, :-1].reshape(F, N * L, 6),
            control=self.control.reshape(F, N * L, 2),
            embedding=self.embedding.reshape(F, N * L, -1),
            next_pose=self.pose[:, :, 1:].reshape(F, N * L, 6),
            previous_pose=previous,
            previous_controls=commands,
        )


@dataclasses.dataclass
class Transitions:
    """One-step samples ``(x_t, u_t, e_t, x_{t+1})`` for adaptation.

    pose, next_pose ``(..., M, 6)`` world poses; control ``(..., M, 2)``;
    embedding ``(..., M, 128)``; optional previous_pose ``(..., M, 6)``: the
    world pose one step before ``pose`` (equal to it at an episode start), for
    velocity-aware methods; optional previous_controls ``(..., M, H, 2)``: the
    H commands applied before ``control``, oldest first (zeros before an
    episode's first step), for methods with a command history. Leading dims
    ``...`` are independent problems (e.g. worlds): each gets its own
    coefficients.
    """

    pose: torch.Tensor
    control: torch.Tensor
    embedding: torch.Tensor
    next_pose: torch.Tensor
    previous_pose: torch.Tensor | None = None
    previous_controls: torch.Tensor | None = None

    def __post_init__(self) -> None:
        lead = self.pose.shape[:-1]
        if (self.pose.shape[-1] != 6 or self.next_pose.shape != self.pose.shape
                or self.control.shape != (*lead, 2) or self.embedding.shape[:-1] != lead
                or (self.previous_pose is not None and self.previous_pose.shape != self.pose.shape)
                or (self.previous_controls is not None and (self.previous_controls.shape[:-2] != lead
                                                            or self.previous_controls.shape[-1] != 2))):
            raise ValueError(
                f"Transitions shapes pose {tuple(self.pose.shape)}, control {tuple(self.control.shape)}, "
                f"embedding {tuple(self.embedding.shape)}, next_pose {tuple(self.next_pose.shape)}, previous_pose "
                f"{None if self.previous_pose is None else tuple(self.previous_pose.shape)}, previous_controls "
                f"{None if self.previous_controls is None else tuple(self.previous_controls.shape)} do not "
                "match (..., M, 6), (..., M, 2), (..., M, E), (..., M, 6), (..., M, 6), (..., M, H, 2)")

    def __len__(self) -> int:
        return self.pose.shape[-2]

    def _map(self, fn, commands=None) -> "Transitions":
        """``fn`` applied to every field; to previous_controls ``commands`` (default ``fn``), which sees them
        with one more trailing dim."""
        commands = commands or fn
        return Transitions(fn(self.pose), fn(self.control), fn(self.embedding), fn(self.next_pose),
                           None if self.previous_pose is None else fn(self.previous_pose),
                           None if self.previous_controls is None else commands(self.previous_controls))

    def check_finite(self) -> None:
        """Raise ``NonFiniteDataError`` (a ``ValueError``) naming the first non-finite field."""
        for name in ("pose", "control", "embedding", "next_pose", "previous_pose", "previous_controls"):
            if getattr(self, name) is not None:
                check_finite(f"adaptation examples: {name}", getattr(self, name))

    def to(self, device: torch.device | str) -> "Transitions":
        return self._map(lambda t: t.to(device))

    def slice(self, s: slice) -> "Transitions":
        return self._map(lambda t: t[..., s, :], lambda t: t[..., s, :, :])

    def reshape(self, *lead: int) -> "Transitions":
        """The same samples with leading shape ``lead`` (e.g. ``(-1,)`` pools every problem into one)."""
        return self._map(lambda t: t.reshape(*lead, t.shape[-1]), lambda t: t.reshape(*lead, *t.shape[-2:]))

    def problem(self, index: int) -> "Transitions":
        """The samples of one problem of ``(P, M, ·)`` transitions, ``(M, ·)``."""
        return self._map(lambda t: t[index])

    @classmethod
    def cat(cls, parts: list["Transitions"]) -> "Transitions":
        """Samples of ``parts`` concatenated along M (previous poses, and previous commands, kept only if every
        part has them; the commands cut to the shortest history)."""
        fields = {f: torch.cat([getattr(p, f) for p in parts], dim=-2)
                  for f in ("pose", "control", "embedding", "next_pose")}
        if all(p.previous_pose is not None for p in parts):
            fields["previous_pose"] = torch.cat([p.previous_pose for p in parts], dim=-2)
        if all(p.previous_controls is not None for p in parts):
            h = min(p.previous_controls.shape[-2] for p in parts)
            fields["previous_controls"] = torch.cat([p.previous_controls[..., p.previous_controls.shape[-2] - h:, :]
                                                     for p in parts], dim=-3)
        return cls(**fields)

    def last(self, n: int) -> "Transitions":
        return self.slice(slice(max(len(self) - n, 0), None))


ExampleSource = Literal["other-drive", "same-drive", "any"]
EXAMPLE_SOURCES: tuple[str, ...] = ("other-drive", "same-drive", "any")
"""where a world's example windows come from relative to its query windows: ``other-drive`` (examples from one
drive, the queries from the world's other drives: the test's buffer is always from another drive),
``same-drive`` (examples and queries from one drive, every query after every example: the physical experiment's
adapt-then-score), ``any`` (any drive, disjoint windows)"""


@runtime_checkable
class TrajectorySampler(Protocol):
    """Anything that draws :class:`TrajectoryBatch` windows (module docstring).

    Guarantees of ``sample(F, N, L, generator, examples, source)``: F distinct
    worlds; N windows of L consecutive transitions each, pairwise disjoint in
    time within a world (no shared transition; a sampler that cannot find N
    disjoint windows in enough worlds raises ``InputError`` naming its split and
    the worlds); the first ``examples`` windows of a world come from where
    ``source`` says (:data:`EXAMPLE_SOURCES`) relative to the other N - examples
    (the queries); deterministic given the generator's state, which is the only
    randomness.
    """

    @property
    def num_worlds(self) -> int:
        """Distinct worlds this sampler draws from (>= the num_worlds asked per batch)."""
        ...

    def sample(self, num_worlds: int, num_trajectories: int, length: int, generator: torch.Generator,
               examples: int = 0, source: ExampleSource = "any") -> TrajectoryBatch:
        ...


@dataclasses.dataclass
class SamplerSplits:
    """Disjoint world splits of one data source."""

    train: TrajectorySampler
    validation: TrajectorySampler
    description: dict = dataclasses.field(default_factory=dict)
