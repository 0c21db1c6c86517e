"""Recursive least squares for VA's coefficients (VA-double-dagger): per-transition adaptation.

VA* solves ``alpha = (<G, G> + lambda I)^-1 <G, y>`` once (``least_squares.py``).
Here alpha is updated after every transition instead, with exponential
forgetting, so that it follows a surface that changes along the path.

Model, per problem (leading batch dims ``P...`` are independent problems):
``y_t = G_t^T alpha + noise`` with ``G_t`` ``(k, D)`` the basis increments and
``y_t`` ``(D,)`` the observed body-frame delta, both in units of sigma (the same
weighting as VA's least squares; D = 6). With forgetting factor ``f`` the
estimate after transition n is the minimiser of

    sum_t f^(n-t) ||y_t - G_t^T alpha||^2 + f^n (alpha - alpha_0)^T Lambda_0 (alpha - alpha_0)

i.e. ``alpha = Lambda^-1 eta`` with the information ``Lambda = f^n Lambda_0 +
sum_t f^(n-t) G_t G_t^T``. With ``f = 1`` this is exactly the batch ridge
solution with prior ``(alpha_0, Lambda_0)``.

Start: from VA* on a buffer of M transitions (:meth:`RecursiveLeastSquares.
from_inner_products`) the information is the buffer's own, ``sum G G^T + M
lambda I`` (VA's ridge term in sum form), so RLS continues that batch solve
exactly (towards the prior coefficients instead of zero when the model
adapts towards them); from the prior coefficients (:meth:`RecursiveLeastSquares.from_prior`)
it is ``n_0 lambda I``, VA's ridge term for ``n_0 = RLSConfig.prior_samples``
transitions (default: the forgetting memory ``1 / (1 - f)``).

Square-root covariance form: the state holds alpha and a factor ``S`` with
``P = Lambda^-1 = S S^T``, so P is symmetric positive semi-definite by
construction and positive definite while S is non-singular (every update
multiplies S by a non-singular factor). One update with the D outputs of a
transition as one vector measurement (Andrews' square-root form of the
Kalman update; unit measurement noise):

    S <- S / sqrt(f)                               forgetting: P <- P / f
    Phi = S^T G (k, D),  W = I + Phi^T Phi = U U^T  (Cholesky, D x D; W >= I always factorises)
    e = y - G^T alpha                               innovation (D,)
    alpha <- alpha + S Phi W^-1 e
    S <- S - S Phi U^-T (U + I)^-1 Phi^T            so that S S^T = P - P G W^-1 G^T P

That is O(D k^2 + D^3) per transition: matrix-vector products and D x D
factorisations, no k x k factorisation after the start. Forgetting without
excitation (the vehicle standing still) would grow P without bound
("wind-up"); the trace of P is therefore capped at the trace of the prior
covariance ``k / (n_0 lambda)`` (a scalar rescale of S; not applied with
``f = 1`` and no change detection, where the minimiser above is exact).

Change detection (``RLSConfig.detect_changes``, off by default): the innovation
statistic ``q = e^T W^-1 e`` is ``sigma_n^2 chi^2_D``-distributed under the
model, with the noise variance ``sigma_n^2`` estimated as an exponentially
weighted mean of ``q / D`` (after ``warmup`` transitions). When ``q /
sigma_n^2`` exceeds the ``1 - change_p`` quantile of chi^2_D on
``change_count`` consecutive transitions, the surface is taken to have
changed (counted in ``changes``) and P is inflated back to the prior
covariance (covariance resetting; alpha is kept), so that the next transitions
outweigh everything before the change. A uniform inflation ``P <- c P``
would not do: with forgetting, the unexcited directions of P sit at the trace
cap, so the cap would take the inflation back. Transitions that raise an alarm
do not enter the noise estimate.
"""

from __future__ import annotations

import dataclasses

import scipy.stats
import torch

from ..dataset.contract import RAW_EMBED_DIM, Transitions, check_finite
from ..errors import ConfigError
from .least_squares import ACCUMULATE_DTYPE, GramAccumulator, ridge_factor
from .online import PreviousPoses
from .va import VA, AdaptedVA

DEFAULT_PRIOR_SAMPLES = 281
"""transitions the prior is worth when ``forgetting == 1`` (the paper's 28.1 s buffer)"""


