"""Evaluation against ground truth: accuracy at thresholds, median errors, retrieval recall."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from core.pose import Pose, is_correct, pose_error, threshold_key
from localizer.candidate import Candidate, pick_by_inliers

THRESHOLDS = ((0.05, 5.0), (0.25, 10.0), (0.5, 10.0), (1.0, 10.0), (1.5, 10.0))
RELEVANT_DB = (3.0, 30.0)
"""A database image is relevant to a query when its camera is within 3 m and 30° of the
query's: retrieval recall@k is the share of queries with a relevant image in the top k."""


def accuracy(chosen: Mapping[str, Pose | None], truth: Mapping[str, Pose],
             thresholds=THRESHOLDS) -> dict[str, float]:
    names = sorted(truth)
    return {threshold_key(t, r): float(np.mean([is_correct(chosen.get(n), truth[n], t, r)
                                                for n in names])) for t, r in thresholds}


def median_error(chosen: Mapping[str, Pose | None], truth: Mapping[str, Pose]) -> dict:
    errors = np.array([pose_error(chosen.get(n), truth[n]) for n in sorted(truth)])
    t, r = np.median(errors, axis=0)
    return {"t_m": float(t) if math.isfinite(t) else None,
            "R_deg": float(r) if math.isfinite(r) else None}


def oracle_accuracy(candidates: Mapping[str, Sequence[Candidate]], truth: Mapping[str, Pose],
                    thresholds=THRESHOLDS) -> dict[str, float]:
    """The share of queries for which any candidate is correct."""
    out = {}
    for t, r in thresholds:
        out[threshold_key(t, r)] = float(np.mean([
            any(is_correct(c.pose, truth[q], t, r) for c in candidates.get(q, []))
            for q in sorted(truth)]))
    return out


def retrieval_recall(candidates: Mapping[str, Sequence[Candidate]], truth: Mapping[str, Pose],
                     db_pose: Callable[[str], Pose], ks=(1, 5, 10)) -> dict[str, float]:
    max_t, max_r = RELEVANT_DB
    hits = {k: [] for k in ks}
    for q in sorted(truth):
        ranked = sorted(candidates.get(q, []), key=lambda c: c.rank)
        relevant = [is_correct(db_pose(c.db_name), truth[q], max_t, max_r) for c in ranked]
        for k in ks:
            hits[k].append(any(relevant[:k]))
    return {str(k): float(np.mean(v)) for k, v in hits.items()}


def localization_metrics(candidates: Mapping[str, Sequence[Candidate]],
                         truth: Mapping[str, Pose], db_pose: Callable[[str], Pose],
                         timings: Mapping[str, Mapping[str, float]],
                         by_pv: Mapping[str, Pose] | None = None) -> dict:
    """RUN/metrics.json of `trustloc localize` (the keys the README lists)."""
    by_inliers = {q: (c.pose if (c := pick_by_inliers(cs)) else None)
                  for q, cs in candidates.items()}
    stages = sorted({s for t in timings.values() for s in t})
    out = {
        "num_queries": len(truth),
        "retrieval_recall": retrieval_recall(candidates, truth, db_pose),
        "accuracy": {"oracle": oracle_accuracy(candidates, truth),
                     "inliers": accuracy(by_inliers, truth)},
        "median_error": {"inliers": median_error(by_inliers, truth)},
        "timing_s_per_query": {s: float(np.mean([t.get(s, 0.0) for t in timings.values()]))
                               for s in stages},
    }
    if by_pv is not None:
        out["accuracy"]["pv"] = accuracy(by_pv, truth)
        out["median_error"]["pv"] = median_error(by_pv, truth)
    return out
