"""Paired intervals, their p values and Holm's correction against scipy and a brute-force oracle; the Wilson
interval against hand-computed values, its closed form and scipy."""

import math

import numpy as np
import pytest
import scipy.stats

from vertiadaptor.evaluate.aggregate import aggregate
from vertiadaptor.evaluate.statistics import Z95, holm, mcnemar_exact, paired, wilson


def test_paired_p_is_the_two_sided_one_sample_t_test():
    rng = np.random.default_rng(0)
    for n in (2, 5, 12):
        d = rng.normal(0.3, 1.0, n)
        got = paired(list(d))
        want = scipy.stats.ttest_1samp(d, 0.0)
        assert got["p"] == pytest.approx(want.pvalue, rel=1e-9)
        lo, hi = want.confidence_interval(0.95)
        assert got["ci95"] == pytest.approx([lo, hi], rel=1e-9) and got["n"] == n
    one = paired([0.2])
    assert one["mean"] == 0.2 and math.isnan(one["p"]) and all(math.isnan(v) for v in one["ci95"])
    assert paired([0.1, 0.1])["p"] == 0.0 and paired([0.0, 0.0])["p"] == 1.0


def _holm_oracle(ps, alpha=0.05):
    """Holm's adjusted p values, p_adj(i) = max_{j <= i} min(1, (m - j) p_(j)) over the sorted p's."""
    order = np.argsort(ps)
    m, adjusted, running = len(ps), np.empty(len(ps)), 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * ps[i]))
        adjusted[i] = running
    return adjusted <= alpha


def test_holm_marks_what_the_adjusted_p_values_keep():
    entries = [{"p": p} for p in (0.01, 0.04, 0.03, 0.005)]
    assert holm(entries) == 4 and [e["holm"] for e in entries] == [True, False, False, True]
    rng = np.random.default_rng(1)
    for _ in range(200):
        ps = rng.uniform(0, 0.08, rng.integers(1, 9)) ** rng.uniform(1, 3)
        entries = [{"p": float(p)} for p in ps] + [{"p": math.nan}]
        assert holm(entries) == len(ps)
        assert [e["holm"] for e in entries[:-1]] == list(_holm_oracle(ps)) and not entries[-1]["holm"]


def _row(mse, prior):
    return {"mse": mse, "prior": {"mse": prior, "mse_dof": [prior] * 6}, "loss": 1.0, "mse_dof": [mse] * 6,
            "one_step_rmse": [0.0] * 6, "pos_err_m": [0.0], "ang_err_rad": [0.0], "adapt_s": 0.0, "adapt_steps": 0,
            "adapt_steps_run": 0}


class _World:
    def __init__(self, name, level):
        self.name, self.level = name, level


def test_every_adapted_model_is_paired_against_its_own_prior():
    """adapted - prior per world (the mean over seeds), one Holm family per table; a model that is not adapted
    (adapted == prior everywhere) and the bicycle are left out."""
    worlds = [_World(f"w{i}", "low" if i < 3 else "high") for i in range(6)]
    rng = np.random.default_rng(2)
    prior = {w.name: float(rng.uniform(0.02, 0.04)) for w in worlds}
    gain = {s: {w.name: float(rng.normal(-0.004, 0.002)) for w in worlds} for s in ("0", "1")}
    per_world = {
        "va": {s: {w.name: _row(prior[w.name] + gain[s][w.name], prior[w.name]) for w in worlds} for s in gain},
        "va-fixed": {"0": {w.name: _row(prior[w.name], prior[w.name]) for w in worlds}},
        "bicycle": {"0": {w.name: _row(0.05, 0.18) for w in worlds}},
    }
    out = aggregate(per_world, worlds, ())
    assert set(out["paired_vs_prior"]) == {"va"}
    diffs = [np.mean([gain[s][w.name] for s in gain]) for w in worlds]
    got = out["paired_vs_prior"]["va"]
    want = scipy.stats.ttest_1samp(diffs, 0.0)
    assert got["all"]["mean"] == pytest.approx(np.mean(diffs)) and got["all"]["p"] == pytest.approx(want.pvalue)
    assert got["low"]["mean"] == pytest.approx(np.mean(diffs[:3])) and got["low"]["n"] == 3
    assert out["intervals"] == {"paired_vs_va": 2 * 3, "paired_vs_prior": 3}
    assert all("holm" in d for d in got.values())


