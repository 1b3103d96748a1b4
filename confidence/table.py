"""The candidate table: one row per (query, candidate), with features and, for evaluation,
pose errors. The extended dataset, its split and the best-candidate subset (paper, Sec. 5)."""

from __future__ import annotations

from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from core.camera import Camera
from core.errors import DataError
from core.pose import Pose, pose_error
from localizer.candidate import Candidate

from .candidate_set import COVARIANCE, PLANE, PROJECTION, SET_FEATURES, query_set_features
from .features import query_features

MIN_CORRESPONDENCES = 3  # the paper drops pairs with fewer: trivially failed estimates
# A pose that no more than one correspondence beyond PnP's minimal sample of 3 supports is no
# evidence: of the candidates with 3 or 4 inliers of the development seeds, none of 578 was
# right on the default building (seeds 0 and 1) and 1 of 621 on the large one (seed 0), yet
# features relative to the query's other candidates could give one γ 0.99 (a query whose
# only posed candidate has 3 inliers: `support_share` 1, no rival). Such a candidate is not
# valid: γ 0, never chosen or accepted.
MIN_INLIERS = 5
# The share of a run's queries `train` holds out by default (its test split), and the share a
# model file that does not record its own was trained with.
TEST_SHARE = 0.25
PAPER_COLUMNS = ("inliers", "query_coverage", "db_coverage")
FEATURE_COLUMNS = PAPER_COLUMNS + SET_FEATURES + COVARIANCE + PROJECTION + PLANE


@dataclass
class CandidateTable:
    query: np.ndarray  # str per row
    db_name: np.ndarray
    rank: np.ndarray  # retrieval rank
    num_correspondences: np.ndarray
    has_pose: np.ndarray  # bool
    features: dict[str, np.ndarray]
    t_err: np.ndarray | None = None  # metres (inf without pose); None without ground truth
    r_err: np.ndarray | None = None  # degrees
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.query)

    def subset(self, mask: np.ndarray) -> CandidateTable:
        mask = np.asarray(mask)

        def take(a):
            return None if a is None else a[mask]

        return CandidateTable(self.query[mask], self.db_name[mask], self.rank[mask],
                              self.num_correspondences[mask], self.has_pose[mask],
                              {k: v[mask] for k, v in self.features.items()},
                              take(self.t_err), take(self.r_err),
                              {k: v[mask] for k, v in self.extra.items()})

    def defines(self, names: tuple[str, ...]) -> bool:
        """Whether every candidate has a finite value of each of `names` (a run made before a
        feature existed lacks it)."""
        return all(n in self.features and np.isfinite(self.features[n]).all() for n in names)

    def matrix(self, names: tuple[str, ...]) -> np.ndarray:
        missing = [n for n in names if n not in self.features]
        if missing:
            raise DataError(f"the candidates lack the feature(s) {', '.join(missing)}; they "
                             f"have {', '.join(sorted(self.features))}"
                             + (" (run localize with --pv for 'pv'; a --pv cascade run's "
                                "scores cover only the candidates it verified)"
                                if "pv" in missing else ""))
        matrix = np.column_stack([np.asarray(self.features[n], np.float64) for n in names])
        undefined = ~np.isfinite(matrix).all(axis=0)
        if undefined.any():
            bad = [n for n, u in zip(names, undefined, strict=True) if u]
            hint = (" (the run was localized before trustloc kept them; localize into a new "
                    "folder, or rerun its pose stage with --recompute)"
                    if set(bad) & set(COVARIANCE + PROJECTION) else "")
            raise DataError(f"feature(s) {', '.join(bad)} undefined for some candidates{hint}")
        return matrix

    def labels(self, max_t_m: float = 1.0, max_r_deg: float = 10.0) -> np.ndarray:
        if self.t_err is None or self.r_err is None:
            raise DataError("these candidates have no ground truth to label them")
        return (self.t_err <= max_t_m) & (self.r_err <= max_r_deg)

    def rows_by_query(self) -> dict[str, np.ndarray]:
        """Each query's row indices, in table order."""
        order = np.argsort(self.query, kind="stable")
        queries, starts = np.unique(self.query[order], return_index=True)
        return dict(zip(queries.tolist(), np.split(order, starts[1:]), strict=True))

    @property
    def queries(self) -> np.ndarray:
        return np.unique(self.query)

    @property
    def valid(self) -> np.ndarray:
        """Candidates that can be chosen: a pose and at least `MIN_INLIERS` inliers (others
        get γ = 0)."""
        return self.has_pose & (self.features["inliers"] >= MIN_INLIERS)


def extended(table: CandidateTable) -> CandidateTable:
    """Every candidate with at least 3 correspondences (the paper's extended dataset)."""
    return table.subset(table.num_correspondences >= MIN_CORRESPONDENCES)


