"""What every method conditions on, held as one member by VA and the baselines alike.

The model input (24, docs/design.md section 2) is ``[s (6), held (18)]``, where the
ODE state / pose part ``s`` starts at ``[0, 0, 0, roll_t, pitch_t, 0]`` and the
held inputs are ``[e_elev (8), e_sem (8), steer, speed]``, constant over a
step. :class:`Conditioning` turns raw inputs into those pieces:

* the raw 128 embedding floats (64 elevation, then 64 semantic) are
  standardised and compressed per modality by a 3-layer MLP
  ``64 -> h_e -> h_e -> 8`` (trained with the model); a modality switched off
  feeds zeros in its 8 inputs and builds no compressor, so the input stays 24
  wide and architectures and FLOPs are identical across ablations;
* the controls are standardised;
* targets and losses are measured in units of the target scale sigma
  (``delta_scale``, see ``normalization.py``).

The normaliser statistics are buffers (they travel in the safetensors
checkpoint) and plain numbers in the model's JSON (:meth:`Conditioning.stats`).

What a model conditions on is one set of settings, :class:`ConditioningConfig`,
that VA's and every baseline's config extend, so a method and its baselines
differ in their dynamics model only, never in their inputs. Its history
option, ``motion_input``, adds the body-frame delta of the step *before* the
transition, ``world_to_body_delta(pose_{t-1}, pose_t) / sigma`` (the frame and
units of the outputs), held over the step after the 18 (input 30): the paper's
state is pose only, so a model cannot see how fast the vehicle already moves,
nor anything a latency, a servo lag or a torque limit leaves in the motion. In
a rollout (``predictor.DeltaPredictor.rollout``) the previous pose of step
t + 1 is the *predicted* pose of step t, so the rollout stays open loop from
the start state and the pose before it. The registry names a method with it
on ``<method>-vel`` (``va-vel``, ``mlp-vel``, ``node-vel``, ``maml-vel``).

The second history option, ``command_history = n``, adds the n commands
applied *before* the transition's own, oldest first, ``(..., n, 2)``,
standardised with the control statistics like the current command and held
after the 18 (and after the 6 motion inputs with ``motion_input``): input
width ``24 + 6 * motion_input + 2 n``. The robots' latency delays the command
and their steering servo low-passes it, so the motion of a step depends on the
commands before it, which neither the pose nor the previous motion carries.
Before a drive's first step the commands are zeros (the robot starts at rest
under a zero command, the value the simulator's latency queue starts with).
The data carries ``dataset.contract.COMMAND_HISTORY`` commands before every
transition (``previous_controls``); a model reads the last n (fewer, or none,
is a ``ValueError`` naming the method, :func:`history_source`). In a rollout
the commands before step t + j are the rollout's own earlier controls and,
before its start, the given history (``contract.commands_before``), so it stays
open loop from its start state and history. The registry names a method with
both options (:data:`HISTORY_COMMANDS` commands) ``<method>-hist``
(``va-hist``, ``mlp-hist``, ``node-hist``, ``maml-hist``).
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from ..control import DT_S
from ..dataset.contract import COMMAND_HISTORY, EMBED_DIM, RAW_EMBED_DIM
from ..errors import ConfigError
from ..frames import world_to_body_delta
from .normalization import NormalizerStats

STATE_DIM = 6
"""ODE state / pose part of the input, and the output: ``[dx, dy, dz, droll, dpitch, dyaw]``"""
COMPRESSED_DIM = 8
"""compressed embedding floats per modality"""
HELD_DIM = 2 * COMPRESSED_DIM + 2
"""held inputs: [e_elev (8), e_sem (8), steer, speed]"""
INPUT_DIM = STATE_DIM + HELD_DIM
"""24"""
MOTION_DIM = STATE_DIM
"""velocity-aware methods: the previous step's body-frame delta / sigma, held after the 18 (input 30)"""

VELOCITY_AWARE = {"motion_input": True}
"""the registry's ``-vel`` setting of a method (``registry.py``)"""
HISTORY_COMMANDS = 2
"""commands before the step that the ``-hist`` methods read: the family's control latency is up to one step
(one for the held-out robot) and its steering servo lag up to 0.15 s, 1.5 steps (``sim.robots.FAMILY_RANGES``)"""
HISTORY_AWARE = {"motion_input": True, "command_history": HISTORY_COMMANDS}
"""the registry's ``-hist`` setting of a method: the previous step's motion and the commands before the step"""


