"""The compiled RLS update (models/va/rls_kernel.py) against the BLAS / LAPACK sequence it replaced, written plainly
here, and its on-disk cache falling back where no cache directory is writable."""

import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import scipy.stats
import torch
from scipy.linalg import blas, lapack

from vertiadaptor.errors import DegenerateDataError
from vertiadaptor.models.va.rls import RecursiveLeastSquares, RLSConfig

F64 = torch.float64


class _BlasOracle:
    """One problem's RLS in information form, update by update with scipy's BLAS and LAPACK (models/va/rls.py's
    module docstring): dsyrk and dgemv in place, dposv for [alpha | P], the trace cap, the innovation test and the
    covariance reset."""

    def __init__(self, alpha0, information, max_trace, config, capped):
        k = len(alpha0)
        self.cfg, self.max_trace, self.capped = config, max_trace, capped
        self.information = np.asfortranarray(np.eye(k) * information)
        self.rhs = np.asfortranarray(np.hstack([(np.eye(k) * information) @ alpha0[:, None], np.eye(k)]))
        self.alpha = alpha0.copy()
        self.noise, self.alarms, self.changes = 0.0, 0, 0

    def update(self, G, y, testing, weight, threshold):
        cfg, Gt = self.cfg, np.asfortranarray(G.T)
        e = y - Gt @ self.alpha
        blas.dsyrk(1.0, Gt, beta=cfg.forgetting, c=self.information, trans=1, lower=1, overwrite_c=1)
        eta = self.rhs[:, 0]
        self.rhs[:, 0] = blas.dgemv(1.0, Gt, y, beta=cfg.forgetting, y=eta, trans=1)
        _, solution, info = lapack.dposv(self.information, self.rhs, lower=1)
        assert info == 0
        self.alpha = solution[:, 0].copy()
        if self.capped and solution[:, 1:].trace() > self.max_trace:
            scale = solution[:, 1:].trace() / self.max_trace
            self.information *= scale
            self.rhs[:, 0] *= scale
        if not cfg.detect_changes:
            return False
        q = float(e @ (y - Gt @ self.alpha))
        alarm = testing and q > threshold * self.noise
        self.alarms = self.alarms + 1 if alarm else 0
        changed = self.alarms >= cfg.change_count
        if changed:
            self.alarms, self.changes = 0, self.changes + 1
            k = len(self.alpha)
            self.information[:] = np.eye(k) * (k / self.max_trace)
            self.rhs[:, 0] = self.alpha * (k / self.max_trace)
        if not alarm:
            self.noise += weight * (q / len(y) - self.noise)
        return changed


