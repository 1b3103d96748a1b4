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

The sequential cascade (`--pv sequential`) decides while it renders instead: a query's valid
candidates are verified one at a time in order of γ without PV, a candidate whose pose is
within `SAME_POSE` of one already verified is passed over (its render would look the same),
and the query stops at the first candidate whose PV score brings γ with PV to `stop_gamma`
— and to no less than its γ without PV minus `max_drop`: a verification that takes much of a
candidate's confidence away does not convince, however confident it was —, or after
`max_verified` renders. γ with PV chooses among the verified ones, as above. Where
the candidates γ without PV ranks first are right, one render answers; where it is unsure,
the renders go down its list until one is convincing — the right candidate ranked far down
that the rule above leaves unrendered is found this way, and a query with nothing convincing
costs `max_verified` renders, not ten. A candidate's stop is a PV score (`stop_scores`): the
lowest of `STOP_GRID` at which the PV model's γ reaches both, so the rule is the same
numbers wherever it runs (a worker process, or a benchmark replaying full PV's scores).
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
# the sequential cascade's rule: the stop γ chosen on the default building's development seed
# 1 (scripts/bench_pv_cascade.py --sequential) before default seeds 21 and 22 were made; the
# most renders (6 then) and the max drop (none then, i.e. 1) chosen on that seed and the nine
# buildings made for the first rule (default 21-25, large 7-10), then kept over the first rule
# on five buildings made for the choice (default 26-28, large 11-12; see docs/results.md)
DEFAULT_STOP_GAMMA = 0.5
DEFAULT_MAX_VERIFIED = 7
DEFAULT_MAX_DROP = 0.2  # 1: no candidate's γ can drop by more, so only `stop_gamma` counts
DEFAULT_SEQUENTIAL = (DEFAULT_STOP_GAMMA, DEFAULT_MAX_VERIFIED, DEFAULT_MAX_DROP)
SAME_POSE = (0.5, 5.0)  # metres, degrees
# the PV scores (1 / median descriptor distance) a candidate's stop is looked for among
STOP_GRID = np.concatenate([[0.0], np.geomspace(1e-2, 1e3, 251)])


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


def check_sequential(stop_gamma: float, max_verified: int, max_drop: float) -> None:
    for option, value in (("--pv-stop-gamma", stop_gamma), ("--pv-max-drop", max_drop)):
        if isinstance(value, bool) or not (isinstance(value, int | float) and 0 <= value <= 1):
            raise ValueError(f"{option} must be a number in [0, 1], got {value!r}")
    if isinstance(max_verified, bool) or not isinstance(max_verified, int) or max_verified < 1:
        raise ValueError(f"--pv-max-verified must be a whole number >= 1, got {max_verified!r}")


@dataclasses.dataclass(frozen=True)
class SequentialPlan:
    """One query's candidates as the sequential cascade verifies them: retrieval ranks best γ
    without PV first, the PV score at which each one stops the query, which poses are within
    `SAME_POSE` of which (`near[i, j]`), and the most renders."""

    ranks: tuple[int, ...]
    stop_scores: tuple[float, ...]
    near: np.ndarray
    max_verified: int

    def verify(self, score) -> list[int]:
        """The positions (into `ranks`) verified, in turn; `score(i)` verifies the i-th
        candidate and returns its PV score."""
        verified: list[int] = []
        for i in range(len(self.ranks)):
            if len(verified) == self.max_verified:
                break
            if self.near[i, verified].any():
                continue
            verified.append(i)
            if score(i) >= self.stop_scores[i]:
                break
        return verified

    def replay(self, scores: Mapping[int, float]) -> list[int]:
        """The ranks `verify` verifies, in turn, where each candidate's score is known
        (rank → score; e.g. full PV's)."""
        return [self.ranks[i] for i in self.verify(lambda i: scores[self.ranks[i]])]

    def digest(self) -> list:
        """What the plan decides from, for a cache key."""
        return [list(self.ranks), [float(s) for s in self.stop_scores],
                self.near.astype(int).tolist(), self.max_verified]


def stop_scores(table: CandidateTable, pv_model, stop_gamma: float | np.ndarray
                ) -> np.ndarray:
    """Per row, the lowest score of `STOP_GRID` whose γ under `pv_model` reaches `stop_gamma`
    (one for all rows, or each row's own; inf where none does)."""
    stops = np.full(len(table.query), np.inf)
    for score in STOP_GRID[::-1]:  # the lowest that reaches it is written last
        column = np.full(len(table.query), score)
        reached = gamma_of(pv_model, dataclasses.replace(
            table, features={**table.features, "pv": column})) >= stop_gamma
        stops[reached] = score
    return stops


def sequential_plans(table: CandidateTable, gamma: np.ndarray,
                     candidates: Mapping[str, Sequence[Candidate]], pv_model,
                     stop_gamma: float = DEFAULT_STOP_GAMMA,
                     max_verified: int = DEFAULT_MAX_VERIFIED,
                     max_drop: float = DEFAULT_MAX_DROP) -> dict[str, SequentialPlan]:
    """Per query of `candidates`, its sequential plan (no ranks: nothing to verify). `gamma`
    is γ without PV of every row of `table`."""
    check_sequential(stop_gamma, max_verified, max_drop)
    stops = stop_scores(table, pv_model, np.maximum(stop_gamma, gamma - max_drop))
    rows_of = table.rows_by_query()
    poses = {(q, c.rank): c.pose for q, cands in candidates.items() for c in cands}
    plans = {}
    for query in candidates:
        rows = np.asarray(rows_of.get(query, []), int)
        rows = rows[table.valid[rows]]
        rows = rows[np.lexsort((table.rank[rows], -gamma[rows]))]  # best first
        ranks = [int(k) for k in table.rank[rows]]
        t, r = pose_distances([poses[(query, k)] for k in ranks])
        plans[query] = SequentialPlan(tuple(ranks), tuple(float(s) for s in stops[rows]),
                                      (t <= SAME_POSE[0]) & (r <= SAME_POSE[1]), max_verified)
    return plans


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
