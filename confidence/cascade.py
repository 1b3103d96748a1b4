"""The PV cascade (`trustloc localize --pv cascade`): render only where γ without PV is unsure.
The paper and InLoc verify every candidate; PV is the slow stage, and most queries do not
need it.

A query's contenders are its valid candidates whose γ under a model without PV is within
`margin` of the query's best γ; its rivals, the valid candidates whose pose is far from the
best one's (beyond the correctness thresholds) with at least `rival_ratio` of its inliers
(the rival feature of `candidate_set`: a twin of the best pose, which γ may rank far below
it, is exactly what PV tells apart). The query is skipped — nothing rendered — when its best
γ already reaches the gate γ0, no contender is far from the best pose, and it has no rival.
Otherwise its contenders and rivals are verified, and γ under a model with PV chooses among
them and is held to that model's own γ0. A skipped query keeps the choice and the γ of the
model without PV.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import numpy as np

from localizer.candidate import Candidate

from .candidate_set import DEFAULT_THRESHOLD, pose_distances
from .stage import FinalPose, finals_of
from .table import CandidateTable, gamma_of, rerank

# chosen on the default building, seeds 0 and 1 (scripts/bench_pv_cascade.py)
DEFAULT_MARGIN = 0.2
DEFAULT_RIVAL_RATIO = 0.7
# with the colour check of every candidate as the first stage: chosen on default seed 1
# (scripts/bench_pv_cascade.py --colour; the γ that sees the colour check ranks most twins
# low already, so only rivals with as many inliers as the best are rendered)
COLOUR_FIRST_RIVAL_RATIO = 1.0


def default_rival_ratio(first_stage_conf: str | None) -> float:
    """The rival ratio of a cascade whose first stage computes `first_stage_conf` for every
    candidate (None: no first stage, γ without PV)."""
    return DEFAULT_RIVAL_RATIO if first_stage_conf is None else COLOUR_FIRST_RIVAL_RATIO


def check_cascade(margin: float, rival_ratio: float) -> None:
    for option, value in (("--pv-margin", margin), ("--pv-rival-ratio", rival_ratio)):
        if not (isinstance(value, int | float) and 0.0 <= value <= 1.0):
            raise ValueError(f"{option} must be a number in [0, 1], got {value!r}")


def to_verify(table: CandidateTable, gamma: np.ndarray,
              candidates: Mapping[str, Sequence[Candidate]], gamma0: float,
              margin: float = DEFAULT_MARGIN, rival_ratio: float = DEFAULT_RIVAL_RATIO,
              threshold: tuple[float, float] = DEFAULT_THRESHOLD) -> dict[str, list[int]]:
    """Per query of `candidates`, the retrieval ranks of the candidates to verify (empty: the
    query is skipped), best γ first. `gamma` is γ without PV of every row of `table`."""
    check_cascade(margin, rival_ratio)
    rows_of = table.rows_by_query()
    poses = {(q, c.rank): c.pose for q, cands in candidates.items() for c in cands}
    plan: dict[str, list[int]] = {}
    for query in candidates:
        rows = np.asarray(rows_of.get(query, []), int)
        rows = rows[table.valid[rows]]
        if not len(rows):
            plan[query] = []
            continue
        rows = rows[np.lexsort((table.rank[rows], -gamma[rows]))]  # best first
        ranks = table.rank[rows]
        t, r = pose_distances([poses[(query, int(rank))] for rank in ranks])
        far = (t[0] > threshold[0]) | (r[0] > threshold[1])
        inliers = table.features["inliers"][rows]
        contender = gamma[rows] >= gamma[rows[0]] - margin
        rival = far & (inliers >= rival_ratio * inliers[0])
        skip = gamma[rows[0]] >= gamma0 and not (contender & far).any() and not rival.any()
        plan[query] = [] if skip else [int(k) for k in ranks[contender | rival]]
    return plan


def with_pv(table: CandidateTable, scores: Mapping[str, Mapping[int, float]]) -> CandidateTable:
    """`table` with the PV feature: each candidate's score, 0 where it was not verified."""
    column = np.array([float(scores.get(str(q), {}).get(int(rank), 0.0))
                       for q, rank in zip(table.query, table.rank, strict=True)])
    return dataclasses.replace(table, features={**table.features, "pv": column})


def cascade_final_poses(table: CandidateTable, candidates: Mapping[str, Sequence[Candidate]],
                        gamma: np.ndarray, gamma0: float, pv_model, pv_gamma0: float,
                        verified: Mapping[str, Sequence[int]]
                        ) -> tuple[dict[str, FinalPose], np.ndarray, np.ndarray]:
    """Each query's final pose after the cascade, the γ of every row that decided (the PV
    model's where verified, else `gamma`, the model without PV), and which rows were
    verified. `table` has the PV feature (`with_pv`)."""
    pv_gamma = gamma_of(pv_model, table)
    verified_sets = {q: set(ranks) for q, ranks in verified.items()}
    row_verified = np.array([int(rank) in verified_sets.get(str(q), ())
                             for q, rank in zip(table.query, table.rank, strict=True)], bool)
    query_verified = np.array([bool(verified_sets.get(str(q))) for q in table.query], bool)
    decided = np.where(row_verified, pv_gamma, gamma)
    rows = rerank(table, np.where(query_verified & ~row_verified, -np.inf, decided))
    finals = finals_of(table, candidates, rows, decided, decided,
                       np.where(query_verified, pv_gamma0, gamma0), gamma0)
    return finals, decided, row_verified