def test_every_history_label_is_paired_against_its_motion_only_counterpart():
    """va-hist - va-vel and mlp-hist-tuned - mlp-vel-tuned per world (seed means), one Holm family; a -hist label
    without its -vel counterpart is left out."""
    worlds = [_World(f"w{i}", "low" if i < 2 else "high") for i in range(5)]
    rng = np.random.default_rng(3)
    mse = {label: {w.name: float(rng.uniform(0.01, 0.05)) for w in worlds}
           for label in ("va-vel", "va-hist", "mlp-vel-tuned", "mlp-hist-tuned", "maml-hist")}
    per_world = {label: {"0": {n: _row(v, v + 0.01) for n, v in rows.items()}} for label, rows in mse.items()}
    out = aggregate(per_world, worlds, ())
    assert set(out["paired_vs_vel"]) == {"va-hist", "mlp-hist-tuned"}
    for hist, vel in (("va-hist", "va-vel"), ("mlp-hist-tuned", "mlp-vel-tuned")):
        diffs = [mse[hist][w.name] - mse[vel][w.name] for w in worlds]
        got = out["paired_vs_vel"][hist]
        assert got["all"]["mean"] == pytest.approx(np.mean(diffs))
        assert got["all"]["p"] == pytest.approx(scipy.stats.ttest_1samp(diffs, 0.0).pvalue)
        assert got["high"]["mean"] == pytest.approx(np.mean(diffs[2:])) and got["high"]["n"] == 3
    assert out["intervals"]["paired_vs_vel"] == 2 * 3


def test_every_label_is_paired_against_the_va_with_its_input():
    """mlp-hist-tuned and maml-hist against va-hist, node-vel against va-vel, va-hist and va-vel themselves, mlp
    and the bicycle against va; a -hist label whose VA-hist is absent falls back to va (the values: per-world
    differences of seed means, scipy's one-sample t test as the oracle)."""
    worlds = [_World(f"w{i}", "low" if i < 2 else "high") for i in range(5)]
    rng = np.random.default_rng(4)
    labels = ("va", "va-vel", "va-hist", "mlp", "mlp-hist-tuned", "maml-hist", "node-vel", "bicycle")
    mse = {label: {w.name: float(rng.uniform(0.01, 0.05)) for w in worlds} for label in labels}
    per_world = {label: {"0": {n: _row(v, v + 0.01) for n, v in rows.items()}} for label, rows in mse.items()}
    out = aggregate(per_world, worlds, ())
    want = {"va-vel": "va", "va-hist": "va", "mlp": "va", "mlp-hist-tuned": "va-hist", "maml-hist": "va-hist",
            "node-vel": "va-vel", "bicycle": "va"}
    assert out["paired_vs_va_anchor"] == want
    for label, anchor in want.items():
        diffs = [mse[label][w.name] - mse[anchor][w.name] for w in worlds]
        got = out["paired_vs_va"][label]["all"]
        assert got["mean"] == pytest.approx(np.mean(diffs))
        assert got["p"] == pytest.approx(scipy.stats.ttest_1samp(diffs, 0.0).pvalue)
    assert out["intervals"]["paired_vs_va"] == len(want) * 3
    without = aggregate({lb: rows for lb, rows in per_world.items() if lb != "va-hist"}, worlds, ())
    assert without["paired_vs_va_anchor"]["maml-hist"] == "va"
    alone = aggregate({lb: per_world[lb] for lb in ("va-hist", "mlp-hist-tuned")}, worlds, ())
    assert alone["paired_vs_va_anchor"] == {"mlp-hist-tuned": "va-hist"}


