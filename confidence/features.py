"""Per-candidate features for the confidence model and the named feature sets."""

from __future__ import annotations

import numpy as np

from .candidate_set import AGREEMENT, COVARIANCE, PLANE, PNP, PROJECTION, RIVAL, SET_FEATURES
from .coverage import DEFAULT_FRACTION, coverage_scores

PAPER_FEATURES = ("inliers", "query_coverage", "db_coverage")
FEATURES = PAPER_FEATURES + SET_FEATURES + COVARIANCE + PROJECTION + PLANE + ("pv",)
FEATURE_SETS: dict[str, tuple[str, ...]] = {
    # the paper's (Sec. 4 and Table III)
    "inliers": ("inliers",),
    "inliers+db": ("inliers", "db_coverage"),
    "inliers+query": ("inliers", "query_coverage"),
    "query+db": ("query_coverage", "db_coverage"),
    "full": PAPER_FEATURES,
    "full+pv": PAPER_FEATURES + ("pv",),
    # beyond it: features that look across the query's candidates (`candidate_set`)
    "full+rival": PAPER_FEATURES + RIVAL,
    "full+agreement": PAPER_FEATURES + AGREEMENT,
    "full+pnp": PAPER_FEATURES + PNP,
    "all": PAPER_FEATURES + SET_FEATURES,
    "all+pv": PAPER_FEATURES + SET_FEATURES + ("pv",),
    # the PnP refinement's pose covariance, apart from `all` (measured before it existed)
    "full+covariance": PAPER_FEATURES + COVARIANCE,
    "all+covariance": PAPER_FEATURES + SET_FEATURES + COVARIANCE,
    # the map around the pose seen from it (`localizer.projection`), apart from `all` too
    "full+projection": PAPER_FEATURES + PROJECTION,
    "all+projection": PAPER_FEATURES + SET_FEATURES + PROJECTION,
    "all+projection+pv": PAPER_FEATURES + SET_FEATURES + PROJECTION + ("pv",),
    # the inliers' support off their dominant plane (`candidate_set`), apart from `all` too
    "full+plane": PAPER_FEATURES + PLANE,
    "all+projection+plane": PAPER_FEATURES + SET_FEATURES + PROJECTION + PLANE,
}


# The direction in which each feature may move γ when a model is asked to keep to it (the
# boosted model's `monotone`): more inliers, coverage, agreement, support or retrieval score
# can only make a pose likelier right, a stronger far rival, a larger reprojection error or a
# later retrieval rank only less. Features not named here are left free.
MONOTONE: dict[str, int] = {
    "inliers": 1, "query_coverage": 1, "db_coverage": 1, "agree_count": 1,
    "agree_inliers": 1, "support_share": 1, "inlier_ratio": 1, "projected_support": 1,
    "rival_margin": 1, "retrieval_score": 1, "log_off_plane": 1,
    "rival_ratio": -1, "reproj_median": -1, "retrieval_rank": -1,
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


def query_features(inliers_query: list[np.ndarray], inliers_db: list[np.ndarray],
                   query_size: tuple[int, int], db_sizes: list[tuple[int, int]],
                   fraction: float = DEFAULT_FRACTION) -> dict[str, np.ndarray]:
    """x1 = inlier count, x2 = query coverage, x3 = database coverage of each of one query's
    candidates, the coverages computed in one vectorised pass per image size."""
    db_coverage = np.zeros(len(inliers_db))
    for size in sorted(set(db_sizes)):
        same = [i for i, s in enumerate(db_sizes) if s == size]
        db_coverage[same] = coverage_scores([inliers_db[i] for i in same], *size, fraction)
    return {
        "inliers": np.array([len(p) for p in inliers_query], np.float64),
        "query_coverage": coverage_scores(inliers_query, *query_size, fraction),
        "db_coverage": db_coverage,
    }


def candidate_features(inliers_query: np.ndarray, inliers_db: np.ndarray,
                       query_size: tuple[int, int], db_size: tuple[int, int],
                       fraction: float = DEFAULT_FRACTION) -> dict[str, float]:
    """The three features of one candidate."""
    features = query_features([inliers_query], [inliers_db], query_size, [db_size], fraction)
    return {name: float(values[0]) for name, values in features.items()}
