"""Evaluations whose differences mean something: grouped cross-validation over queries,
bootstrap intervals over queries, paired intervals of a difference, and the gate measured
as a user meets it (γ0 chosen on training queries, precision realised on others).

Every function takes a `CandidateTable` (one row per candidate, with ground truth) and
scores per row; a query is the unit that is resampled and that a fold holds out whole.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from . import metrics as cm
from .gate import gate_for_precision
from .table import CandidateTable, rerank

TARGET_PRECISIONS = (0.8, 0.9, 0.95)


def query_folds(queries, k: int, seed: int = 0) -> list[np.ndarray]:
    """`k` disjoint sets of query names covering every query once (grouped K-fold)."""
    names = np.unique(np.asarray(list(queries), dtype=str))
    if not 2 <= k <= len(names):
        raise ValueError(f"--cv needs 2 ≤ K ≤ the number of queries ({len(names)}), got {k}")
    shuffled = names[np.random.default_rng(seed).permutation(len(names))]
    return [np.sort(part) for part in np.array_split(shuffled, k)]


def out_of_fold(table: CandidateTable, fit: Callable[[CandidateTable], Callable],
                k: int, seed: int = 0) -> tuple[np.ndarray, list[np.ndarray]]:
    """Scores of every row from a model that never saw its query: `fit(train_table)` returns
    a function of a table giving its rows' scores. Returns the scores and the folds."""
    folds = query_folds(table.query, k, seed)
    scores = np.full(len(table), np.nan)
    for test_queries in folds:
        in_test = np.isin(table.query, test_queries)
        score = fit(table.subset(~in_test))
        scores[in_test] = score(table.subset(in_test))
    return scores, folds


def finals(table: CandidateTable, score: np.ndarray, threshold: tuple[float, float],
           value: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                     np.ndarray]:
    """Each query's choice by `score`: (query, its `value` — the score itself unless a gate
    model's γ is given —, correct, unmapped), a row per query."""
    rows = rerank(table, score)
    value = score if value is None else value
    correct = table.labels(*threshold)[rows] & table.valid[rows]
    return (table.query[rows], np.where(table.valid[rows], value[rows], 0.0), correct,
            table.extra["unmapped"][rows])


def aurc(score: np.ndarray, correct: np.ndarray) -> float | None:
    """Area under the risk–coverage curve (mean error rate over coverages; lower is better)."""
    if len(score) == 0:
        return None
    _, precision = cm.risk_coverage(score, correct)
    return float(np.mean(1.0 - precision))


def _pr(score: np.ndarray, labels: np.ndarray) -> tuple[float | None, float | None]:
    """(trapezoidal PR-AUC, average precision) as `metrics.pr_auc` and
    `metrics.average_precision` compute them with scikit-learn, in numpy alone (the
    bootstrap computes them thousands of times)."""
    positives = labels.sum()
    if positives == 0:
        return None, None
    order = np.argsort(-score, kind="mergesort")
    s, y = score[order], labels[order]
    last = np.r_[np.nonzero(np.diff(s))[0], len(s) - 1]  # the last row of each distinct score
    tps = np.cumsum(y)[last]
    fps = last + 1 - tps
    precision = np.r_[(tps / (tps + fps))[::-1], 1.0]  # recall decreasing to 0
    recall = np.r_[(tps / positives)[::-1], 0.0]
    ap = float(-np.sum(np.diff(recall) * precision[:-1]))
    return float(np.trapezoid(precision[::-1], recall[::-1])), ap


def _first_per_group(group: np.ndarray, keys: tuple) -> np.ndarray:
    """Rows of the first element of each group when sorted by `keys` (last key first)."""
    if len(group) == 0:
        return np.zeros(0, int)
    order = np.lexsort((*keys, group))
    first = np.r_[True, group[order][1:] != group[order][:-1]]
    return order[first]


@dataclass
class _Rows:
    """The columns the ranking metrics read, with integer query ids."""

    qid: np.ndarray
    rank: np.ndarray
    extended: np.ndarray
    label: np.ndarray
    valid: np.ndarray
    inliers: np.ndarray

    @classmethod
    def of(cls, table: CandidateTable, threshold) -> _Rows:
        _, qid = np.unique(table.query, return_inverse=True)
        return cls(qid, table.rank, table.num_correspondences >= 3,
                   table.labels(*threshold), table.valid, table.features["inliers"])

    def take(self, rows: np.ndarray, qid: np.ndarray) -> _Rows:
        return _Rows(qid, self.rank[rows], self.extended[rows], self.label[rows],
                     self.valid[rows], self.inliers[rows])