@dataclasses.dataclass
class ConditioningConfig:
    """What a model conditions on (module docstring), shared by VA and every baseline."""

    embed_hidden: int = 64
    """hidden width of the 64 -> 8 embedding compressors"""
    use_elevation: bool = True
    """condition on the elevation code (off: zeros, the ablation)"""
    use_semantic: bool = True
    """condition on the semantic code (off: zeros, the ablation)"""
    dt_s: float = DT_S
    """model step, s"""
    motion_input: bool = False
    """history: the previous step's body motion as 6 more inputs (the velocity-aware state, the ``-vel``
    methods); False: the paper's pose-only state"""
    command_history: int = 0
    """history: the n commands applied before the step as 2 n more inputs, oldest first (``-hist``: 2, with
    ``motion_input``); 0: none"""

    def __post_init__(self) -> None:
        if self.embed_hidden < 1 or not self.dt_s > 0 or isinstance(self.command_history, bool) \
                or not isinstance(self.command_history, int) or not 0 <= self.command_history <= COMMAND_HISTORY:
            raise ConfigError(f"invalid {type(self).__name__}: need embed_hidden >= 1, dt_s > 0 and an integer "
                              f"0 <= command_history <= {COMMAND_HISTORY}, got embed_hidden={self.embed_hidden}, "
                              f"dt_s={self.dt_s}, command_history={self.command_history!r}")

    @property
    def input_dim(self) -> int:
        """Network input width: 24, + 6 with ``motion_input``, + 2 n with ``command_history = n``."""
        return INPUT_DIM + MOTION_DIM * int(self.motion_input) + 2 * self.command_history

    @property
    def reads_history(self) -> bool:
        """The inputs reach before the transition (``motion_input`` or ``command_history``): windows then need
        the pose and commands before them (``TrajectoryBatch.with_history``)."""
        return self.motion_input or self.command_history > 0

    def conditioning(self, stats: NormalizerStats | None = None) -> "Conditioning":
        """The :class:`Conditioning` module of these settings."""
        return Conditioning(self.embed_hidden, self.use_elevation, self.use_semantic, stats)


class ReadsConditioning:
    """What a model of a :class:`ConditioningConfig` (``self.config``) reads before the step, as the
    ``Predictor`` and ``Adaptable`` interfaces ask: the previous step's motion (``-vel``, ``-hist``) and the
    commands before the step (``-hist``); every call then takes previous poses and commands."""

    config: ConditioningConfig

    @property
    def motion_input(self) -> bool:
        return self.config.motion_input

    @property
    def command_history(self) -> int:
        return self.config.command_history


_STAT_BUFFERS = ("embedding_mean", "embedding_std", "control_mean", "control_std", "delta_scale")


def motion_source(motion_input: bool, previous_pose: torch.Tensor | None, method: str) -> torch.Tensor | None:
    """The previous poses a model reads: None for a pose-only model (it ignores them); for a velocity-aware
    one (``motion_input``) the poses themselves, which it needs (``ValueError`` naming ``method`` if None)."""
    if not motion_input:
        return None
    if previous_pose is None:
        raise ValueError(f"{method} reads the previous step's motion: pass previous poses "
                         "(Transitions.previous_pose, TrajectoryBatch.with_history)")
    return previous_pose


def history_source(command_history: int, previous_controls: torch.Tensor | None,
                   method: str) -> torch.Tensor | None:
    """The commands before each transition a model reads: None for ``command_history = 0`` (it ignores them);
    else the last n of ``previous_controls`` ``(..., H, 2)``, ``(..., n, 2)``, which it needs (``ValueError``
    naming ``method`` if None or H < n)."""
    if not command_history:
        return None
    if previous_controls is None or previous_controls.dim() < 2 or previous_controls.shape[-2] < command_history:
        got = "none" if previous_controls is None else f"{tuple(previous_controls.shape)}"
        raise ValueError(f"{method} reads the {command_history} commands before each step: pass at least "
                         f"{command_history} previous commands (..., {command_history}, 2) (Transitions."
                         f"previous_controls, TrajectoryBatch.with_history), got {got}")
    return previous_controls[..., previous_controls.shape[-2] - command_history:, :]


def compressor_parameters(embed_hidden: int) -> int:
    """Parameters of one ``64 -> h -> h -> 8`` compressor."""
    h = embed_hidden
    return EMBED_DIM * h + h + h * h + h + h * COMPRESSED_DIM + COMPRESSED_DIM


