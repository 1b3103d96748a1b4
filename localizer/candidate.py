"""The `Candidate` record: one query × one retrieved database image, and its HDF5 form."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import h5py
import numpy as np

from core.pose import Pose


@dataclass
class Candidate:
    """A pose hypothesis from one PnP on the matches between a query and a database image."""

    query: str
    db_name: str
    rank: int
    retrieval_score: float
    num_matches: int  # 2D–2D matches
    num_correspondences: int  # matches whose database keypoint has 3D
    num_inliers: int
    pose: Pose | None
    inliers_query: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    inliers_db: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    inliers_points3d: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    # (rotation std °, translation std m) from PnP's refinement; None without a pose, when
    # the refinement gave no covariance, or in a run made before it was kept
    pose_std: tuple[float, float] | None = None
    # (database points projected into the query's view, those supported: `projection`);
    # None without a pose, or in a run made before it was kept
    projection: tuple[int, int] | None = None

    def write(self, group: h5py.Group) -> None:
        group.attrs.update({
            "db_name": self.db_name, "rank": self.rank,
            "retrieval_score": float(self.retrieval_score), "num_matches": self.num_matches,
            "num_correspondences": self.num_correspondences, "num_inliers": self.num_inliers,
            "has_pose": self.pose is not None,
        })
        if self.pose is not None:
            group.attrs["qvec"] = self.pose.qvec
            group.attrs["tvec"] = self.pose.t
        if self.pose_std is not None:
            group.attrs["pose_std"] = np.asarray(self.pose_std, np.float64)
        if self.projection is not None:
            group.attrs["projection"] = np.asarray(self.projection, np.int64)
        group.create_dataset("inliers_query", data=np.asarray(self.inliers_query, np.float32))
        group.create_dataset("inliers_db", data=np.asarray(self.inliers_db, np.float32))
        group.create_dataset("inliers_points3d",
                             data=np.asarray(self.inliers_points3d, np.float32))

    @classmethod
    def read(cls, query: str, group: h5py.Group) -> Candidate:
        a = group.attrs
        pose = Pose.from_qt(a["qvec"], a["tvec"]) if a["has_pose"] else None
        std, projection = a.get("pose_std"), a.get("projection")
        return cls(query, str(a["db_name"]), int(a["rank"]), float(a["retrieval_score"]),
                   int(a["num_matches"]), int(a["num_correspondences"]), int(a["num_inliers"]),
                   pose, group["inliers_query"][()], group["inliers_db"][()],
                   group["inliers_points3d"][()],
                   None if std is None else (float(std[0]), float(std[1])),
                   None if projection is None else (int(projection[0]), int(projection[1])))


def write_query(group: h5py.Group, candidates: list[Candidate],
                timings: dict[str, float], inputs: str | None = None,
                error: str | None = None) -> None:
    """Fill one query's group: a subgroup per candidate, timings as attributes, the digest
    of the inputs the candidates were computed from, and why the query failed, if it did."""
    if inputs is not None:
        group.attrs["inputs"] = inputs
    if error is not None:
        group.attrs["error"] = error
    for candidate in candidates:
        candidate.write(group.create_group(str(candidate.rank)))
    for stage, seconds in timings.items():
        group.attrs[f"time_{stage}"] = seconds


def read_candidates(handle: h5py.File, query: str) -> list[Candidate]:
    group = handle[query]
    return [Candidate.read(query, group[k]) for k in sorted(group, key=int)]


def read_error(handle: h5py.File, query: str) -> str | None:
    """Why a query failed (its image could not be read), or None."""
    error = handle[query].attrs.get("error")
    return None if error is None else str(error)


def read_timings(handle: h5py.File, query: str) -> dict[str, float]:
    return {k[5:]: float(v) for k, v in handle[query].attrs.items() if k.startswith("time_")}


# InLoc's two choices of a final pose among a query's candidates.
def pick_by_inliers(candidates: Sequence[Candidate]) -> Candidate | None:
    """InLoc's ranking without PV: the most inliers; ties go to the better retrieval rank."""
    posed = [c for c in candidates if c.pose is not None]
    return max(posed, key=lambda c: (c.num_inliers, -c.rank)) if posed else None


def pick_by_score(candidates: Sequence[Candidate], scores: Mapping[int, float]):
    """InLoc with PV: the highest PV score (rank → score); ties go to the better rank."""
    posed = [c for c in candidates if c.pose is not None and scores.get(c.rank, 0.0) > 0]
    return max(posed, key=lambda c: (scores[c.rank], -c.rank)) if posed else None
