"""VertiAdaptor: a function encoder over neural-ODE basis functions (paper section III-C/D).

Model input (24, docs/design.md section 2) for basis network g_i:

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

Embeddings, controls and the target scale go through the
:class:`~.conditioning.Conditioning` member that VA shares with the baselines.

Training (:class:`VAObjective`, paper Algorithm 1): per world of a batch,
alpha* from all one-step transitions of the first N_ex windows
(differentiable ridge least squares), then S rollouts of T_pred steps on each
of the N_q remaining windows with alpha*, loss = the sigma-weighted pose error
(``losses.py``; the paper sums, the mean keeps the learning rate independent
of F, N_q, S). Controls and embeddings of a rollout are the logged ones (the
terrain cannot be re-queried at a predicted pose from a dataset). Before
every validation (so also at the end of training) the prior coefficients
are refitted by least squares on pooled transitions of the training worlds
(:meth:`VA.fit_prior`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from typing import Literal

import torch
from torch import nn

from ...dataset.contract import TrajectoryBatch, TrajectorySampler, Transitions, check_finite
from ...devices import Precision, precision_autocast, resolve_precision
from ...errors import ConfigError, DegenerateDataError, InputError
from ..adaptation.least_squares import ACCUMULATE_DTYPE, GramAccumulator, ridge_cv, ridge_solve, windowed_solutions
from ..adaptation.rollout_fit import RolloutWindows, gauss_newton_alpha
from ..adaptation.settings import VAAdaptation
from ..basis import StackedMLP
from ..conditioning import STATE_DIM, Conditioning, ConditioningConfig, ReadsConditioning, history_source, motion_source
from ..config import TrainConfig
from ..losses import Objective, history_query_windows, query_windows, rollout_errors, weighted_loss
from ..normalization import NormalizerStats
from ..predictor import DeltaPredictor, adapting_view
from ..rk4 import rk4_increment
from ..tuning_grids import RIDGE_LAMBDAS


@dataclasses.dataclass
class VAConfig(ConditioningConfig):
    """Architecture and adaptation settings (defaults: the paper's); the inputs are the shared
    :class:`~.conditioning.ConditioningConfig` (``motion_input``: VA-vel; with ``command_history``: VA-hist)."""

    k: int = 24
    """number of basis functions"""
    hidden: int | None = None
    """hidden width; None: floor(64 sqrt(k)) (313 for k = 24)"""
    hidden_layers: int = 4
    """hidden layers of each basis network"""
    ridge: float = 1e-3
    """lambda of the ridge least squares of training (its mean form, ``least_squares.py``)"""
    example_batch_size: int = 256
    """samples per chunk when accumulating the Gram matrix"""
    adaptive: bool = True
    """False: no-adaptation ablation, coefficients are one trained vector (a single neural ODE)"""
    basis_norm_reg: float = 0.0
    """weight of the FunctionEncoder library's basis-norm regulariser, mean_i (<G_i, G_i> - 1)^2 (0: off)"""
    adaptation: VAAdaptation = dataclasses.field(default_factory=VAAdaptation)
    """test-time adaptation settings (``adaptation_config.py``): ridge, centre, rule, rollout iterations"""
    ls_weighting: Literal["sigma", "pose"] = "sigma"
    """the least squares' weight per DoF (training, adaptation, the prior fit and RLS): sigma (each DoF's
    residual in units of its target scale, so z, roll and pitch count as much as x and y) or pose (the raw
    body-frame delta in m and rad, the weighting of the pose MSE the evaluation reports)"""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.ls_weighting not in ("sigma", "pose"):
            raise ConfigError(f"ls_weighting must be 'sigma' or 'pose', got {self.ls_weighting!r}")
        if not isinstance(self.adaptation, VAAdaptation):
            raise ConfigError(f"adaptation must be a VAAdaptation, got {type(self.adaptation).__name__}",
                              field="adaptation")
        if self.k < 1 or self.ridge < 0 or self.hidden_layers < 1 \
                or (self.hidden is not None and self.hidden < 1) or self.example_batch_size < 1 \
                or self.basis_norm_reg < 0:
            raise ConfigError(f"invalid VAConfig: need k, hidden, hidden_layers, example_batch_size >= 1, ridge, "
                              f"basis_norm_reg >= 0; got {self}")

    @classmethod
    def preset(cls, name: str) -> "VAConfig":
        """``paper``: k = 24 (h = 313). ``demo``: k = 12 (h = 221). ``tiny``: k = 6, h = 48."""
        if name == "paper":
            return cls()
        if name == "demo":
            return cls(k=12)
        if name == "tiny":
            return cls(k=6, hidden=48, embed_hidden=32)
        raise ConfigError(f"unknown preset {name!r} (tiny, demo, paper)")

    @property
    def adaptation_ridge(self) -> float:
        """lambda of test-time adaptation (VA*, RLS), the one place it is resolved: ``adaptation.ridge``, or the
        training ``ridge`` when None."""
        return self.ridge if self.adaptation.ridge is None else self.adaptation.ridge

    @property
    def hidden_dim(self) -> int:
        return self.hidden if self.hidden is not None else int(math.floor(64 * math.sqrt(self.k)))

    @property
    def layer_sizes(self) -> list[int]:
        return [self.input_dim] + [self.hidden_dim] * self.hidden_layers + [STATE_DIM]


class VA(ReadsConditioning, nn.Module):
    """The VertiAdaptor model: k neural-ODE bases + embedding compressors + normaliser.

    ``adapt(examples)`` returns an :class:`AdaptedVA` (the shared predictor
    interface); ``coefficients`` / ``predict_delta`` are the differentiable
    pieces the trainer uses.
    """

    def __init__(self, config: VAConfig | None = None, stats: NormalizerStats | None = None):
        super().__init__()
        self.config = config = config or VAConfig()
        self.basis = StackedMLP(config.k, config.layer_sizes)
        self.conditioning = config.conditioning(stats)
        self.fixed_alpha = None if config.adaptive else nn.Parameter(torch.ones(config.k))
        self.register_buffer("alpha_prior", torch.full((config.k,), 1.0 / config.k))
        """coefficients used before any adaptation data: least squares on pooled training transitions"""
        expected = self.expected_num_parameters(config)
        if self.num_parameters() != expected:  # parameter counts checked at construction (docs/design.md section 2)
            raise AssertionError(f"VA has {self.num_parameters()} parameters, expected {expected}")

    # ----------------------------------------------------------------- bookkeeping
    @staticmethod
    def expected_num_parameters(config: VAConfig) -> int:
        s = config.layer_sizes
        n = config.k * sum(i * o + o for i, o in zip(s[:-1], s[1:]))
        n += Conditioning.expected_num_parameters(config.embed_hidden, config.use_elevation, config.use_semantic)
        return n + (0 if config.adaptive else config.k)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    @property
    def delta_scale(self) -> torch.Tensor:
        """Target scale sigma ``(6,)``."""
        return self.conditioning.delta_scale

    # ----------------------------------------------------------------- forward pieces
    def basis_increments(self, pose: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor,
                         previous_pose: torch.Tensor | None = None,
                         previous_controls: torch.Tensor | None = None) -> torch.Tensor:
        """G_i / sigma for every basis: pose ``(..., 6)``, control ``(..., 2)``, embedding ``(..., 128)``
        (and, velocity-aware, previous pose ``(..., 6)``; with a command history, previous commands
        ``(..., C, 2)``) -> ``(..., k, 6)`` (one RK4 step of each g_i, in units of the target scale)."""
        k, dt = self.config.k, self.config.dt_s
        name = type(self).__name__
        previous = motion_source(self.motion_input, previous_pose, name)
        commands = history_source(self.command_history, previous_controls, name)
        lead, held, s0 = self.conditioning.inputs(pose, control, embedding, previous, commands)  # (B, input - 6)
        B = held.shape[0]
        pre = self.basis.first_layer_partial(held, STATE_DIM)  # (k, B, h): held inputs, computed once
        rate_scale = self.delta_scale / dt

        def g(s: torch.Tensor) -> torch.Tensor:  # (k, B, 6) -> ds/dt (k, B, 6)
            return self.basis(s, first_pre=pre) * rate_scale

        G = rk4_increment(g, s0.expand(k, B, STATE_DIM), dt) / self.delta_scale  # (k, B, 6)
        return G.transpose(0, 1).reshape(*lead, k, STATE_DIM)

    def coefficients(self, examples: Transitions, batch_size: int | None = None) -> torch.Tensor:
        """alpha* ``(..., k)`` from examples ``(..., M, ·)`` (differentiable; chunked over M)."""
        if self.fixed_alpha is not None:
            return self.fixed_alpha.expand(*examples.pose.shape[:-2], self.config.k)
        return self.inner_products(examples, batch_size).solve(self.config.ridge)

    def inner_products(self, examples: Transitions, batch_size: int | None = None) -> GramAccumulator:
        """<G, G> and <G, y> of examples ``(..., M, ·)``, accumulated in chunks of at most ``batch_size``."""
        if len(examples) < 1:
            raise DegenerateDataError("adaptation needs at least one example transition: give a longer buffer")
        cap = batch_size or self.config.example_batch_size
        chunks = -(-len(examples) // cap)
        step = -(-len(examples) // chunks)  # balanced chunks of at most ``cap`` samples (281 -> 141 + 140)
        acc = GramAccumulator()
        for s in range(0, len(examples), step):
            ex = examples.slice(slice(s, s + step))
            acc.add(*self.least_squares_terms(ex.pose, ex.control, ex.embedding, ex.next_pose, ex.previous_pose,
                                              ex.previous_controls))
        return acc

    def least_squares_terms(self, pose: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor,
                            next_pose: torch.Tensor, previous_pose: torch.Tensor | None = None,
                            previous_controls: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The regressors G ``(..., k, 6)`` and targets y ``(..., 6)`` of the least squares for transitions
        ``(..., ·)``, both per DoF in units of sigma (``ls_weighting`` sigma) or of the pose (pose)."""
        G = self.basis_increments(pose, control, embedding, previous_pose, previous_controls)
        y = self.conditioning.normalized_targets(pose, next_pose)
        if self.config.ls_weighting == "pose":
            scale = self.delta_scale.to(G.dtype)
            return G * scale, y * scale.to(y.dtype)
        return G, y

    def transition_terms(self, examples: Transitions,
                         batch_size: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`least_squares_terms` of every transition of ``examples`` ``(M, ·)``: G ``(M, k, 6)`` and y
        ``(M, 6)``, computed in chunks of at most ``batch_size`` (default the config's ``example_batch_size``)."""
        cap = batch_size or self.config.example_batch_size
        terms = [self.least_squares_terms(ex.pose, ex.control, ex.embedding, ex.next_pose, ex.previous_pose,
                                          ex.previous_controls)
                 for ex in (examples.slice(slice(s, s + cap)) for s in range(0, len(examples), cap))]
        return torch.cat([G for G, _ in terms]), torch.cat([y for _, y in terms])

    def predict_delta(self, pose: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor,
                      alpha: torch.Tensor, previous_pose: torch.Tensor | None = None,
                      previous_controls: torch.Tensor | None = None) -> torch.Tensor:
        """Body-frame delta ``(..., 6)`` = sigma * sum_i alpha_i G_i/sigma.

        alpha ``(P..., k)`` holds one coefficient vector per leading problem
        index: it applies to poses ``(P..., B..., 6)`` (e.g. alpha ``(F, k)``
        from ``F`` worlds' examples and poses ``(F, B, 6)``; alpha ``(k,)`` for all).
        """
        G = self.basis_increments(pose, control, embedding, previous_pose, previous_controls)
        extra = G.dim() - 1 - alpha.dim()
        if extra < 0 or alpha.shape[:-1] != G.shape[:alpha.dim() - 1]:
            raise ValueError(f"alpha {tuple(alpha.shape)} does not lead the pose batch {tuple(pose.shape)}")
        a = alpha.to(G.dtype).reshape(*alpha.shape[:-1], *([1] * extra), alpha.shape[-1])
        return torch.einsum("...k,...kd->...d", a.expand(*G.shape[:-1]), G) * self.delta_scale

    # ----------------------------------------------------------------- adaptation
    @torch.no_grad()
    def adapt(self, examples: Transitions, batch_size: int | None = None) -> "AdaptedVA":
        """VA*: coefficients from ``examples`` ``(M, ·)`` (any M >= 1), or ``(P, M, ·)`` for P problems
        at once (alpha ``(P, k)``), as an :class:`AdaptedVA`: the ridge solve (``adaptation.rule``), then
        ``adaptation.rollout_steps`` iterations on the buffer's rollout MSE (``rollout_fit.py``).

        Raises ``NonFiniteDataError`` if an example field or a basis output on
        them is non-finite, ``DegenerateDataError`` for an empty buffer or a
        Gram matrix that a zero ridge leaves singular. A buffer of identical
        samples is fine with a ridge > 0: it keeps the Gram matrix positive
        definite and alpha is the ridge solution.
        """
        examples.check_finite()
        examples = examples.to(self.delta_scale.device)
        if self.fixed_alpha is not None:
            return AdaptedVA(self, self.coefficients(examples, batch_size))  # trained, not fitted: finite
        settings = self.config.adaptation
        with self.adaptation_autocast():
            if examples.pose.dim() > 2 and (settings.rule != "fixed" or settings.rollout_steps):
                parts = [self._adapt_one(examples.problem(p), batch_size) for p in range(examples.pose.shape[0])]
                return AdaptedVA(self, torch.stack([a for a, _ in parts]), info={"problems": [i for _, i in parts]})
            alpha, info = self._adapt_one(examples, batch_size)
        return AdaptedVA(self, alpha, info=info)

    def adaptation_autocast(self) -> torch.autocast:
        """The autocast the bases run under while adapting: ``adaptation.precision`` resolved on the model's device
        (float64 sums and solves are never lowered by it)."""
        device = self.delta_scale.device
        return precision_autocast(resolve_precision(self.config.adaptation.precision, device), device)

    @torch.no_grad()
    def adapt_windows(self, drive: Transitions, windows: list[tuple[int, int]]) -> list["AdaptedVA"]:
        """VA* on each window ``[lo, hi)`` of the contiguous ``drive`` ``(M, ·)``, as ``adapt(drive.slice(lo, hi))``
        (equal to rounding): with the fixed rule and no rollout steps the bases run once over the windows' span and
        each window is a difference of running sums (``least_squares.windowed_solutions``); a per-buffer choice
        (rule cv) or rollout steps adapt window by window."""
        settings = self.config.adaptation
        if not windows:
            return []
        if self.fixed_alpha is not None or settings.rule != "fixed" or settings.rollout_steps:
            return [self.adapt(drive.slice(slice(lo, hi))) for lo, hi in windows]
        first, last = min(lo for lo, _ in windows), max(hi for _, hi in windows)
        span = drive.slice(slice(first, last))
        span.check_finite()
        with self.adaptation_autocast():
            G, y = self.transition_terms(span.to(self.delta_scale.device))
        check_finite("basis outputs on the examples", G)
        bounds = torch.tensor(windows, dtype=torch.long) - first
        alpha = windowed_solutions(G, y, bounds, self.config.adaptation_ridge, self.adaptation_centre())
        return [AdaptedVA(self, a.to(self.alpha_prior.dtype)) for a in alpha]

    def _adapt_one(self, examples: Transitions, batch_size: int | None) -> tuple[torch.Tensor, dict]:
        """alpha ``(..., k)`` of :meth:`adapt` for one problem ``(M, ·)`` (any leading shape with the fixed
        rule and no rollout steps) and what chose it."""
        cfg, settings = self.config, self.config.adaptation
        info: dict = {}
        if settings.rule == "cv":
            alpha, info = self._cross_validated(examples, batch_size)
        else:
            products = self.inner_products(examples, batch_size)
            check_finite("basis inner products of the examples", products.gram)
            alpha = products.solve(cfg.adaptation_ridge, self.adaptation_centre())
        check_finite("coefficients (basis outputs on the examples are non-finite)", alpha)
        if settings.rollout_steps:
            windows = RolloutWindows.of(examples, settings.rollout_horizon, cfg.reads_history)
            alpha, info["rollout"] = gauss_newton_alpha(self.pose_increments, alpha, windows,
                                                        settings.rollout_steps)
        return alpha, info

    def _cross_validated(self, examples: Transitions, batch_size: int | None) -> tuple[torch.Tensor, dict]:
        """alpha ``(k,)`` with the ridge and centre of ``adaptation.rule = "cv"`` (``least_squares.ridge_cv``
        over the buffer's transitions, six rows each) and the choice: ``ridge``, ``centre``, ``cv`` (per
        centre, the CV loss per lambda)."""
        G, y = self.transition_terms(examples, batch_size)
        feats = G.transpose(-1, -2).to(ACCUMULATE_DTYPE)  # (M, 6, k)
        y = y.to(ACCUMULATE_DTYPE)[..., None]  # (M, 6, 1)
        check_finite("basis outputs on the examples", feats)
        centres = {"zero": torch.zeros_like(self.alpha_prior), "prior": self.alpha_prior}
        chosen = {name: ridge_cv(feats, y, c.to(feats)[:, None], RIDGE_LAMBDAS) for name, c in centres.items()}
        centre = min(chosen, key=lambda n: (min(chosen[n][1], default=0.0), n != "prior"))
        ridge = chosen[centre][0]
        alpha = ridge_solve(feats, y, centres[centre].to(feats)[:, None], ridge)[:, 0]
        return alpha.to(self.alpha_prior.dtype), {"ridge": ridge, "centre": centre,
                                                  "cv": {n: cv for n, (_, cv) in chosen.items()}}

    def pose_increments(self, pose: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor,
                        previous_pose: torch.Tensor | None = None,
                        previous_controls: torch.Tensor | None = None) -> torch.Tensor:
        """The bases' body-frame increments in pose units (m, rad) ``(..., k, 6)``: G_i."""
        return self.basis_increments(pose, control, embedding, previous_pose, previous_controls) * self.delta_scale

    def adaptation_centre(self) -> torch.Tensor | None:
        """Centre ``(k,)`` of the adaptation ridge: the prior coefficients with ``adaptation.centre = "prior"``,
        else None (zero, the paper's)."""
        return self.alpha_prior if self.config.adaptation.centre == "prior" else None

    def with_adaptation(self, adaptation: VAAdaptation) -> "VA":
        """This model (weights shared, not copied) adapting per ``adaptation`` instead of its config's."""
        return adapting_view(self, dataclasses.replace(self.config, adaptation=adaptation))

    @torch.no_grad()
    def fit_prior(self, sampler: TrajectorySampler, generator: torch.Generator, num_batches: int, num_worlds: int,
                  num_trajectories: int, length: int) -> torch.Tensor:
        """Set the prior coefficients ``(k,)`` to the least-squares fit on the transitions of
        ``num_batches`` batches of training worlds, pooled into one problem (the best single model
        of the training distribution). Returns them."""
        if self.fixed_alpha is not None:
            return self.fixed_alpha.detach()
        dev = self.delta_scale.device
        batches = [sampler.sample(min(num_worlds, sampler.num_worlds), num_trajectories, length, generator)
                   for _ in range(num_batches)]
        pooled = Transitions.cat([(b.with_history(self.command_history) if self.config.reads_history else b)
                                  .transitions().reshape(-1) for b in batches]).to(dev)
        self.alpha_prior.copy_(self.coefficients(pooled))
        return self.alpha_prior

    def prior(self) -> "AdaptedVA":
        """The predictor before any adaptation data (mean coefficients of the training worlds)."""
        alpha = self.fixed_alpha.detach() if self.fixed_alpha is not None else self.alpha_prior
        return AdaptedVA(self, alpha.clone())

    def load_adapted_state(self, state: dict[str, torch.Tensor]) -> "AdaptedVA":
        """The :class:`AdaptedVA` of :meth:`AdaptedVA.adapted_state` (``{"alpha": (k,)}``); InputError for
        other names, shapes or non-finite values."""
        alpha = state.get("alpha")
        if set(state) != {"alpha"} or alpha.shape != (self.config.k,) or not alpha.is_floating_point() \
                or not bool(torch.isfinite(alpha).all()):
            raise InputError(f"a VA of k = {self.config.k} needs one finite tensor 'alpha' of shape "
                             f"({self.config.k},), got {_shapes(state)}")
        return AdaptedVA(self, alpha.to(self.delta_scale.device))


def _shapes(state: dict[str, torch.Tensor]) -> str:
    return ", ".join(f"{n} {tuple(t.shape)}" for n, t in sorted(state.items())) or "nothing"


class AdaptedVA(DeltaPredictor):
    """A VA with fixed coefficients alpha ``(k,)``, or ``(P..., k)`` for states ``(P..., B..., 6)``.

    ``precision`` (``devices.Precision``, resolved once on the model's device
    into the attribute ``precision``): bf16 evaluates the bases under CPU/CUDA
    bfloat16 autocast (for MPPI rollouts; see benchmarks/basis_throughput.py
    for the accuracy cost), fp32 without; None (the default) opens no autocast
    of its own, so the caller's (e.g. the planner's) is in effect.
    """

    def __init__(self, model: VA, alpha: torch.Tensor, precision: Precision | None = None,
                 info: dict | None = None):
        self.model, self.alpha = model, alpha
        self.precision = None if precision is None else resolve_precision(precision, model.delta_scale.device)
        self.motion_input, self.command_history = model.motion_input, model.command_history
        self.info = info or {}
        """how ``VA.adapt`` chose alpha (``_adapt_one``: the cv rule's ridge and centre, the rollout fit's MSEs)"""
        self.adapt_steps = self.info.get("rollout", {}).get("rollouts", 1) - 1

    def with_precision(self, precision: Precision | None) -> "AdaptedVA":
        """The same coefficients evaluated in ``precision`` (None: the caller's)."""
        return AdaptedVA(self.model, self.alpha, precision, self.info)

    def adapted_state(self) -> dict[str, torch.Tensor]:
        """The coefficients, ``{"alpha": (k,)}`` (``VA.load_adapted_state`` reads them back)."""
        return {"alpha": self.alpha.detach().clone()}

    def predict_delta(self, state: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor,
                      previous_pose: torch.Tensor | None = None,
                      previous_controls: torch.Tensor | None = None) -> torch.Tensor:
        dev = self.model.delta_scale.device
        previous, commands = (None if h is None else h.to(dev) for h in (previous_pose, previous_controls))
        with contextlib.nullcontext() if self.precision is None else precision_autocast(self.precision, dev):
            out = self.model.predict_delta(state.to(dev), control.to(dev), embedding.to(dev), self.alpha, previous,
                                           commands)
        return out.to(state.dtype if state.is_floating_point() else torch.float32)


class VAObjective(Objective):
    """Algorithm 1 (module docstring): rollouts of the query windows with the coefficients of the examples;
    ``refresh`` refits the prior coefficients (:meth:`VA.fit_prior`) on the training worlds."""

    def __init__(self, model: VA, cfg: TrainConfig):
        super().__init__(model, cfg)
        self._scalars: dict[str, float] = {}

    def loss(self, batch: TrajectoryBatch, generator: torch.Generator) -> torch.Tensor:
        model, cfg = self.model, self.cfg
        if model.config.reads_history:
            batch = batch.with_history(model.command_history)
        examples = batch.select(slice(0, cfg.num_examples)).transitions()
        reg = None
        if model.fixed_alpha is not None:
            alpha = model.coefficients(examples)
        else:
            products = model.inner_products(examples)
            alpha = products.solve(model.config.ridge)  # (F, k)
            gram = products.gram / products.count  # (F, k, k), float64
            diag = torch.diagonal(gram, dim1=-2, dim2=-1)
            eig = torch.linalg.eigvalsh(gram.detach())
            seen = diag.detach()
            self._scalars = {"gram_diag_mean": float(seen.mean()), "gram_diag_min": float(seen.min()),
                             "gram_cond": float((eig[..., -1] / eig[..., 0].clamp_min(1e-300)).max())}
            if model.config.basis_norm_reg:
                reg = model.config.basis_norm_reg * (diag - 1).pow(2).mean().to(alpha.dtype)
        queries = batch.select(slice(cfg.num_examples, None))
        windows = (history_query_windows if model.config.reads_history else query_windows)(
            queries, cfg.horizon, cfg.rollouts_per_query, generator)
        loss = weighted_loss(rollout_errors(lambda x, u, e, **history: model.predict_delta(x, u, e, alpha, **history),
                                            *windows), self.scale)
        return loss if reg is None else loss + reg

    def scalars(self) -> dict[str, float]:
        return self._scalars

    def refresh(self, train: TrajectorySampler) -> None:
        cfg = self.cfg
        self.model.fit_prior(train, torch.Generator().manual_seed(cfg.seed + 999), cfg.stats_batches,
                             max(cfg.num_worlds, 8), cfg.num_trajectories, cfg.trajectory_length)