def _drive(g, steps, problems, k):
    """Transitions ``G (T, P, k, 6)``, ``y (T, P, 6)``: a coefficient switch halfway, a stretch of no excitation
    (G = 0, wind-up) and excitation that varies from 0 to 3."""
    truth = g.standard_normal((2, problems, k))
    G = g.standard_normal((steps, problems, k, 6)) * 3 * g.random((steps, problems, 1, 1))
    G[steps // 4: steps // 4 + 60] = 0.0
    half = np.arange(steps)[:, None, None] >= steps // 2
    alpha = np.where(half, truth[1], truth[0])
    y = np.einsum("tpkd,tpk->tpd", G, alpha) + 0.05 * g.standard_normal((steps, problems, 6))
    return G, y


@pytest.mark.parametrize("detect", [False, True])
@pytest.mark.parametrize("forgetting", [0.97, 1.0])
def test_compiled_update_equals_the_blas_lapack_sequence(detect, forgetting):
    """k = 12, three problems, 400 transitions with a switch, a standing stretch and invalid transitions: after
    every update alpha and Lambda equal the oracle's to 1e-9 relative, and the change tests decide the same."""
    g = np.random.default_rng(11)
    steps, problems, k, ridge = 400, 3, 12, 1e-3
    cfg = RLSConfig(forgetting=forgetting, prior_samples=30, detect_changes=detect)
    G, y = _drive(g, steps, problems, k)
    valid = g.random((steps, problems)) > 0.05
    alpha0 = g.standard_normal((problems, k))
    rls = RecursiveLeastSquares.from_prior(torch.from_numpy(alpha0), ridge, cfg)
    max_trace = k / (30 * ridge)
    capped = forgetting < 1 or detect
    oracles = [_BlasOracle(alpha0[p], 30 * ridge, max_trace, cfg, capped) for p in range(problems)]
    threshold = float(scipy.stats.chi2.isf(cfg.change_p, 6))
    changes = 0
    for t in range(steps):
        testing, weight = t >= cfg.warmup, max(1.0 / (t + 1), 1.0 - cfg.noise_forgetting)
        want = [o.update(G[t, p], y[t, p], testing, weight, threshold) if valid[t, p] else False
                for p, o in enumerate(oracles)]
        got = rls.update(torch.from_numpy(G[t]), torch.from_numpy(y[t]), torch.from_numpy(valid[t]))
        assert got.tolist() == want, t
        changes += sum(want)
        for p, o in enumerate(oracles):
            assert np.linalg.norm(rls.alpha[p].numpy() - o.alpha) <= 1e-9 * np.linalg.norm(o.alpha), (t, p)
            lower = np.tril(o.information)
            np.testing.assert_allclose(rls.information[p], lower + np.tril(lower, -1).T, rtol=1e-9,
                                       atol=1e-12 * np.abs(lower).max())
    if detect:  # the drive's switch is seen, so the reset path ran
        assert changes >= problems and torch.equal(rls.changes, torch.tensor([o.changes for o in oracles]))
        np.testing.assert_allclose(rls.noise_variance.numpy(), [o.noise for o in oracles], rtol=1e-9)


def test_float32_inputs_and_a_non_positive_definite_information():
    """float32 G and y are taken in float64 (the same state as float64 inputs); a NaN transition is refused."""
    g = np.random.default_rng(2)
    G, y = _drive(g, 50, 1, 12)
    single, double = (RecursiveLeastSquares.from_prior(torch.zeros(12, dtype=F64), 1e-3, RLSConfig()) for _ in "ab")
    for t in range(50):
        G32, y32 = torch.from_numpy(G[t, 0]).float(), torch.from_numpy(y[t, 0]).float()
        single.update(G32, y32)
        double.update(G32.double(), y32.double())
    assert torch.equal(single.alpha, double.alpha)
    G_bad = torch.ones(12, 6, dtype=F64)
    G_bad[0, 0] = float("nan")
    with pytest.raises(DegenerateDataError, match="problem 0 is not positive definite"):
        single.update(G_bad, torch.zeros(6, dtype=F64))


@pytest.mark.slow
def test_kernel_compiles_in_memory_where_no_cache_directory_can_be_made(tmp_path):
    """The kernel module copied into a directory whose ``__pycache__`` cannot be made (a file of that name; a
    permission bit would not stop root), with the user cache directory the same and no NUMBA_CACHE_DIR: numba
    finds no cache directory, the kernel compiles in memory and the update runs (checked against numpy's solve).
    Slow: a cold numba compile."""
    import vertiadaptor.models.va.rls_kernel as kernel

    shutil.copy(kernel.__file__, tmp_path / "rls_kernel.py")
    (tmp_path / "__pycache__").write_text("")
    (tmp_path / "cache").write_text("")
    script = (
        "import numpy as np, rls_kernel as K\n"
        "g = np.random.default_rng(0); k = 4\n"
        "A = np.tril(np.eye(k) * 2.0)[None].copy(); eta = np.zeros((1, k)); alpha = np.zeros((1, k))\n"
        "G = g.standard_normal((1, k, 6)); y = g.standard_normal((1, 6))\n"
        "fail = K.update_problems(A, eta, alpha, G, y, np.ones(1, bool), 1.0, False, 1.0, False, 0.0, False, 0.0,"
        " 3, np.zeros(1), np.zeros(1, np.int64), np.zeros(1, np.int64), np.zeros(1, bool), np.empty((k, k)),"
        " np.empty((k, k)), np.empty((2, k)))\n"
        "want = np.linalg.solve(2.0 * np.eye(k) + G[0] @ G[0].T, G[0] @ y[0])\n"
        "assert fail == -1 and np.allclose(alpha[0], want, rtol=1e-12), (alpha, want)\n"
        "print(type(K.update_problems._cache).__name__)\n")
    env = {name: value for name, value in os.environ.items() if not name.startswith("NUMBA_")}
    env.update(XDG_CACHE_HOME=str(tmp_path / "cache"), PYTHONPATH=str(tmp_path), PYTHONDONTWRITEBYTECODE="1")
    done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300,
                          cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "NullCache"  # compiled in memory, nothing written