def _ranking(r: _Rows, scores: Mapping[str, np.ndarray]) -> dict[str, dict]:
    ext = np.nonzero(r.extended)[0]
    best = ext[_first_per_group(r.qid[ext], (r.rank[ext], -r.inliers[ext]))]
    num_queries = len(np.unique(r.qid))
    out = {}
    for name, score in scores.items():
        masked = np.where(r.valid, score, -np.inf)
        chosen = _first_per_group(r.qid, (r.rank, -masked))
        correct = r.label[chosen] & r.valid[chosen]
        final = np.where(r.valid[chosen], score[chosen], 0.0)
        pr_best, ap_best = _pr(score[best], r.label[best])
        pr_ext, _ = _pr(score[ext], r.label[ext])
        out[name] = {"pr_auc_best": pr_best, "ap_best": ap_best, "pr_auc_extended": pr_ext,
                     "accuracy": float(correct.sum() / num_queries) if num_queries else None,
                     "aurc": aurc(final, correct)}
    return out


def ranking_metrics(table: CandidateTable, scores: Mapping[str, np.ndarray],
                    threshold: tuple[float, float]) -> dict[str, dict[str, float | None]]:
    """Per score: PR-AUC and AP on the best-candidate set (each query's most-inliers
    candidate of the extended set, the paper's) and the extended set, accuracy after
    reranking by the score, and AURC of the reranked finals."""
    return _ranking(_Rows.of(table, threshold), {k: np.asarray(v, np.float64)
                                                 for k, v in scores.items()})


