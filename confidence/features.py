"""Per-candidate features for the confidence model and the named feature sets."""

from __future__ import annotations

import numpy as np

from .coverage import DEFAULT_FRACTION, coverage_score

FEATURES = ("inliers", "query_coverage", "db_coverage", "pv")
FEATURE_SETS: dict[str, tuple[str, ...]] = {
    "inliers": ("inliers",),
    "inliers+db": ("inliers", "db_coverage"),
    "inliers+query": ("inliers", "query_coverage"),
    "query+db": ("query_coverage", "db_coverage"),
    "full": ("inliers", "query_coverage", "db_coverage"),
    "full+pv": ("inliers", "query_coverage", "db_coverage", "pv"),
}


def resolve_features(features: str | tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """A feature-set name or an explicit list, validated."""
    if isinstance(features, str):
        if features not in FEATURE_SETS:
            raise ValueError(f"unknown feature set {features!r}; choose one of "
                             f"{', '.join(FEATURE_SETS)}")
        return FEATURE_SETS[features]
    names = tuple(features)
    unknown = [f for f in names if f not in FEATURES]
    if unknown or not names:
        raise ValueError(f"unknown features {unknown}; known: {', '.join(FEATURES)}")
    return names


def candidate_features(inliers_query: np.ndarray, inliers_db: np.ndarray,
                       query_size: tuple[int, int], db_size: tuple[int, int],
                       fraction: float = DEFAULT_FRACTION) -> dict[str, float]:
    """x1 = inlier count, x2 = query coverage, x3 = database coverage of one candidate."""
    return {
        "inliers": float(len(inliers_query)),
        "query_coverage": coverage_score(inliers_query, *query_size, fraction),
        "db_coverage": coverage_score(inliers_db, *db_size, fraction),
    }