@dataclasses.dataclass(frozen=True)
class RLSConfig:
    """Settings of the recursive least squares (module docstring)."""

    forgetting: float = 0.99
    """forgetting factor f in (0, 1]; memory ~ 1 / (1 - f) transitions (0.99: 10 s at 10 Hz)"""
    prior_samples: float | None = None
    """transitions the prior is worth: its information is prior_samples * ridge * I (None: 1 / (1 - f),
    or 281 for f = 1); its covariance trace is also the cap of P's trace"""
    detect_changes: bool = False
    """run the innovation test and reset the covariance to the prior's at a detected change of surface"""
    change_p: float = 1e-3
    """false-alarm probability of one innovation test (chi^2_D tail)"""
    change_count: int = 3
    """consecutive alarms that count as a change"""
    noise_forgetting: float = 0.99
    """forgetting factor of the noise-variance estimate"""
    warmup: int = 10
    """transitions before the first innovation test"""

    def __post_init__(self) -> None:
        if not 0 < self.forgetting <= 1 or (self.prior_samples is not None and self.prior_samples <= 0) \
                or not 0 < self.change_p < 1 or self.change_count < 1 \
                or not 0 < self.noise_forgetting < 1 or self.warmup < 1:
            raise ConfigError(f"invalid RLSConfig: need 0 < forgetting <= 1, prior_samples > 0, 0 < change_p < 1, "
                              f"change_count >= 1, 0 < noise_forgetting < 1, warmup >= 1; "
                              f"got {self}")

    @property
    def prior_count(self) -> float:
        if self.prior_samples is not None:
            return self.prior_samples
        return DEFAULT_PRIOR_SAMPLES if self.forgetting == 1 else 1.0 / (1.0 - self.forgetting)


