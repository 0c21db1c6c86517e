"""VertiAdaptor: a function encoder over neural-ODE basis functions (paper section III-C/D).

Model input (24, DESIGN.md section 2) for basis network g_i:

    [s (6), e_elev (8), e_sem (8), steer, speed]      (normalised controls)

where ``s`` is the ODE state: the vehicle pose in the gravity-aligned body
frame *fixed at the start of the step* (origin at the vehicle, x along the
heading at time t, z up). At the start of the step s(0) = [0, 0, 0, roll_t,
pitch_t, 0], i.e. exactly the paper's input ``[0, 0, 0, roll, pitch, 0, ...]``;
inside the step (RK4 stages) s holds the partial motion since t, so g_i sees
how far it has moved. g_i outputs ds/dt. The control and the embeddings are
held over the step. Each basis is integrated separately (its own RK4 stages),
and the increment

    G_i = s_i(dt) - s_i(0) = [dx, dy, dz, droll, dpitch, dyaw]

is exactly the body-frame delta of ``frames.world_to_body_delta`` (position
change rotated by -yaw_t, angle differences), so the next world pose is
``compose_body_delta(pose_t, sum_i alpha_i G_i)`` and roll_{t+1} = roll_t +
droll.

Networks output rates in units of sigma/dt (``normalization.py``), so G_i/sigma
is O(1); least squares and the training loss work on G/sigma and y/sigma.

Embeddings: raw 128 floats (64 elevation, then 64 semantic) are normalised and
compressed per modality by a 3-layer MLP 64 -> h_e -> h_e -> 8, trained with
the bases. ``use_elevation=False`` / ``use_semantic=False`` drop a modality by
feeding zeros in its 8 inputs (the compressor is not built); the input stays
24-wide so the architecture and the FLOPs are identical across ablations.
"""

from __future__ import annotations

import collections
import dataclasses
import math

import torch
from torch import nn

from ..frames import world_to_body_delta
from .basis import StackedMLP
from .data import EMBED_DIM, RAW_EMBED_DIM, Transitions
from .least_squares import GramAccumulator, check_finite
from .normalization import NormalizerStats
from .predictor import DeltaPredictor
from .rk4 import rk4_increment

STATE_DIM = 6
COMPRESSED_DIM = 8
INPUT_DIM = STATE_DIM + 2 * COMPRESSED_DIM + 2  # 24


@dataclasses.dataclass
class VAConfig:
    """Architecture and adaptation settings (defaults: the paper's)."""

    k: int = 24
    """number of basis functions"""
    hidden: int | None = None
    """hidden width; None: floor(64 sqrt(k)) (313 for k = 24)"""
    hidden_layers: int = 4
    embed_hidden: int = 64
    """hidden width of the 64 -> 8 embedding compressors"""
    use_elevation: bool = True
    use_semantic: bool = True
    dt_s: float = 0.1
    ridge: float = 1e-3
    """lambda of the ridge least squares"""
    example_batch_size: int = 256
    """samples per chunk when accumulating the Gram matrix"""
    adaptive: bool = True
    """False: no-adaptation ablation, coefficients are one trained vector (a single neural ODE)"""
    seed: int = 0
    """initialisation seed"""

    @property
    def hidden_dim(self) -> int:
        return self.hidden if self.hidden is not None else int(math.floor(64 * math.sqrt(self.k)))

    @property
    def layer_sizes(self) -> list[int]:
        return [INPUT_DIM] + [self.hidden_dim] * self.hidden_layers + [STATE_DIM]


