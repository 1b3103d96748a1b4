"""The `Candidate` record: one query × one retrieved database image, and its HDF5 form.

A query's candidates are stored packed in its group: one row per candidate in `candidates`
(the numbers), their images in `db_names`, and everyone's inliers concatenated, split by
`inlier_offsets` — five datasets a query, where a subgroup per candidate with ten attributes
and three datasets of its own took HDF5 about ten times longer to write and to read (~30 ms a
query of ten candidates each way). Runs written before (a subgroup per candidate, named by
its rank) are read as they are.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import h5py
import numpy as np

from core.pose import Pose
from core.store import decode_names, encode_names

# one row of a query's `candidates` dataset; pose_std and projection are defined where
# has_pose_std and has_projection say so
ROW = np.dtype([("rank", "<i8"), ("retrieval_score", "<f8"), ("num_matches", "<i8"),
                ("num_correspondences", "<i8"), ("num_inliers", "<i8"), ("has_pose", "?"),
                ("qvec", "<f8", (4,)), ("tvec", "<f8", (3,)), ("has_pose_std", "?"),
                ("pose_std", "<f8", (2,)), ("has_projection", "?"), ("projection", "<i8", (2,))])
INLIER_ARRAYS = (("inliers_query", 2), ("inliers_db", 2), ("inliers_points3d", 3))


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

    def stored_fields(self) -> tuple:
        """Everything the candidates file keeps of this candidate but its query, the pose as
        the bytes of its quaternion and translation and each inlier array as (dtype, shape,
        bytes): equal exactly when two candidates are stored alike."""
        pose = None if self.pose is None else (self.pose.qvec.tobytes(), self.pose.t.tobytes())
        return (self.db_name, self.rank, self.retrieval_score, self.num_matches,
                self.num_correspondences, self.num_inliers, pose, self.pose_std,
                self.projection,
                *((a.dtype, a.shape, a.tobytes()) for a in (self.inliers_query,
                                                            self.inliers_db,
                                                            self.inliers_points3d)))

    def row(self) -> np.void:
        """The candidate's numbers as one row of ROW."""
        row = np.zeros((), ROW)
        for name in ("rank", "retrieval_score", "num_matches", "num_correspondences",
                     "num_inliers"):
            row[name] = getattr(self, name)
        row["has_pose"] = self.pose is not None
        if self.pose is not None:
            row["qvec"], row["tvec"] = self.pose.qvec, self.pose.t
        row["has_pose_std"] = self.pose_std is not None
        if self.pose_std is not None:
            row["pose_std"] = self.pose_std
        row["has_projection"] = self.projection is not None
        if self.projection is not None:
            row["projection"] = self.projection
        return row

    @classmethod
    def from_row(cls, query: str, db_name: str, row: np.void,
                 inliers: Sequence[np.ndarray]) -> Candidate:
        pose = (Pose.from_qt(np.array(row["qvec"]), np.array(row["tvec"]))
                if row["has_pose"] else None)
        std, projection = row["pose_std"], row["projection"]
        return cls(query, db_name, int(row["rank"]), float(row["retrieval_score"]),
                   int(row["num_matches"]), int(row["num_correspondences"]),
                   int(row["num_inliers"]), pose, *inliers,
                   (float(std[0]), float(std[1])) if row["has_pose_std"] else None,
                   (int(projection[0]), int(projection[1])) if row["has_projection"] else None)

    def write(self, group: h5py.Group) -> None:
        """The layout of runs made before candidates were packed (a subgroup each): kept to
        test that they are still read."""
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
        """One candidate of a run made before they were packed (its subgroup)."""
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
    if candidates:
        _write_packed(group, candidates)
    for stage, seconds in timings.items():
        group.attrs[f"time_{stage}"] = seconds


def _write_packed(group: h5py.Group, candidates: Sequence[Candidate]) -> None:
    group.create_dataset("candidates", data=np.stack([c.row() for c in candidates]))
    group.create_dataset("db_names", data=encode_names([c.db_name for c in candidates]))
    counts = [len(c.inliers_query) for c in candidates]
    group.create_dataset("inlier_offsets", data=np.cumsum([0, *counts], dtype=np.int64))
    for name, width in INLIER_ARRAYS:
        group.create_dataset(name, data=np.concatenate(
            [np.asarray(getattr(c, name), np.float32).reshape(-1, width) for c in candidates]))


def replace_candidates(handle: h5py.File, query: str, candidates: list[Candidate]) -> None:
    """Put `candidates` in place of a query's candidates in a file open for writing, its
    other attributes (inputs digest, timings, error) kept."""
    attrs = dict(handle[query].attrs)
    del handle[query]
    group = handle.create_group(query)
    group.attrs.update(attrs)
    write_query(group, candidates, {})


def read_candidates(handle: h5py.File, query: str) -> list[Candidate]:
    """One query's candidates, by retrieval rank."""
    group = handle[query]
    if "candidates" not in group:  # none, or a run made before they were packed
        return [Candidate.read(query, group[k]) for k in sorted(group, key=int)]
    rows = group["candidates"][()]
    names = decode_names(group["db_names"][()])
    offsets = group["inlier_offsets"][()]
    arrays = [group[name][()] for name, _ in INLIER_ARRAYS]
    order = np.argsort(rows["rank"], kind="stable")
    return [Candidate.from_row(query, names[i], rows[i],
                               [a[offsets[i]:offsets[i + 1]] for a in arrays]) for i in order]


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
