"""Precision–recall, ROC, calibration and gating metrics, with "correct" as the positive."""

from __future__ import annotations

import numpy as np

# sklearn.metrics is imported where it is used: it takes a second to import, and commands
# that compute no metric (localize without a model, --help) should not pay for it


def pr_curve(scores: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(precision, recall) of the PR curve, recall decreasing from 1 to 0."""
    from sklearn.metrics import precision_recall_curve

    precision, recall, _ = precision_recall_curve(np.asarray(labels, bool),
                                                  np.asarray(scores, np.float64))
    return precision, recall


def pr_auc(scores: np.ndarray, labels: np.ndarray) -> float | None:
    """Trapezoidal area under the PR curve (None when there is no positive)."""
    labels = np.asarray(labels, bool)
    if labels.sum() == 0:
        return None
    from sklearn.metrics import auc

    precision, recall = pr_curve(scores, labels)
    return float(auc(recall, precision))


def average_precision(scores: np.ndarray, labels: np.ndarray) -> float | None:
    from sklearn.metrics import average_precision_score

    labels = np.asarray(labels, bool)
    return float(average_precision_score(labels, scores)) if labels.sum() else None


def roc_auc(scores: np.ndarray, labels: np.ndarray) -> float | None:
    labels = np.asarray(labels, bool)
    if labels.all() or not labels.any():
        return None
    from sklearn.metrics import roc_auc_score

    return float(roc_auc_score(labels, scores))


def reliability(gamma: np.ndarray, labels: np.ndarray, bins: int = 10) -> dict:
    """Per equal-width bin of γ: mean γ, observed accuracy, count; and ECE and Brier score."""
    gamma = np.asarray(gamma, np.float64)
    labels = np.asarray(labels, np.float64)
    edges = np.linspace(0.0, 1.0, bins + 1)
    which = np.clip(np.digitize(gamma, edges[1:-1]), 0, bins - 1)
    count = np.bincount(which, minlength=bins)
    mean_gamma = np.bincount(which, gamma, bins) / np.maximum(count, 1)
    accuracy = np.bincount(which, labels, bins) / np.maximum(count, 1)
    ece = float(np.sum(count / max(len(gamma), 1) * np.abs(accuracy - mean_gamma)))
    return {"edges": edges.tolist(), "mean_gamma": mean_gamma.tolist(),
            "accuracy": accuracy.tolist(), "count": count.tolist(), "ece": ece,
            "brier": float(np.mean((gamma - labels) ** 2)) if len(gamma) else None}


def threshold_for_precision(scores: np.ndarray, labels: np.ndarray, target: float) -> float:
    """The smallest score threshold whose accepted set has precision ≥ target (on training
    data); +inf when no threshold reaches it (accept nothing)."""
    scores = np.asarray(scores, np.float64)
    labels = np.asarray(labels, bool)
    order = np.argsort(-scores, kind="stable")
    s, lab = scores[order], labels[order]
    precision = np.cumsum(lab) / np.arange(1, len(lab) + 1)
    last_of_value = np.r_[s[1:] != s[:-1], True]  # a threshold accepts all equal scores
    ok = np.nonzero((precision >= target) & last_of_value)[0]
    return float(s[ok[-1]]) if len(ok) else float("inf")


def wilson_interval(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95% by default): the p for which
    successes/trials lies within z standard errors √(p(1 − p)/trials) of p. Unlike the
    normal approximation it stays inside [0, 1] and is not empty at 0 or all successes,
    which is what a gate's precision on a few dozen held-out queries needs."""
    if trials <= 0 or not 0 <= successes <= trials:
        raise ValueError(f"need 0 <= successes <= trials and trials > 0, got {successes} of "
                         f"{trials}")
    share, z2 = successes / trials, z * z
    centre = (share + z2 / (2 * trials)) / (1 + z2 / trials)
    half = z * np.sqrt(share * (1 - share) / trials + z2 / (4 * trials * trials)) / (
        1 + z2 / trials)
    low = 0.0 if successes == 0 else max(centre - half, 0.0)  # exact at the ends, where
    high = 1.0 if successes == trials else min(centre + half, 1.0)  # rounding would miss
    return float(low), float(high)


def gate_report(scores: np.ndarray, labels: np.ndarray, threshold: float,
                unmapped: np.ndarray | None = None) -> dict:
    """Precision (with its 95% Wilson interval over the accepted queries) and share accepted
    at `threshold`; share of unmapped queries accepted."""
    scores, labels = np.asarray(scores, np.float64), np.asarray(labels, bool)
    accepted = scores >= threshold
    num_accepted, num_correct = int(accepted.sum()), int(labels[accepted].sum())
    out = {"gamma0": threshold if np.isfinite(threshold) else None,
           "precision": num_correct / num_accepted if num_accepted else None,
           "accepted": num_accepted, "correct": num_correct,
           "precision_interval": (list(wilson_interval(num_correct, num_accepted))
                                  if num_accepted else None),
           "accepted_fraction": float(accepted.mean()) if len(accepted) else None}
    if unmapped is not None and np.any(unmapped):
        out["unmapped_accepted_fraction"] = float(accepted[np.asarray(unmapped, bool)].mean())
    return out


def risk_coverage(scores: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Share accepted vs precision when accepting the top-scored first."""
    order = np.argsort(-np.asarray(scores, np.float64), kind="stable")
    lab = np.asarray(labels, bool)[order]
    n = np.arange(1, len(lab) + 1)
    return n / max(len(lab), 1), np.cumsum(lab) / n