def _weighted_pr(score: np.ndarray, labels: np.ndarray, query: np.ndarray,
                 counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`_pr` of rows (score, labels, query index) in every bootstrap sample at once: each
    sample (a row of `counts`, samples × queries) holds every row of a query as many times as
    it drew the query. A score none of a sample's rows has adds a point equal to its
    neighbour (no area); NaN where a sample has no positive."""
    nan = np.full(len(counts), np.nan)
    if len(score) == 0:
        return nan, nan
    order = np.argsort(-score, kind="mergesort")
    last = np.r_[np.nonzero(np.diff(score[order]))[0], len(score) - 1]
    weight = counts[:, query[order]].astype(np.float64)
    tps = np.cumsum(weight * labels[order], axis=1)[:, last]
    seen = np.cumsum(weight, axis=1)[:, last]
    positives = tps[:, -1:]
    with np.errstate(invalid="ignore", divide="ignore"):
        precision = np.where(seen > 0, tps / seen, 1.0)  # 1: no row yet, as at recall 0
        recall = tps / positives
    ones = np.ones((len(counts), 1))
    precision_down = np.hstack([precision[:, ::-1], ones])  # recall decreasing to 0, as `_pr`
    recall_down = np.hstack([recall[:, ::-1], 0.0 * ones])
    ap = -np.sum(np.diff(recall_down, axis=1) * precision_down[:, :-1], axis=1)
    auc = np.trapezoid(precision_down[:, ::-1], recall_down[:, ::-1], axis=1)
    none = positives[:, 0] == 0
    return np.where(none, np.nan, auc), np.where(none, np.nan, ap)


def _resampled_ranking(r: _Rows, scores: Mapping[str, np.ndarray], draws: np.ndarray
                       ) -> dict[str, dict[str, np.ndarray]]:
    """`_ranking` of every bootstrap sample (a row of `draws`: the query indices drawn, a
    query drawn twice counting twice) at once, NaN for None. A query's choices do not depend
    on the sample that holds it (its best candidate, each score's final), so they are found
    once; each sample only weighs them by its draws."""
    num_samples, n = draws.shape
    counts = np.bincount((np.arange(num_samples)[:, None] * n + draws).ravel(),
                         minlength=num_samples * n).reshape(num_samples, n)
    ext = np.nonzero(r.extended)[0]
    best = ext[_first_per_group(r.qid[ext], (r.rank[ext], -r.inliers[ext]))]
    out = {}
    for name, score in scores.items():
        chosen = _first_per_group(r.qid, (r.rank, -np.where(r.valid, score, -np.inf)))
        correct = r.label[chosen] & r.valid[chosen]
        final = np.where(r.valid[chosen], score[chosen], 0.0)[draws]
        order = np.argsort(-final, axis=1, kind="stable")  # `aurc` of each sample's finals
        hits = np.take_along_axis(correct[draws], order, axis=1)
        precision = np.cumsum(hits, axis=1) / np.arange(1, n + 1)
        pr_best, ap_best = _weighted_pr(score[best], r.label[best], r.qid[best], counts)
        pr_ext, _ = _weighted_pr(score[ext], r.label[ext], r.qid[ext], counts)
        out[name] = {"pr_auc_best": pr_best, "ap_best": ap_best, "pr_auc_extended": pr_ext,
                     "accuracy": (counts @ correct) / n,
                     "aurc": np.mean(1.0 - precision, axis=1)}
    return out


_SAMPLE_BLOCK = 200  # bootstrap samples computed at once (memory: samples × rows floats)


def bootstrap(table: CandidateTable, scores: Mapping[str, np.ndarray],
              threshold: tuple[float, float], baseline: str = "inliers",
              num_samples: int = 1000, seed: int = 0, level: float = 0.95) -> dict:
    """95% intervals (percentile bootstrap over queries) of every ranking metric of every
    score, and of each score's difference to `baseline` on the same resampled queries
    (paired). Returns {"value", "interval", "difference", "difference_interval"} per score
    and metric."""
    rows_of = _Rows.of(table, threshold)
    scores = {k: np.asarray(v, np.float64) for k, v in scores.items()}
    point = _ranking(rows_of, scores)
    n = len(np.unique(rows_of.qid))
    draws = np.random.default_rng(seed).integers(n, size=(num_samples, n))
    blocks = [_resampled_ranking(rows_of, scores, draws[k:k + _SAMPLE_BLOCK])
              for k in range(0, num_samples, _SAMPLE_BLOCK)]
    samples = {s: {m: np.concatenate([b[s][m] for b in blocks]) for m in point[s]}
               for s in scores}
    alpha = (1.0 - level) / 2
    out: dict = {}
    for s, metrics in point.items():
        out[s] = {}
        for m, v in metrics.items():
            lo, hi = np.nanquantile(samples[s][m], [alpha, 1 - alpha])
            dlo, dhi = np.nanquantile(samples[s][m] - samples[baseline][m], [alpha, 1 - alpha])
            base = point[baseline][m]
            out[s][m] = {"value": v, "interval": [float(lo), float(hi)],
                         "difference": None if v is None or base is None else v - base,
                         "difference_interval": [float(dlo), float(dhi)]}
    return out


def beats(result: dict, metric: str, lower_is_better: bool = False) -> bool:
    """Whether a score's paired interval of the difference to the baseline excludes 0 on the
    better side."""
    lo, hi = result[metric]["difference_interval"]
    return hi < 0 if lower_is_better else lo > 0


def gate_metrics(train: tuple[np.ndarray, np.ndarray], test: tuple[np.ndarray, np.ndarray,
                 np.ndarray], targets=TARGET_PRECISIONS) -> dict[str, dict]:
    """At each target precision: γ0 chosen on the training finals (score, correct), and on the
    test finals (score, correct, unmapped) the share of mapped queries accepted, the
    realised precision, and the share of unmapped queries accepted."""
    out = {}
    score, correct, unmapped = test
    for target in targets:
        gamma0 = gate_for_precision(train[0], train[1], target)
        accepted = score >= gamma0
        mapped = ~unmapped
        out[str(target)] = {
            "threshold": gamma0 if np.isfinite(gamma0) else None,
            "accepted_mapped": float(accepted[mapped].mean()) if mapped.any() else None,
            "accepted": float(accepted.mean()) if len(accepted) else None,
            "precision": float(correct[accepted].mean()) if accepted.any() else None,
            "accepted_unmapped": float(accepted[unmapped].mean()) if unmapped.any() else None,
        }
    return out