def held_out_queries(queries, test_share: float = TEST_SHARE, seed: int = 0) -> set[str]:
    """The held-out share of `queries` (names), drawn with `seed` from their sorted list, so
    the split depends only on the names and the seed — not on how localization went."""
    names = np.unique(np.asarray(list(queries), dtype=str))
    shuffled = names[np.random.default_rng(seed).permutation(len(names))]
    return set(shuffled[: int(round(test_share * len(names)))].tolist())


def model_test_share(model) -> float:
    """The share of its run's queries `model` was trained without."""
    return float(model.training_.get("test_share", TEST_SHARE))


def model_held_out(model, queries) -> set[str]:
    """The queries `model` was not trained on: its training split's held-out share."""
    return held_out_queries(queries, model_test_share(model),
                            int(model.training_.get("split_seed", 0)))


def split_by_query(table: CandidateTable, test_share: float = TEST_SHARE, seed: int = 0,
                   queries=None) -> tuple[np.ndarray, np.ndarray]:
    """Boolean train/test masks; all candidates of one query fall on the same side. The split
    is drawn over `queries` (default: the table's own queries)."""
    held_out = held_out_queries(table.queries if queries is None else queries, test_share, seed)
    test = np.array([q in held_out for q in table.query], dtype=bool)
    return ~test, test


def gamma_of(model, table: CandidateTable, recalibrated: bool = True) -> np.ndarray:
    """γ of every candidate of the table under a `ConfidenceModel` (0 where not valid);
    with `recalibrated=False`, before the model's recalibration map (`raw_gamma`)."""
    matrix = table.matrix(model.features_)
    if recalibrated:
        return model.gamma(matrix, valid=table.valid)
    return model.raw_gamma(matrix, table.valid)


def rerank(table: CandidateTable, score: np.ndarray) -> np.ndarray:
    """Each query's pick by `score` among its valid candidates (a row per query; a query
    with no valid candidate gets one of its invalid rows — check `table.valid`)."""
    return best_per_query(table, np.where(table.valid, score, -np.inf))


def best_per_query(table: CandidateTable, score: np.ndarray) -> np.ndarray:
    """Row indices of each query's highest-scoring candidate (ties: better retrieval rank)."""
    order = np.lexsort((table.rank, -np.asarray(score, np.float64), table.query))
    first = np.ones(len(order), dtype=bool)
    first[1:] = table.query[order][1:] != table.query[order][:-1]
    return np.sort(order[first])


def build_table(candidates: Mapping[str, Sequence[Candidate]],
                query_camera: Callable[[str], Camera],
                db_size: Callable[[str], tuple[int, int]],
                pv: Mapping[str, Mapping[int, float]] | None = None,
                truth: Mapping[str, Pose] | None = None,
                unmapped: Collection[str] = (), progress: bool = True,
                candidate_set: bool = True) -> CandidateTable:
    """One row per candidate with its features (inliers, the two coverage scores, the
    candidate-set features of `candidate_set`, PV where given); with `truth` (every query's
    pose), its pose errors. `query_camera(query)` gives the query's camera, `db_size(database
    name)` a database image's (width, height). `progress`: a progress bar over the queries
    (not for one frame of a live loop). `candidate_set=False`: the paper's three features
    only (for readers of the inlier count alone: the other features are most of the time)."""
    rows, inliers_query = [], []
    columns = FEATURE_COLUMNS if candidate_set else PAPER_COLUMNS
    feats: dict[str, list[float]] = {k: [] for k in columns + (("pv",) if pv else ())}
    errors = []
    for query in tqdm(sorted(candidates), desc="confidence features", unit="query",
                      disable=not progress):
        cands = candidates[query]
        if not cands:  # a failed query (its image could not be read): no rows
            continue
        camera = query_camera(query)
        f = query_features([c.inliers_query for c in cands], [c.inliers_db for c in cands],
                           (camera.width, camera.height), [db_size(c.db_name) for c in cands])
        if candidate_set:
            f.update(query_set_features(cands, camera))
        if pv is not None:
            f["pv"] = np.array([float(pv[query].get(c.rank, 0.0)) for c in cands])
        for key in feats:
            feats[key].extend(f[key].tolist())
        for c in cands:
            rows.append((query, c.db_name, c.rank, c.num_correspondences, c.pose is not None))
            inliers_query.append(c.inliers_query)
            if truth is not None:
                errors.append(pose_error(c.pose, truth[query]))
    query, db_name, rank, corr, has_pose = (np.array(col) for col in zip(*rows, strict=True))
    err = np.array(errors, np.float64).reshape(-1, 2) if truth is not None else None
    return CandidateTable(query.astype(str), db_name.astype(str), rank.astype(int),
                          corr.astype(int), has_pose.astype(bool),
                          {k: np.array(v, np.float64) for k, v in feats.items()},
                          None if err is None else err[:, 0], None if err is None else err[:, 1],
                          {"unmapped": np.isin(query.astype(str), list(unmapped)),
                           "inliers_query": _objects(inliers_query)})


def _objects(arrays: list[np.ndarray]) -> np.ndarray:
    out = np.empty(len(arrays), dtype=object)
    out[:] = arrays
    return out