def test_a_va_scored_only_tuned_stands_in_for_its_paper_configuration():
    """``evaluate --no-paper``: mlp-hist-tuned against va-hist-tuned (va-hist absent), never a label against
    itself; under streaming every label against the same-input VA's rls label (its tuned one standing in),
    the values per-world differences as above."""
    worlds = [_World(f"w{i}", "low" if i < 2 else "high") for i in range(4)]
    rng = np.random.default_rng(5)
    labels = ("va-hist-tuned", "va-hist-tuned-dagger", "va-hist-tuned-rls", "mlp-hist-tuned",
              "mlp-hist-tuned-dagger", "va", "va-rls", "bicycle-dagger")
    mse = {label: {w.name: float(rng.uniform(0.01, 0.05)) for w in worlds} for label in labels}
    per_world = {label: {"0": {n: _row(v, v + 0.01) for n, v in rows.items()}} for label, rows in mse.items()}
    out = aggregate(per_world, worlds, ())
    assert out["paired_vs_va_anchor"]["mlp-hist-tuned"] == "va-hist-tuned"
    assert out["paired_vs_va_anchor"]["va-hist-tuned"] == "va"
    assert "va" not in out["paired_vs_va_anchor"]
    want = {"va-hist-tuned": "va-hist-tuned-rls", "va-hist-tuned-dagger": "va-hist-tuned-rls",
            "mlp-hist-tuned": "va-hist-tuned-rls", "mlp-hist-tuned-dagger": "va-hist-tuned-rls",
            "va-hist-tuned-rls": "va-rls", "va": "va-rls", "bicycle-dagger": "va-rls"}
    assert out["paired_vs_rls_anchor"] == want
    for label, anchor in want.items():
        diffs = [mse[label][w.name] - mse[anchor][w.name] for w in worlds]
        assert out["paired_vs_rls"][label]["all"]["mean"] == pytest.approx(np.mean(diffs))
    assert out["intervals"]["paired_vs_rls"] == len(want) * 3
    assert "paired_vs_rls" not in aggregate({lb: per_world[lb] for lb in ("va", "mlp-hist-tuned")}, worlds, ())


# Wilson by hand, z = 1.959964, z^2 = 3.841459: n + z^2 = 8.841459 (n = 5), 23.841459 (n = 20).
# 0/5: centre 1.920729 / 8.841459 = 0.217241 = half-width (z sqrt(0.960365) / 8.841459): [0, 0.434482].
# 3/5: centre 4.920729 / 8.841459 = 0.556552, half z sqrt(1.2 + 0.960365) / 8.841459 = 0.325827.
# 5/5: centre 6.920729 / 8.841459 = 0.782759, half 0.217241: [0.565518, 1].
# 7/20: centre 8.920729 / 23.841459 = 0.374169, half z sqrt(4.55 + 0.960365) / 23.841459 = 0.192977.
BY_HAND = {(0, 5): (0.0, 0.434482), (3, 5): (0.230724, 0.882379), (5, 5): (0.565518, 1.0),
           (7, 20): (0.181192, 0.567146)}


@pytest.mark.parametrize("kn", list(BY_HAND))
def test_wilson_against_hand_computed_values(kn):
    assert wilson(*kn) == pytest.approx(BY_HAND[kn], abs=1e-6)


def test_wilson_against_the_closed_form_and_scipy():
    z = 1.959964
    for n in (1, 2, 5, 7, 20, 100):
        for k in range(n + 1):
            centre = (k + z ** 2 / 2) / (n + z ** 2)
            half = z * math.sqrt(k * (n - k) / n + z ** 2 / 4) / (n + z ** 2)
            lo, hi = wilson(k, n)
            assert (lo, hi) == pytest.approx((max(centre - half, 0.0), min(centre + half, 1.0)), abs=1e-12)
            ci = scipy.stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
            assert (lo, hi) == pytest.approx((ci.low, ci.high), abs=1e-6), (k, n)
    assert Z95 == pytest.approx(1.959964, abs=1e-6)
    for k, n in ((1, 0), (-1, 5), (6, 5)):
        with pytest.raises(ValueError):
            wilson(k, n)


def test_mcnemar_exact_against_closed_forms_and_scipy():
    assert mcnemar_exact(0, 0) == 1.0
    assert mcnemar_exact(0, 1) == 1.0 and mcnemar_exact(1, 1) == 1.0  # min(1, 2 x 1/2), min(1, 2 x 3/4)
    assert mcnemar_exact(0, 5) == pytest.approx(2 / 32) == mcnemar_exact(5, 0)  # 2 x (1/2)^5: the smallest of 5
    assert mcnemar_exact(1, 5) == pytest.approx(2 * (1 + 6) / 64)
    assert mcnemar_exact(2, 8) == pytest.approx(2 * (1 + 10 + 45) / 1024)
    for b in range(0, 25):
        for c in range(0, 25):
            if b + c:
                want = scipy.stats.binomtest(b, b + c, 0.5, alternative="two-sided").pvalue
                assert mcnemar_exact(b, c) == pytest.approx(want, rel=1e-12, abs=1e-300), (b, c)
    with pytest.raises(ValueError):
        mcnemar_exact(-1, 2)
