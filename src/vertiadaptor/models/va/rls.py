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
transitions (default: the forgetting memory ``1 / (1 - f)``). lambda is the
mean-form ridge of the batch solve (``VAConfig.adaptation_ridge``), turned into
sum-form information by ``least_squares.sum_form_ridge`` alone.

Information form, in float64 whatever the dtype asked for: the state holds
the information ``Lambda`` ``(k, k)`` (its lower triangle), the information
vector ``eta = Lambda alpha`` ``(k,)`` and alpha in numpy buffers allocated
once. One update with the D outputs of a transition (unit measurement noise):

    Lambda <- f Lambda + G G^T     (in place: forgetting, then the transition)
    eta <- f eta + G y
    alpha = Lambda^-1 eta          (one k x k Cholesky factor L, two triangular solves;
                                    trace P = ||L^-1||_F^2 for the cap below)

Lambda is a sum of positive semi-definite terms and the prior's positive one,
so it stays symmetric positive definite, and with ``f = 1`` the update is the
batch ridge solve's normal equations themselves (equal to rounding). The
innovation statistic of the change test needs no other factorisation: with
``e = y - G^T alpha`` before the update and ``e' = y - G^T alpha`` after it,
``e' = W^-1 e`` for the innovation covariance ``W = I + G^T P G`` (P before the
transition, forgotten), so ``q = e^T W^-1 e = e . e'``. The whole update, the
change test and reset below included, is one compiled call
(``rls_kernel.update_problems``, numba) over all problems, one after another:
no torch operation and no allocation in it; a single update costs that
call's overhead and the torch-to-numpy views of G and y, not its O(k^3)
arithmetic. Forgetting without excitation (the vehicle standing still)
would grow P without bound ("wind-up"); the trace of P is therefore capped at
the trace of the prior covariance ``k / (n_0 lambda)`` (Lambda and eta scaled
up together, alpha unchanged; not applied with ``f = 1`` and no change
detection, where the minimiser above is exact).

Change detection (``RLSConfig.detect_changes``, off by default): the innovation
statistic ``q = e^T W^-1 e`` is ``sigma_n^2 chi^2_D``-distributed under the
model, with the noise variance ``sigma_n^2`` estimated as an exponentially
weighted mean of ``q / D`` (after ``warmup`` transitions). When ``q /
sigma_n^2`` exceeds the ``1 - change_p`` quantile of chi^2_D on
``change_count`` consecutive transitions, the surface is taken to have
changed (counted in ``changes``) and P is inflated back to the prior
covariance (covariance resetting: Lambda the prior's, eta = Lambda alpha;
alpha is kept), so that the next transitions outweigh everything before the
change. A uniform inflation ``P <- c P``
would not do: with forgetting, the unexcited directions of P sit at the trace
cap, so the cap would take the inflation back. Transitions that raise an alarm
do not enter the noise estimate.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.stats
import torch

