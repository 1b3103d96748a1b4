"""The confidence stage of a run: γ of every candidate, the rerank by γ, the gate, and each
query's final pose as a typed record. The pipeline builds the table, calls this and writes
what it returns."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from core.pose import Pose
from localizer.candidate import Candidate

if TYPE_CHECKING:  # the model's module imports scikit-learn; the stage only calls it
    from .model import ConfidenceModel
from .table import CandidateTable, gamma_of, rerank


@dataclass(frozen=True)
class FinalPose:
    """A query's final pose: the candidate with the largest γ, accepted when its confidence
    (γ, or a gate model's γ on it) reaches γ0."""

    query: str
    candidate: Candidate | None  # None when no candidate has a pose and an inlier
    gamma: float  # the confidence the gate is held to: the gate model's γ where there is one
    gamma0: float  # the gate it was held to
    rank_gamma: float = 0.0  # the ranker's γ that chose the candidate (0 without one)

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
                model: ConfidenceModel, gamma0: float,
                gate_model: ConfidenceModel | None = None) -> tuple[dict[str, FinalPose],
                                                                    np.ndarray]:
    """Each query's final pose (every query of `candidates`, also those without a row), and
    γ of every row of `table`. The ranker `model` chooses; the gate holds the chosen
    candidate's γ under `gate_model` (fitted on chosen candidates) to γ0, or the ranker's γ
    without one."""
    gamma = gamma_of(model, table)
    confidence = gamma if gate_model is None else gamma_of(gate_model, table)
    rows = rerank(table, gamma)
    return finals_of(table, candidates, rows, confidence, gamma,
                     np.full(len(table), gamma0), gamma0), gamma


def finals_of(table: CandidateTable, candidates: Mapping[str, Sequence[Candidate]],
              rows: np.ndarray, confidence: np.ndarray, rank_gamma: np.ndarray,
              gamma0: np.ndarray, default_gamma0: float) -> dict[str, FinalPose]:
    """The final pose of each query whose chosen row is in `rows` (one per query, from
    `rerank`): its candidate where the row is valid, the row's `confidence` held to the row's
    `gamma0`, the `rank_gamma` that chose it; every other query of `candidates` gets no pose
    (held to `default_gamma0`)."""
    by_rank = {(query, c.rank): c for query, cands in candidates.items() for c in cands}
    finals = {}
    for row in rows:
        query = str(table.query[row])
        chosen = by_rank[(query, int(table.rank[row]))] if table.valid[row] else None
        finals[query] = FinalPose(query, chosen, float(confidence[row]) if chosen else 0.0,
                                  float(gamma0[row]), float(rank_gamma[row]) if chosen else 0.0)
    for query in candidates:
        finals.setdefault(query, FinalPose(query, None, 0.0, default_gamma0))
    return finals