def _compressor(hidden: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(EMBED_DIM, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                         nn.Linear(hidden, COMPRESSED_DIM))


class VA(nn.Module):
    """The VertiAdaptor model: k neural-ODE bases + embedding compressors + normaliser.

    ``adapt(examples)`` returns an :class:`AdaptedVA` (the shared predictor
    interface); ``coefficients`` / ``predict_delta`` are the differentiable
    pieces the trainer uses.
    """

    def __init__(self, config: VAConfig | None = None, stats: NormalizerStats | None = None):
        super().__init__()
        self.config = config = config or VAConfig()
        if config.k < 1 or config.dt_s <= 0 or config.ridge < 0:
            raise ValueError(f"invalid VAConfig {config}")
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            self.basis = StackedMLP(config.k, config.layer_sizes)
            self.elevation_encoder = _compressor(config.embed_hidden) if config.use_elevation else None
            self.semantic_encoder = _compressor(config.embed_hidden) if config.use_semantic else None
        self.fixed_alpha = None if config.adaptive else nn.Parameter(torch.ones(config.k))
        self.register_buffer("embedding_mean", torch.zeros(RAW_EMBED_DIM))
        self.register_buffer("embedding_std", torch.ones(RAW_EMBED_DIM))
        self.register_buffer("control_mean", torch.zeros(2))
        self.register_buffer("control_std", torch.ones(2))
        self.register_buffer("delta_scale", torch.ones(STATE_DIM))
        self.register_buffer("alpha_prior", torch.full((config.k,), 1.0 / config.k))
        """coefficients used before any adaptation data: running mean of the training worlds' alphas"""
        self.set_stats(stats or NormalizerStats.identity(RAW_EMBED_DIM))
        expected = self.expected_num_parameters(config)
        if self.num_parameters() != expected:  # parameter counts checked at construction (STYLE.md)
            raise AssertionError(f"VA has {self.num_parameters()} parameters, expected {expected}")

    # ----------------------------------------------------------------- bookkeeping
    @staticmethod
    def expected_num_parameters(config: VAConfig) -> int:
        s = config.layer_sizes
        n = config.k * sum(i * o + o for i, o in zip(s[:-1], s[1:]))
        h = config.embed_hidden
        comp = EMBED_DIM * h + h + h * h + h + h * COMPRESSED_DIM + COMPRESSED_DIM
        n += comp * (int(config.use_elevation) + int(config.use_semantic))
        return n + (0 if config.adaptive else config.k)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def set_stats(self, stats: NormalizerStats) -> None:
        with torch.no_grad():
            for name in ("embedding_mean", "embedding_std", "control_mean", "control_std", "delta_scale"):
                buf = getattr(self, name)
                buf.copy_(torch.tensor(getattr(stats, name), dtype=buf.dtype))

    def stats(self) -> NormalizerStats:
        return NormalizerStats(*(getattr(self, n).tolist() for n in (
            "embedding_mean", "embedding_std", "control_mean", "control_std", "delta_scale")))

    # ----------------------------------------------------------------- forward pieces
    def context(self, control: torch.Tensor, embedding: torch.Tensor) -> torch.Tensor:
        """Held inputs ``(..., 18)`` = [e_elev (8), e_sem (8), steer, speed] (normalised)."""
        if embedding.shape[-1] != RAW_EMBED_DIM or control.shape[-1] != 2:
            raise ValueError(f"expected control (..., 2) and embedding (..., {RAW_EMBED_DIM}), got "
                             f"{tuple(control.shape)}, {tuple(embedding.shape)}")
        e = (embedding - self.embedding_mean) / self.embedding_std
        zeros = e.new_zeros(*e.shape[:-1], COMPRESSED_DIM)
        ee = self.elevation_encoder(e[..., :EMBED_DIM]) if self.elevation_encoder is not None else zeros
        es = self.semantic_encoder(e[..., EMBED_DIM:]) if self.semantic_encoder is not None else zeros
        u = (control - self.control_mean) / self.control_std
        return torch.cat([ee, es, u], dim=-1)

    def basis_increments(self, pose: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor) -> torch.Tensor:
        """G_i / sigma for every basis: pose ``(..., 6)``, control ``(..., 2)``, embedding ``(..., 128)``
        -> ``(..., k, 6)`` (one RK4 step of each g_i, in units of the target scale)."""
        lead = pose.shape[:-1]
        if pose.shape[-1] != STATE_DIM or control.shape[:-1] != lead or embedding.shape[:-1] != lead:
            raise ValueError(f"pose {tuple(pose.shape)}, control {tuple(control.shape)}, embedding "
                             f"{tuple(embedding.shape)} do not share leading dims")
        k, dt = self.config.k, self.config.dt_s
        ctx = self.context(control, embedding).reshape(-1, INPUT_DIM - STATE_DIM)  # (B, 18)
        B = ctx.shape[0]
        pre = self.basis.first_layer_partial(ctx, STATE_DIM)  # (k, B, h): held inputs, computed once
        s0 = pose.new_zeros(B, STATE_DIM)
        s0[:, 3:5] = pose.reshape(B, STATE_DIM)[:, 3:5]
        rate_scale = self.delta_scale / dt

        def g(s: torch.Tensor) -> torch.Tensor:  # (k, B, 6) -> ds/dt (k, B, 6)
            return self.basis(s, first_pre=pre) * rate_scale

        G = rk4_increment(g, s0.expand(k, B, STATE_DIM), dt) / self.delta_scale  # (k, B, 6)
        return G.transpose(0, 1).reshape(*lead, k, STATE_DIM)

    def normalized_targets(self, pose: torch.Tensor, next_pose: torch.Tensor) -> torch.Tensor:
        """y / sigma: the body-frame delta between world poses, ``(..., 6)``."""
        return world_to_body_delta(pose, next_pose) / self.delta_scale

    def coefficients(self, examples: Transitions, batch_size: int | None = None) -> torch.Tensor:
        """alpha* ``(..., k)`` from examples ``(..., M, ·)`` (differentiable; chunked over M)."""
        if self.fixed_alpha is not None:
            return self.fixed_alpha.expand(*examples.pose.shape[:-2], self.config.k)
        if len(examples) < 1:
            raise ValueError("adaptation needs at least one example transition")
        cap = batch_size or self.config.example_batch_size
        chunks = -(-len(examples) // cap)
        step = -(-len(examples) // chunks)  # balanced chunks of at most ``cap`` samples (281 -> 141 + 140)
        acc = GramAccumulator()
        for s in range(0, len(examples), step):
            ex = examples.slice(slice(s, s + step))
            acc.add(self.basis_increments(ex.pose, ex.control, ex.embedding),
                    self.normalized_targets(ex.pose, ex.next_pose))
        return acc.solve(self.config.ridge)

    def predict_delta(self, pose: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor,
                      alpha: torch.Tensor) -> torch.Tensor:
        """Body-frame delta ``(..., 6)`` = sigma * sum_i alpha_i G_i/sigma.

        alpha ``(P..., k)`` holds one coefficient vector per leading problem
        index: it applies to poses ``(P..., B..., 6)`` (e.g. alpha ``(F, k)``
        from ``F`` worlds' examples and poses ``(F, B, 6)``; alpha ``(k,)`` for all).
        """
        G = self.basis_increments(pose, control, embedding)
        extra = G.dim() - 1 - alpha.dim()
        if extra < 0 or alpha.shape[:-1] != G.shape[:alpha.dim() - 1]:
            raise ValueError(f"alpha {tuple(alpha.shape)} does not lead the pose batch {tuple(pose.shape)}")
        a = alpha.to(G.dtype).reshape(*alpha.shape[:-1], *([1] * extra), alpha.shape[-1])
        return torch.einsum("...k,...kd->...d", a.expand(*G.shape[:-1]), G) * self.delta_scale

    # ----------------------------------------------------------------- adaptation
    @torch.no_grad()
    def adapt(self, examples: Transitions, batch_size: int | None = None) -> "AdaptedVA":
        """VA*: coefficients from ``examples`` (any M >= 1), as an :class:`AdaptedVA`.

        Raises ``ValueError`` (``NonFiniteDataError``) if an example field is
        non-finite and ``ValueError`` if the basis outputs on them are. A
        buffer of identical samples is fine: the ridge term keeps the Gram
        matrix positive definite and alpha is the ridge solution.
        """
        examples.check_finite()
        dev = self.delta_scale.device
        alpha = self.coefficients(examples.to(dev), batch_size)
        check_finite("coefficients (basis outputs on the examples are non-finite)", alpha)
        return AdaptedVA(self, alpha)

    def prior(self) -> "AdaptedVA":
        """The predictor before any adaptation data (mean coefficients of the training worlds)."""
        alpha = self.fixed_alpha.detach() if self.fixed_alpha is not None else self.alpha_prior
        return AdaptedVA(self, alpha.clone())


class AdaptedVA(DeltaPredictor):
    """A VA with fixed coefficients alpha ``(k,)``, or ``(P..., k)`` for states ``(P..., B..., 6)``.

    ``bf16=True`` evaluates the bases under CPU/CUDA bfloat16 autocast (for
    MPPI rollouts; see benchmarks/basis_throughput.py for the accuracy cost).
    """

    def __init__(self, model: VA, alpha: torch.Tensor, bf16: bool = False):
        self.model, self.alpha, self.bf16 = model, alpha, bf16

    def with_bf16(self, enabled: bool = True) -> "AdaptedVA":
        return AdaptedVA(self.model, self.alpha, enabled)

    def predict_delta(self, state: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor) -> torch.Tensor:
        dev = self.model.delta_scale.device
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=self.bf16):
            out = self.model.predict_delta(state.to(dev), control.to(dev), embedding.to(dev), self.alpha)
        return out.to(state.dtype if state.is_floating_point() else torch.float32)


class OnlineAdapter:
    """VA-dagger: re-adapt periodically from the most recent samples.

    ``observe`` one transition at a time (10 Hz); every ``period`` observations
    alpha is recomputed from the last ``window`` samples (defaults: 50 and 50,
    i.e. the last 5 s every 5 s). Before the first adaptation -- which happens
    as soon as ``min_samples`` are buffered -- ``predictor`` is ``model.prior()``.
    A transition with NaN/Inf is dropped (counted in ``skipped``) rather than
    raising inside a control loop; ``VA.adapt`` itself raises on such data.
    """

    def __init__(self, model: VA, window: int = 50, period: int = 50, min_samples: int = 10):
        if window < 1 or period < 1 or not 1 <= min_samples <= window:
            raise ValueError(f"need window >= 1, period >= 1, 1 <= min_samples <= window; got "
                             f"{window}, {period}, {min_samples}")
        self.model, self.window, self.period, self.min_samples = model, window, period, min_samples
        self.buffer: collections.deque = collections.deque(maxlen=window)
        self.predictor: AdaptedVA = model.prior()
        self.adaptations = 0
        self.skipped = 0
        self._since = 0

    def observe(self, pose: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor,
                next_pose: torch.Tensor) -> bool:
        """Add one transition ((6,), (2,), (128,), (6,)); returns True if alpha was recomputed."""
        sample = tuple(torch.as_tensor(t, dtype=torch.float32).reshape(-1) for t in
                       (pose, control, embedding, next_pose))
        if not all(bool(torch.isfinite(t).all()) for t in sample):
            self.skipped += 1
            return False
        self.buffer.append(sample)
        self._since += 1
        due = self._since >= self.period if self.adaptations else len(self.buffer) >= self.min_samples
        if due:
            self.readapt()
        return due

    def examples(self) -> Transitions:
        cols = list(zip(*self.buffer))
        return Transitions(*(torch.stack(c) for c in cols))

    def readapt(self) -> AdaptedVA:
        self.predictor = self.model.adapt(self.examples())
        self.adaptations += 1
        self._since = 0
        return self.predictor