class RecursiveLeastSquares:
    """RLS state for independent problems ``P...``: alpha ``(P..., k)``, factor ``S`` ``(P..., k, k)``.

    ``update(G (P..., k, D), y (P..., D))`` absorbs one transition per problem
    (module docstring). All state is in ``dtype`` (float32 or float64) on the
    device of the start values; internally the problems are flattened to one
    batch dim so that every step is one batched matmul or triangular solve.
    """

    def __init__(self, alpha: torch.Tensor, sqrt_covariance: torch.Tensor, max_trace: float,
                 config: RLSConfig):
        k = alpha.shape[-1]
        if sqrt_covariance.shape != (*alpha.shape, k):
            raise ValueError(f"alpha {tuple(alpha.shape)} and factor {tuple(sqrt_covariance.shape)} do not match "
                             "(P..., k), (P..., k, k)")
        self.config, self.batch_shape = config, alpha.shape[:-1]
        self._alpha = alpha.reshape(-1, k, 1).clone()  # (B, k, 1)
        self._S = sqrt_covariance.reshape(-1, k, k).clone()  # (B, k, k)
        self._norm_cap = max_trace ** 0.5  # ||S||_F^2 = trace(P)
        B = self._alpha.shape[0]
        self._noise_variance = self._alpha.new_zeros(B)
        self._alarms = torch.zeros(B, dtype=torch.long, device=alpha.device)
        self._changes = torch.zeros(B, dtype=torch.long, device=alpha.device)
        self._threshold: float | None = None
        self._eye: torch.Tensor | None = None  # I_D, made at the first update
        self.updates = 0

    @classmethod
    def from_prior(cls, alpha: torch.Tensor, ridge: float, config: RLSConfig,
                   dtype: torch.dtype = torch.float64) -> "RecursiveLeastSquares":
        """Start at coefficients ``alpha`` ``(P..., k)`` with information ``prior_count * ridge * I``."""
        if ridge <= 0:
            raise ConfigError(f"RLS from the prior needs a ridge > 0 (the prior's information), got {ridge}")
        k = alpha.shape[-1]
        information = config.prior_count * ridge
        eye = torch.eye(k, dtype=dtype, device=alpha.device).expand(*alpha.shape[:-1], k, k)
        return cls(alpha.to(dtype), eye * information ** -0.5, k / information, config)

    @classmethod
    def from_inner_products(cls, products: GramAccumulator, ridge: float, config: RLSConfig,
                            dtype: torch.dtype = torch.float64,
                            center: torch.Tensor | None = None) -> "RecursiveLeastSquares":
        """Start at VA*: alpha (the ridge solve towards ``center`` ``(k,)``, None: zero) and information
        ``sum G G^T + M ridge I`` of a buffer's inner products (``ridge > 0``: it also caps P's trace)."""
        if ridge <= 0:
            raise ConfigError(f"RLS needs a ridge > 0 (its covariance cap is the prior's), got {ridge}")
        alpha = products.solve(ridge, center).to(ACCUMULATE_DTYPE)
        chol = ridge_factor(products.gram, products.count * ridge)  # Lambda = L L^T, float64
        k = chol.shape[-1]
        eye = torch.eye(k, dtype=chol.dtype, device=chol.device)
        sqrt_cov = torch.linalg.solve_triangular(chol.mT, eye.expand_as(chol), upper=True)  # S = L^-T
        return cls(alpha.to(dtype), sqrt_cov.to(dtype), k / (config.prior_count * ridge), config)

    @property
    def alpha(self) -> torch.Tensor:
        """Coefficients ``(P..., k)``."""
        return self._alpha.reshape(*self.batch_shape, -1)

    @property
    def sqrt_covariance(self) -> torch.Tensor:
        """S ``(P..., k, k)`` with P = S S^T."""
        k = self._S.shape[-1]
        return self._S.reshape(*self.batch_shape, k, k)

    @property
    def covariance(self) -> torch.Tensor:
        """P = S S^T ``(P..., k, k)`` (the inverse information)."""
        return self.sqrt_covariance @ self.sqrt_covariance.mT

    @property
    def noise_variance(self) -> torch.Tensor:
        """Estimate of the per-output noise variance sigma_n^2 (units of sigma^2), ``(P...,)``; with
        ``detect_changes`` only."""
        return self._noise_variance.reshape(self.batch_shape)

    @property
    def changes(self) -> torch.Tensor:
        """Detected changes per problem ``(P...,)``."""
        return self._changes.reshape(self.batch_shape)

    @property
    def threshold(self) -> float:
        """The ``1 - change_p`` quantile of chi^2_D for the innovation test (D from the first update)."""
        if self._threshold is None:
            raise ValueError("the innovation threshold is known after the first update")
        return self._threshold

    def update(self, G: torch.Tensor, y: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        """Absorb one transition per problem: G ``(P..., k, D)``, y ``(P..., D)``; problems where
        ``valid`` ``(P...,)`` is False keep their state. Returns the detected changes ``(P...,)`` (bool;
        all False without ``detect_changes``)."""
        cfg, S, alpha = self.config, self._S, self._alpha
        k, D = G.shape[-2:]
        if G.shape[:-2] != self.batch_shape or k != S.shape[-1] or y.shape != (*self.batch_shape, D):
            raise ValueError(f"G {tuple(G.shape)} and y {tuple(y.shape)} do not match alpha "
                             f"{tuple(self.alpha.shape)}: need (P..., k, D), (P..., D)")
        G, y = G.to(S.dtype).reshape(-1, k, D), y.to(S.dtype).reshape(-1, D, 1)
        c = cfg.forgetting ** -0.5  # the forgotten factor is c S
        if self._eye is None or self._eye.shape[0] != D:
            self._eye = torch.eye(D, dtype=S.dtype, device=S.device)
        eye = self._eye
        phi = torch.baddbmm(G, S.mT, G, beta=0, alpha=c)  # Phi = c S^T G, (B, k, D)
        U, _ = torch.linalg.cholesky_ex(torch.baddbmm(eye, phi.mT, phi))  # W = I + Phi^T Phi >= I, lower
        e = torch.baddbmm(y, G.mT, alpha, alpha=-1)  # innovation y - G^T alpha, (B, D, 1)
        z = torch.linalg.solve_triangular(U, e, upper=False)  # U^-1 e
        x = torch.linalg.solve_triangular(U + eye, phi.mT, upper=False)  # (U + I)^-1 Phi^T, (B, D, k)
        back = torch.linalg.solve_triangular(U.mT, torch.cat([x, z], -1), upper=True)  # U^-T [x | z]
        s_phi = torch.baddbmm(phi, S, phi, beta=0, alpha=c)  # P G (forgotten P), (B, k, D)
        new_alpha = torch.baddbmm(alpha, s_phi, back[..., k:])  # alpha + P G W^-1 e
        new_S = torch.baddbmm(S, s_phi, back[..., :k], beta=c, alpha=-1)  # c S - P G U^-T (U + I)^-1 Phi^T
        changed = torch.zeros(S.shape[0], dtype=torch.bool, device=S.device)
        if cfg.detect_changes:
            changed = self._test(z.square().sum(dim=(-2, -1)), D, valid)
            if bool(changed.any()):  # covariance resetting: back to the prior covariance (max_trace / k) I
                prior = torch.eye(k, dtype=S.dtype, device=S.device) * (self._norm_cap / k ** 0.5)
                new_S = torch.where(changed[:, None, None], prior, new_S)
        if cfg.forgetting < 1 or cfg.detect_changes:
            norm = torch.linalg.matrix_norm(new_S)  # Frobenius: sqrt(trace P)
            new_S = new_S * (self._norm_cap / norm).clamp_(max=1.0)[:, None, None]
        if valid is None:
            self._alpha, self._S = new_alpha, new_S
        else:
            keep = valid.reshape(-1, 1, 1)
            self._alpha, self._S = torch.where(keep, new_alpha, alpha), torch.where(keep, new_S, S)
        self.updates += 1
        return changed.reshape(self.batch_shape)

    def _test(self, q: torch.Tensor, D: int, valid: torch.Tensor | None) -> torch.Tensor:
        """Innovation test on q = e^T W^-1 e ``(B,)`` and noise-variance update; returns the changes ``(B,)``."""
        cfg = self.config
        if self._threshold is None:
            self._threshold = float(scipy.stats.chi2.isf(cfg.change_p, D))
        ok = None if valid is None else valid.reshape(-1)
        if self.updates >= cfg.warmup:
            alarm = q > self._threshold * self._noise_variance
            alarm = alarm if ok is None else alarm & ok
        else:
            alarm = torch.zeros_like(q, dtype=torch.bool)
        alarms = (self._alarms + 1) * alarm  # consecutive alarms; a passed test resets the count
        if ok is not None:
            alarms = torch.where(ok, alarms, self._alarms)  # an invalid transition leaves it as it was
        changed = alarms >= cfg.change_count
        self._alarms = alarms * ~changed
        self._changes += changed
        learn = ~alarm if ok is None else ok & ~alarm
        weight = max(1.0 / (self.updates + 1), 1.0 - cfg.noise_forgetting)
        self._noise_variance = torch.where(learn, torch.lerp(self._noise_variance, q / D, weight),
                                           self._noise_variance)
        return changed


class RLSAdapter:
    """VA-double-dagger in a control loop: RLS on a trained VA's coefficients, one transition at a time.

    Starts at VA* on ``examples`` ``(M, ·)`` or ``(P, M, ·)`` when given, else at
    the model's prior coefficients (one problem), with the model's adaptation
    ridge and centre (``VAConfig.adaptation_ridge``, ``VA.adaptation_centre``:
    the tuned ones for a tuned view, ``VA.with_adaptation``). ``observe`` takes one
    transition per problem (``(6,)``, ``(2,)``, ``(128,)``, ``(6,)``, or with the
    leading ``P``) and updates alpha; ``predictor`` is the current
    :class:`~.va.AdaptedVA` (the shared ``Predictor`` interface, for the
    planner and the evaluation). A non-finite transition leaves that problem's
    state as it is and is counted in ``skipped``, rather than raising inside a
    control loop. Same ``observe`` / ``predictor`` / ``skipped`` as
    :class:`~.online.OnlineAdapter` (VA-dagger), so either plugs into the same loop.
    """

    def __init__(self, model: VA, config: RLSConfig | None = None, examples: Transitions | None = None,
                 dtype: torch.dtype = torch.float64):
        if not isinstance(model, VA) or model.fixed_alpha is not None:
            raise ConfigError("RLS adapts the coefficients of an adaptive VA (a run of --method va "
                              "without --no-adaptive)")
        config = config or RLSConfig()
        self.model, self.config = model, config
        ridge = model.config.adaptation_ridge
        if examples is None:
            self.rls = RecursiveLeastSquares.from_prior(model.alpha_prior, ridge, config, dtype)
        else:
            examples.check_finite()
            with torch.no_grad():
                products = model.inner_products(examples.to(model.delta_scale.device))
            check_finite("basis inner products of the examples", products.gram)
            self.rls = RecursiveLeastSquares.from_inner_products(products, ridge, config, dtype,
                                                                 model.adaptation_centre())
        self.skipped = 0
        self._previous = PreviousPoses()

    @torch.no_grad()
    def observe(self, pose: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor,
                next_pose: torch.Tensor, previous_pose: torch.Tensor | None = None) -> bool:
        """Update alpha with one transition per problem; True if at least one problem was updated.
        ``previous_pose`` (velocity-aware VA): the pose before ``pose``; None: :class:`~.online.PreviousPoses`."""
        dev = self.model.delta_scale.device
        batch = self.rls.alpha.shape[:-1]
        fields = [torch.as_tensor(t, dtype=torch.float32, device=dev).reshape(*batch, n)
                  for t, n in ((pose, 6), (control, 2), (embedding, RAW_EMBED_DIM), (next_pose, 6))]
        fields.append(self._previous(fields[0], fields[3]) if previous_pose is None else
                      torch.as_tensor(previous_pose, dtype=torch.float32, device=dev).reshape(*batch, 6))
        valid = torch.stack([torch.isfinite(t).all(-1) for t in fields]).all(0)  # (P...,)
        fields = [torch.where(valid[..., None], t, torch.zeros_like(t)) for t in fields]
        G, y = self.model.least_squares_terms(*fields[:4], fields[4])  # (P..., k, 6), (P..., 6)
        valid = valid & torch.isfinite(G).all(dim=(-2, -1)) & torch.isfinite(y).all(-1)
        self.skipped += int((~valid).sum())
        self.rls.update(torch.nan_to_num(G), torch.nan_to_num(y), valid)
        return bool(valid.any())

    @property
    def changes(self) -> int:
        """Surface changes detected so far (all problems)."""
        return int(self.rls.changes.sum())

    @property
    def predictor(self) -> AdaptedVA:
        """The VA with the current coefficients (float32 alpha, like VA*)."""
        return AdaptedVA(self.model, self.rls.alpha.to(torch.float32).clone())
