"""The confidence stage of a run: γ of every candidate, the rerank by γ, the gate, and each
query's final pose as a typed record. The pipeline builds the table, calls this and writes
what it returns."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from core.pose import Pose
from localizer.candidate import Candidate

from .model import ConfidenceModel
from .table import CandidateTable, gamma_of, rerank


@dataclass(frozen=True)
class FinalPose:
    """A query's final pose: the candidate with the largest γ, accepted when γ ≥ γ0."""

    query: str
    candidate: Candidate | None  # None when no candidate has a pose and an inlier
    gamma: float  # the chosen candidate's γ (0 without one)
    gamma0: float  # the gate it was held to

    @property
    def accepted(self) -> bool:
        return self.candidate is not None and self.gamma >= self.gamma0

    @property
    def pose(self) -> Pose | None:
        return None if self.candidate is None else self.candidate.pose

    @property
    def rank(self) -> int | None:
        return None if self.candidate is None else self.candidate.rank


def final_poses(table: CandidateTable, candidates: Mapping[str, Sequence[Candidate]],
                model: ConfidenceModel, gamma0: float) -> tuple[dict[str, FinalPose],
                                                                np.ndarray]:
    """Each query's final pose (every query of `candidates`, also those without a row), and
    γ of every row of `table`."""
    gamma = gamma_of(model, table)
    by_rank = {(query, c.rank): c for query, cands in candidates.items() for c in cands}
    finals = {}
    for row in rerank(table, gamma):
        query = str(table.query[row])
        chosen = by_rank[(query, int(table.rank[row]))] if table.valid[row] else None
        finals[query] = FinalPose(query, chosen, float(gamma[row]) if chosen else 0.0,
                                  gamma0)
    for query in candidates:
        finals.setdefault(query, FinalPose(query, None, 0.0, gamma0))
    return finals, gamma
