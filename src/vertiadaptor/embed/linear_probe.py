"""A linear probe: multinomial logistic regression on standardised inputs, fitted by full-batch L-BFGS in
float64 (deterministic), and its report on held-out samples (accuracy, ceiling, balanced accuracy, per class,
per group, confusion). The embedding quality check (``probe.py``) reads terrain codes with it."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F


@dataclasses.dataclass
class LinearProbe:
    """A fitted multinomial logistic regression on standardised inputs."""

    labels: np.ndarray  # (K,) the label values seen in training, sorted
    mean: torch.Tensor  # (D,) float64
    std: torch.Tensor  # (D,) float64
    weight: torch.Tensor  # (D, K) float64
    bias: torch.Tensor  # (K,) float64
    iterations: int
    loss: float

    def logits(self, x) -> torch.Tensor:
        """(N, D) -> (N, K) float64."""
        z = (torch.as_tensor(np.asarray(x), dtype=torch.float64) - self.mean) / self.std
        return z @ self.weight + self.bias

    def predict(self, x) -> np.ndarray:
        """(N, D) -> (N,) predicted label values."""
        return self.labels[self.logits(x).argmax(-1).numpy()]


def fit_linear_probe(x, y, l2: float = 1e-3, max_iter: int = 500) -> LinearProbe:
    """Multinomial logistic regression from x (N, D) to integer labels y (N,).

    Inputs are standardised with their own mean and sd (constant dimensions are
    left at 0); loss = mean cross-entropy + ``l2 * ||W||^2``; full-batch
    L-BFGS (strong Wolfe line search) in float64 from zero weights, so the fit
    is deterministic. One label value gives a constant predictor.
    """
    x = torch.as_tensor(np.asarray(x), dtype=torch.float64)
    y = np.asarray(y).astype(np.int64)
    if x.ndim != 2 or len(x) != len(y) or len(y) == 0:
        raise ValueError(f"x must be (N, D) and y (N,) with N >= 1, got {tuple(x.shape)} and {y.shape}")
    if not torch.isfinite(x).all():
        raise ValueError("probe inputs must be finite")
    labels = np.unique(y)
    target = torch.from_numpy(np.searchsorted(labels, y))
    mean = x.mean(0)
    std = x.std(0, unbiased=False)
    std = torch.where(std > 1e-12, std, torch.ones_like(std))
    z = (x - mean) / std
    k, d = len(labels), x.shape[1]
    weight = torch.zeros(d, k, dtype=torch.float64, requires_grad=True)
    bias = torch.zeros(k, dtype=torch.float64, requires_grad=True)
    if k == 1:
        return LinearProbe(labels, mean, std, weight.detach(), bias.detach(), 0, 0.0)
    opt = torch.optim.LBFGS([weight, bias], lr=1.0, max_iter=int(max_iter), max_eval=int(max_iter) * 2,
                            tolerance_grad=1e-9, tolerance_change=1e-12, history_size=20,
                            line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = F.cross_entropy(z @ weight + bias, target) + l2 * (weight ** 2).sum()
        loss.backward()
        return loss

    with torch.enable_grad():
        opt.step(closure)
        loss = float(closure().detach())
    iterations = int(opt.state[opt.param_groups[0]["params"][0]].get("n_iter", 0))
    return LinearProbe(labels, mean, std, weight.detach(), bias.detach(), iterations, loss)


def probe_report(train_x, train_y, test_x, test_y, names: dict[int, str] | None = None, l2: float = 1e-3,
                 max_iter: int = 500, test_groups: Sequence[str] | None = None) -> dict:
    """Fit a probe on (train_x, train_y), score it on (test_x, test_y).

    Returns ``accuracy`` (unseen), ``accuracy_seen_labels`` (unseen samples whose label occurs in
    training), ``ceiling`` (the fraction of those: the best a probe can do), ``train_accuracy``,
    ``majority_accuracy``
    (predicting the most frequent training label), ``balanced_accuracy`` (mean
    recall over the labels present in the test set), ``chance`` (1 / labels
    seen in training), sample counts, ``per_class`` {name: {train, unseen,
    accuracy}} and ``confusion`` (rows: true label, columns: predicted label,
    both over every label of either set); with ``test_groups`` (N_test,) names (the worlds), also
    ``per_group`` {name: {unseen, accuracy, ceiling}}.
    """
    train_y, test_y = np.asarray(train_y).astype(np.int64), np.asarray(test_y).astype(np.int64)
    names = names or {}
    probe = fit_linear_probe(train_x, train_y, l2, max_iter)
    pred_test, pred_train = probe.predict(test_x), probe.predict(train_x)
    values, counts = np.unique(train_y, return_counts=True)
    majority = values[np.argmax(counts)]
    everything = np.union1d(train_y, test_y)
    col = {v: i for i, v in enumerate(everything)}
    confusion = np.zeros((len(everything), len(everything)), np.int64)
    for t, p in zip(test_y, pred_test):
        confusion[col[t], col[p]] += 1
    per_class, recalls = {}, []
    for v in everything:
        m = test_y == v
        acc = float((pred_test[m] == v).mean()) if m.any() else None
        if acc is not None:
            recalls.append(acc)
        per_class[names.get(int(v), str(int(v)))] = {"train": int((train_y == v).sum()), "unseen": int(m.sum()),
                                                     "accuracy": acc}
    seen = np.isin(test_y, probe.labels)
    per_group = {}
    if test_groups is not None:
        groups = np.asarray(test_groups)
        for g in sorted(set(groups.tolist())):
            m = groups == g
            per_group[g] = {"unseen": int(m.sum()), "accuracy": float((pred_test[m] == test_y[m]).mean()),
                            "ceiling": float(seen[m].mean())}
    return {"accuracy": float((pred_test == test_y).mean()) if len(test_y) else None,
            "accuracy_seen_labels": float((pred_test[seen] == test_y[seen]).mean()) if seen.any() else None,
            "ceiling": float(seen.mean()) if len(test_y) else None,
            "train_accuracy": float((pred_train == train_y).mean()),
            "majority_accuracy": float((test_y == majority).mean()) if len(test_y) else None,
            "majority_label": names.get(int(majority), str(int(majority))),
            "balanced_accuracy": float(np.mean(recalls)) if recalls else None,
            "chance": 1.0 / len(probe.labels), "train_samples": len(train_y), "unseen_samples": len(test_y),
            "unseen_labels_not_in_training": [names.get(int(v), str(int(v))) for v in np.setdiff1d(test_y, train_y)],
            "per_class": per_class, **({"per_group": per_group} if test_groups is not None else {}),
            "confusion": {"labels": [names.get(int(v), str(int(v))) for v in everything],
                          "rows": "true label", "columns": "predicted label", "matrix": confusion.tolist()},
            "l2": float(l2), "iterations": probe.iterations, "loss": probe.loss}