def _compressor(hidden: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(EMBED_DIM, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                         nn.Linear(hidden, COMPRESSED_DIM))


class Conditioning(nn.Module):
    """Embedding compressors + normaliser: raw (pose, control, embedding) -> the network's inputs."""

    def __init__(self, embed_hidden: int, use_elevation: bool = True, use_semantic: bool = True,
                 stats: NormalizerStats | None = None):
        super().__init__()
        self.elevation_encoder = _compressor(embed_hidden) if use_elevation else None
        self.semantic_encoder = _compressor(embed_hidden) if use_semantic else None
        for name, size, value in (("embedding_mean", RAW_EMBED_DIM, 0.0), ("embedding_std", RAW_EMBED_DIM, 1.0),
                                  ("control_mean", 2, 0.0), ("control_std", 2, 1.0),
                                  ("delta_scale", STATE_DIM, 1.0)):
            self.register_buffer(name, torch.full((size,), value))
        self.set_stats(stats or NormalizerStats.identity(RAW_EMBED_DIM))

    @staticmethod
    def expected_num_parameters(embed_hidden: int, use_elevation: bool, use_semantic: bool) -> int:
        return compressor_parameters(embed_hidden) * (int(use_elevation) + int(use_semantic))

    def set_stats(self, stats: NormalizerStats) -> None:
        with torch.no_grad():
            for name in _STAT_BUFFERS:
                buf = getattr(self, name)
                buf.copy_(torch.tensor(getattr(stats, name), dtype=buf.dtype))

    def stats(self) -> NormalizerStats:
        return NormalizerStats(*(getattr(self, n).tolist() for n in _STAT_BUFFERS))

    def held_inputs(self, control: torch.Tensor, embedding: torch.Tensor) -> torch.Tensor:
        """``(..., 18)`` = [e_elev (8), e_sem (8), steer, speed] (normalised) from control ``(..., 2)``
        and raw embedding ``(..., 128)``."""
        if embedding.shape[-1] != RAW_EMBED_DIM or control.shape[-1] != 2:
            raise ValueError(f"expected control (..., 2) and embedding (..., {RAW_EMBED_DIM}), got "
                             f"{tuple(control.shape)}, {tuple(embedding.shape)}")
        e = (embedding - self.embedding_mean) / self.embedding_std
        zeros = e.new_zeros(*e.shape[:-1], COMPRESSED_DIM)
        ee = self.elevation_encoder(e[..., :EMBED_DIM]) if self.elevation_encoder is not None else zeros
        es = self.semantic_encoder(e[..., EMBED_DIM:]) if self.semantic_encoder is not None else zeros
        u = (control - self.control_mean) / self.control_std
        return torch.cat([ee, es, u], dim=-1)

    def inputs(self, pose: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor,
               previous_pose: torch.Tensor | None = None, previous_controls: torch.Tensor | None = None):
        """Flattened network inputs for poses ``(..., 6)``: returns the leading shape ``...``, the held
        inputs ``(B, 18)`` and the start state ``s(0) = [0, 0, 0, roll, pitch, 0]`` ``(B, 6)``.

        With ``previous_pose`` ``(..., 6)`` (velocity-aware methods) 6 more held inputs follow the 18: the
        previous step's motion ``world_to_body_delta(previous_pose, pose) / sigma``, in the same
        gravity-aligned frame and units as the deltas. With ``previous_controls`` ``(..., n, 2)`` (the
        commands before the step, oldest first) 2 n more follow: those commands standardised like the
        current one, flattened oldest first."""
        lead = pose.shape[:-1]
        if pose.shape[-1] != STATE_DIM or control.shape[:-1] != lead or embedding.shape[:-1] != lead \
                or (previous_pose is not None and previous_pose.shape != pose.shape) \
                or (previous_controls is not None and (previous_controls.shape[:-2] != lead
                                                       or previous_controls.shape[-1] != 2)):
            raise ValueError(f"pose {tuple(pose.shape)}, control {tuple(control.shape)}, embedding "
                             f"{tuple(embedding.shape)}, previous pose "
                             f"{None if previous_pose is None else tuple(previous_pose.shape)}, previous controls "
                             f"{None if previous_controls is None else tuple(previous_controls.shape)} do not "
                             "share leading dims")
        held = self.held_inputs(control, embedding).reshape(-1, HELD_DIM)
        if previous_pose is not None:
            motion = world_to_body_delta(previous_pose, pose) / self.delta_scale
            held = torch.cat([held, motion.reshape(-1, MOTION_DIM)], dim=-1)
        if previous_controls is not None:
            commands = (previous_controls - self.control_mean) / self.control_std
            held = torch.cat([held, commands.reshape(-1, 2 * commands.shape[-2])], dim=-1)
        s0 = pose.new_zeros(held.shape[0], STATE_DIM)
        s0[:, 3:5] = pose.reshape(-1, STATE_DIM)[:, 3:5]
        return lead, held, s0

    def normalized_targets(self, pose: torch.Tensor, next_pose: torch.Tensor) -> torch.Tensor:
        """y / sigma: the body-frame delta between world poses, ``(..., 6)``."""
        return world_to_body_delta(pose, next_pose) / self.delta_scale