from ...dataset.contract import RAW_EMBED_DIM, Transitions, check_finite
from ...errors import ConfigError, DegenerateDataError
from ..adaptation.least_squares import ACCUMULATE_DTYPE, GramAccumulator, ridge_factor, sum_form_ridge
from ..adaptation.online import ObservedHistory
from .model import VA, AdaptedVA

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
    """RLS state for independent problems ``P...``: alpha ``(P..., k)``, information ``(P..., k, k)``.

    ``update(G (P..., k, D), y (P..., D))`` absorbs one transition per problem
    (module docstring). The state is float64 numpy, allocated at the start
    (problems flattened to one batch dim); ``alpha``, ``covariance`` and
    ``sqrt_covariance`` come back as tensors in ``dtype`` on the device of the
    start values.
    """

    def __init__(self, alpha: torch.Tensor, sqrt_covariance: torch.Tensor, max_trace: float,
                 config: RLSConfig, dtype: torch.dtype | None = None):
        from .rls_kernel import update_problems  # numba loads with the first RLS state, not with the package

        k = alpha.shape[-1]
        if sqrt_covariance.shape != (*alpha.shape, k):
            raise ValueError(f"alpha {tuple(alpha.shape)} and factor {tuple(sqrt_covariance.shape)} do not match "
                             "(P..., k), (P..., k, k)")
        self.config, self.batch_shape = config, alpha.shape[:-1]
        self.dtype, self.device = dtype or alpha.dtype, alpha.device
        self._alpha = _float64(alpha).reshape(-1, k).copy()  # (B, k), written in place by the kernel
        B = self._alpha.shape[0]
        inverse_factor = np.linalg.inv(_float64(sqrt_covariance).reshape(-1, k, k))  # S^-1
        self._information = np.tril(inverse_factor.transpose(0, 2, 1) @ inverse_factor)  # Lambda = S^-T S^-1, lower
        self._eta = np.einsum("bij,bj->bi", self.information, self._alpha)
        self._kernel = update_problems
        self._capped = config.forgetting < 1 or config.detect_changes  # the trace cap applies
        self._no_changes = torch.zeros(self.batch_shape, dtype=torch.bool)  # update's answer without detection
        self._all_valid = np.ones(B, dtype=bool)
        self._lead = (*self.batch_shape, k)  # G's shape but D
        self._shapes = None  # the (G, y) shapes of the last update
        self._max_trace = max_trace
        self._noise_variance = np.zeros(B)  # per problem, for the change test
        self._alarms = np.zeros(B, dtype=np.int64)
        self._changes = np.zeros(B, dtype=np.int64)
        self._changed = np.zeros(B, dtype=bool)  # the kernel's output without detection (stays False)
        self._factor, self._inverse, self._work = np.empty((k, k)), np.empty((k, k)), np.empty((2, k))  # scratch
        self._threshold: float | None = None
        self.updates = 0

    @classmethod
    def from_prior(cls, alpha: torch.Tensor, ridge: float, config: RLSConfig,
                   dtype: torch.dtype = torch.float64) -> "RecursiveLeastSquares":
        """Start at coefficients ``alpha`` ``(P..., k)`` with information ``prior_count * ridge * I``."""
        if ridge <= 0:
            raise ConfigError(f"RLS from the prior needs a ridge > 0 (the prior's information), got {ridge}")
        k = alpha.shape[-1]
        information = sum_form_ridge(ridge, config.prior_count)
        eye = torch.eye(k, dtype=torch.float64, device=alpha.device).expand(*alpha.shape[:-1], k, k)
        return cls(alpha, eye * information ** -0.5, k / information, config, dtype)

    @classmethod
    def from_inner_products(cls, products: GramAccumulator, ridge: float, config: RLSConfig,
                            dtype: torch.dtype = torch.float64,
                            center: torch.Tensor | None = None) -> "RecursiveLeastSquares":
        """Start at VA*: alpha (the ridge solve towards ``center`` ``(k,)``, None: zero) and information
        ``sum G G^T + M ridge I`` of a buffer's inner products (``ridge > 0``: it also caps P's trace)."""
        if ridge <= 0:
            raise ConfigError(f"RLS needs a ridge > 0 (its covariance cap is the prior's), got {ridge}")
        alpha = products.solve(ridge, center).to(ACCUMULATE_DTYPE)
        chol = ridge_factor(products.gram, sum_form_ridge(ridge, products.count))  # Lambda = L L^T, float64
        k = chol.shape[-1]
        eye = torch.eye(k, dtype=chol.dtype, device=chol.device)
        sqrt_cov = torch.linalg.solve_triangular(chol.mT, eye.expand_as(chol), upper=True)  # S = L^-T
        return cls(alpha, sqrt_cov, k / sum_form_ridge(ridge, config.prior_count), config, dtype)

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.array(array)).to(self.device, self.dtype)

    @property
    def alpha(self) -> torch.Tensor:
        """Coefficients ``(P..., k)``."""
        return self._tensor(self._alpha).reshape(self._lead)

    @property
    def information(self) -> np.ndarray:
        """Lambda ``(B, k, k)`` (float64, problems flattened)."""
        lower = np.tril(self._information)
        return lower + np.tril(lower, -1).transpose(0, 2, 1)

    @property
    def sqrt_covariance(self) -> torch.Tensor:
        """S ``(P..., k, k)`` with P = S S^T: S = L^-T for the Cholesky factor L of the information."""
        k = self._information.shape[-1]
        inverse = np.linalg.inv(np.linalg.cholesky(self.information))  # L^-1
        return self._tensor(inverse.transpose(0, 2, 1)).reshape(*self.batch_shape, k, k)

    @property
    def covariance(self) -> torch.Tensor:
        """P = S S^T ``(P..., k, k)`` (the inverse information)."""
        return self.sqrt_covariance @ self.sqrt_covariance.mT

    @property
    def noise_variance(self) -> torch.Tensor:
        """Estimate of the per-output noise variance sigma_n^2 (units of sigma^2), ``(P...,)``; with
        ``detect_changes`` only."""
        return self._tensor(self._noise_variance).reshape(self.batch_shape)

    @property
    def changes(self) -> torch.Tensor:
        """Detected changes per problem ``(P...,)``."""
        return torch.from_numpy(self._changes.copy()).reshape(self.batch_shape)

    @property
    def threshold(self) -> float:
        """The ``1 - change_p`` quantile of chi^2_D for the innovation test (D from the first update)."""
        if self._threshold is None:
            raise ValueError("the innovation threshold is known after the first update")
        return self._threshold

    def update(self, G: torch.Tensor, y: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        """Absorb one transition per problem: G ``(P..., k, D)``, y ``(P..., D)``; problems where
        ``valid`` ``(P...,)`` is False keep their state. Returns the detected changes ``(P...,)`` (bool;
        without ``detect_changes`` one all-False tensor made at the start, the same on every call: read it,
        do not write to it). One compiled call (``rls_kernel.update_problems``), problems one after another."""
        cfg, (B, k, _) = self.config, self._information.shape
        G_np, y_np = _float64(G), _float64(y)
        shapes = G_np.shape, y_np.shape
        if shapes != self._shapes:  # checked once per pair of shapes
            if shapes[0][:-1] != self._lead or shapes[1] != (*self.batch_shape, shapes[0][-1]):
                raise ValueError(f"G {tuple(G.shape)} and y {tuple(y.shape)} do not match alpha "
                                 f"{tuple(self.alpha.shape)}: need (P..., k, D), (P..., D)")
            self._shapes = shapes
        D = shapes[0][-1]
        ok = self._all_valid if valid is None else np.ascontiguousarray(_numpy(valid), dtype=bool).reshape(B)
        detect, threshold, testing, noise_weight = cfg.detect_changes, 0.0, False, 0.0
        if detect:
            if self._threshold is None:
                self._threshold = float(scipy.stats.chi2.isf(cfg.change_p, D))
            threshold, testing = self._threshold, self.updates >= cfg.warmup
            noise_weight = max(1.0 / (self.updates + 1), 1.0 - cfg.noise_forgetting)
            self._changed = np.zeros(B, dtype=bool)  # returned: a new array every call
        failed = self._kernel(
            self._information, self._eta, self._alpha, G_np.reshape(B, k, D), y_np.reshape(B, D), ok,
            cfg.forgetting, self._capped, self._max_trace, detect, threshold, testing, noise_weight, cfg.change_count,
            self._noise_variance, self._alarms, self._changes, self._changed, self._factor, self._inverse, self._work)
        if failed >= 0:
            raise DegenerateDataError(f"the RLS information of problem {failed} is not positive definite: "
                                      "non-finite basis outputs or targets")
        self.updates += 1
        if not detect:
            return self._no_changes
        return torch.from_numpy(self._changed.reshape(self.batch_shape))


def _numpy(x: torch.Tensor) -> np.ndarray:
    """A CPU numpy view of ``x`` (a copy from another device or of a tensor that requires grad)."""
    if not isinstance(x, torch.Tensor):
        return np.asarray(x)
    try:
        return x.numpy()  # a plain CPU tensor: no dispatch
    except (RuntimeError, TypeError):
        return x.numpy(force=True)


def _float64(x: torch.Tensor) -> np.ndarray:
    """``x`` as a C-contiguous float64 numpy array (a view where it is one already)."""
    return np.ascontiguousarray(_numpy(x), dtype=np.float64)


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
                 dtype: torch.dtype = torch.float64, products: GramAccumulator | None = None):
        if not isinstance(model, VA) or model.fixed_alpha is not None:
            raise ConfigError("RLS adapts the coefficients of an adaptive VA (a va run trained with adaptive=True)")
        config = config or RLSConfig()
        self.model, self.config = model, config
        ridge = model.config.adaptation_ridge
        if examples is None and products is None:
            self.rls = RecursiveLeastSquares.from_prior(model.alpha_prior, ridge, config, dtype)
        else:
            if products is None:  # else the examples' inner products, computed already (``model.inner_products``)
                examples.check_finite()
                with torch.no_grad(), model.adaptation_autocast():
                    products = model.inner_products(examples.to(model.delta_scale.device))
            check_finite("basis inner products of the examples", products.gram)
            self.rls = RecursiveLeastSquares.from_inner_products(products, ridge, config, dtype,
                                                                 model.adaptation_centre())
        self.skipped = 0
        self._history = ObservedHistory()

    @torch.no_grad()
    def observe(self, pose: torch.Tensor, control: torch.Tensor, embedding: torch.Tensor,
                next_pose: torch.Tensor, previous_pose: torch.Tensor | None = None,
                previous_controls: torch.Tensor | None = None) -> bool:
        """Update alpha with one transition per problem; True if at least one problem was updated.
        ``previous_pose`` (velocity-aware VA): the pose before ``pose``; ``previous_controls`` ``(P..., C, 2)``
        (VA with a command history): the commands before ``control``, oldest first; None: those
        :class:`~.online.ObservedHistory` keeps from the observations."""
        dev = self.model.delta_scale.device
        batch = self.rls.alpha.shape[:-1]
        fields = [torch.as_tensor(t, dtype=torch.float32, device=dev).reshape(*batch, n)
                  for t, n in ((pose, 6), (control, 2), (embedding, RAW_EMBED_DIM), (next_pose, 6))]
        before, commands = self._history(fields[0], fields[1], fields[3])
        if previous_pose is not None:
            before = torch.as_tensor(previous_pose, dtype=torch.float32, device=dev).reshape(*batch, 6)
        if previous_controls is not None:
            commands = torch.as_tensor(previous_controls, dtype=torch.float32, device=dev).reshape(*batch, -1, 2)
        fields += [before, commands]
        valid = torch.stack([torch.isfinite(t).reshape(*batch, -1).all(-1) for t in fields]).all(0)  # (P...,)
        fields = [torch.where(valid.reshape(*batch, *[1] * (t.dim() - len(batch))), t, torch.zeros_like(t))
                  for t in fields]
        with self.model.adaptation_autocast():
            terms = self.model.least_squares_terms(*fields)
        return self.absorb(*terms, valid)

    def absorb(self, G: torch.Tensor, y: torch.Tensor, valid: torch.Tensor | None = None) -> bool:
        """Update alpha with one transition per problem given as its least-squares terms (``G`` ``(P..., k, 6)``,
        ``y`` ``(P..., 6)``, ``VA.least_squares_terms``; computed for a whole drive at once, they serve several
        RLS settings); problems with non-finite terms or ``valid`` False are skipped. True if one was updated."""
        ok = torch.isfinite(G).all(dim=(-2, -1)) & torch.isfinite(y).all(-1)
        valid = ok if valid is None else valid & ok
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
