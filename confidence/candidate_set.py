"""Features of a candidate that look at the query's whole candidate set, and the PnP
statistics the paper does not use. None needs ground truth.

A right pose and its twin (the same view on another floor, a room that looks alike turned)
can have the same inliers and coverage; what tells them apart is that the set holds both.

- Rival: the most inliers among the query's other candidates whose pose differs from this
  one by more than the correctness thresholds (metres or degrees); `rival_ratio` is that over
  this candidate's inliers (near 1: an equally supported other pose; 0: no rival),
  `rival_margin` this candidate's inliers minus it.
- Agreement: how many other candidates support a pose within the thresholds of this one
  (`agree_count`), their inliers (`agree_inliers`), and the share of all the query's inliers
  that this pose and its supporters hold (`support_share`, scale-free).
- PnP statistics: `inlier_ratio` (inliers / 2D–3D correspondences), `reproj_median` (median
  reprojection error of the inliers, px), `depth_range` (10th–90th percentile of the inliers'
  depth in the camera, m), `extent_3d` (diagonal of the 10–90 percentile box of the inliers'
  3D points, m), `retrieval_rank`, `retrieval_score`.
- Pose covariance (`COVARIANCE`, apart from `all` whose figures were measured before it):
  `log_rot_std` and `log_t_std`, log10 of the rotation (°) and translation (m) standard
  deviations of the refined pose for 1 px of reprojection noise (`localizer.pnp.pose_std`),
  clipped to [1e-4, 1e3]; undefined (NaN) for a posed candidate of a run localized before
  they were kept, which the table refuses to use.
- Projected support (`PROJECTION`, apart from `all` too): `projected_support`, the share of
  the database's 3D points around the pose that, projected into the query at the pose, land
  on a query keypoint with a matching descriptor (`localizer.projection`): a pose on a
  repeated ceiling has its inliers there and nothing of the rest of its map in the query.
  0 without a pose or with nothing projected into the view; NaN for a posed candidate of a
  run localized before it was kept.
- Planar support (`PLANE`, apart from `all` too): `log_off_plane`, log(1 + the inliers off
  the plane that holds most of them), the plane found by RANSAC on the inliers' 3D points
  with a tolerance of 2% of their median depth in the camera. Inliers on one plane fix the
  pose by a homography of one flat thing — a poster, a sign, a patterned wall —, which a
  building can repeat anywhere; support off that plane is what one flat copy cannot fake.
  Computed from the stored inliers, so every run has it.
Candidates without a pose count in no rival or agreement; their own values are 0 where
undefined (they get γ = 0 anyway). A query with one candidate has no rival: ratio 0.
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import combinations
from math import comb

import numpy as np

from core.camera import Camera
from core.pose import Pose
from localizer.candidate import Candidate

RIVAL = ("rival_ratio", "rival_margin")
AGREEMENT = ("agree_count", "agree_inliers", "support_share")
PNP = ("inlier_ratio", "reproj_median", "depth_range", "extent_3d", "retrieval_rank",
       "retrieval_score")
SET_FEATURES = RIVAL + AGREEMENT + PNP
COVARIANCE = ("log_rot_std", "log_t_std")
PROJECTION = ("projected_support",)
PLANE = ("log_off_plane",)
PLANE_TOLERANCE = 0.02  # of the inliers' median depth in the camera
PLANE_HYPOTHESES = 100  # RANSAC planes tried; every plane of 3 inliers when there are fewer
PLANE_SEED = 0
STD_CLIP = (1e-4, 1e3)  # no pose is surer than 1e-4 °/m, none vaguer than 1000 °/m
DEFAULT_THRESHOLD = (1.0, 10.0)  # the correctness threshold the models are trained at


def pose_distances(poses: Sequence[Pose | None]) -> tuple[np.ndarray, np.ndarray]:
    """Pairwise camera-centre distance (m) and rotation angle (°); inf where either pose is
    missing."""
    n = len(poses)
    t = np.full((n, n), np.inf)
    r = np.full((n, n), np.inf)
    posed = [i for i, p in enumerate(poses) if p is not None]
    if posed:
        centers = np.array([poses[i].center for i in posed])
        rotations = np.array([poses[i].R for i in posed])
        dt = np.linalg.norm(centers[:, None] - centers[None], axis=-1)
        # angle of R_i R_j^T from its trace
        trace = np.einsum("iab,jab->ij", rotations, rotations)
        dr = np.degrees(np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0)))
        index = np.ix_(posed, posed)
        t[index], r[index] = dt, dr
    return t, r


def set_features(inliers: np.ndarray, poses: Sequence[Pose | None],
                 threshold: tuple[float, float] = DEFAULT_THRESHOLD) -> dict[str, np.ndarray]:
    """Rival and agreement features of each of one query's candidates."""
    inliers = np.asarray(inliers, np.float64)
    n = len(inliers)
    posed = np.array([p is not None for p in poses], bool)
    t, r = pose_distances(poses)
    both = posed[:, None] & posed[None, :] & ~np.eye(n, dtype=bool)
    close = both & (t <= threshold[0]) & (r <= threshold[1])
    far = posed[None, :] & ~close & ~np.eye(n, dtype=bool)
    rival = np.where(far, inliers[None, :], 0.0).max(axis=1, initial=0.0)
    agree_inliers = np.where(close, inliers[None, :], 0.0).sum(axis=1)
    total = inliers[posed].sum()
    support = np.where(posed, inliers + agree_inliers, 0.0)
    return {
        "rival_ratio": rival / np.maximum(inliers, 1.0),
        "rival_margin": inliers - rival,
        "agree_count": close.sum(axis=1).astype(np.float64),
        "agree_inliers": agree_inliers,
        "support_share": support / total if total > 0 else np.zeros(n),
    }


def pnp_statistics(candidate: Candidate, camera: Camera) -> dict[str, float]:
    """Inlier ratio, reprojection error and the 3D spread of one candidate's inliers."""
    n = candidate.num_inliers
    out = {"inlier_ratio": n / candidate.num_correspondences if candidate.num_correspondences
           else 0.0, "reproj_median": 0.0, "depth_range": 0.0, "extent_3d": 0.0,
           "retrieval_rank": float(candidate.rank),
           "retrieval_score": float(candidate.retrieval_score)}
    points = np.asarray(candidate.inliers_points3d, np.float64)
    if candidate.pose is None or len(points) == 0:
        return out
    in_camera = candidate.pose.transform(points)
    depth = in_camera[:, 2]
    in_front = depth > 1e-6
    if in_front.any():
        pixels = camera.project(in_camera[in_front])
        observed = np.asarray(candidate.inliers_query, np.float64)[in_front]
        out["reproj_median"] = float(np.median(np.linalg.norm(pixels - observed, axis=1)))
    lo, hi = np.percentile(depth, [10, 90])
    out["depth_range"] = float(hi - lo)
    box = np.percentile(points, [10, 90], axis=0)
    out["extent_3d"] = float(np.linalg.norm(box[1] - box[0]))
    return out


def query_set_features(candidates: Sequence[Candidate], camera: Camera,
                       threshold: tuple[float, float] = DEFAULT_THRESHOLD
                       ) -> dict[str, np.ndarray]:
    """Every feature of this module for one query's candidates, as columns."""
    inliers = np.array([c.num_inliers for c in candidates], np.float64)
    out = set_features(inliers, [c.pose for c in candidates], threshold)
    stats = [pnp_statistics(c, camera) for c in candidates]
    for name in PNP:
        out[name] = np.array([s[name] for s in stats], np.float64)
    out.update(covariance_features(candidates))
    out.update(projection_features(candidates))
    out.update(plane_features(candidates))
    return out


def covariance_features(candidates: Sequence[Candidate]) -> dict[str, np.ndarray]:
    """log10 of each candidate's rotation and translation std (0 without a pose, NaN for a
    pose whose std was not kept)."""
    values = np.zeros((len(candidates), 2))
    for i, c in enumerate(candidates):
        if c.pose is not None:
            values[i] = np.log10(np.clip(c.pose_std, *STD_CLIP)) if c.pose_std else np.nan
    return {"log_rot_std": values[:, 0], "log_t_std": values[:, 1]}


def projection_features(candidates: Sequence[Candidate]) -> dict[str, np.ndarray]:
    """Each candidate's projected support (0 without a pose or a view of its map, NaN for a
    pose whose support was not kept)."""
    values = np.zeros(len(candidates))
    for i, c in enumerate(candidates):
        if c.pose is not None:
            values[i] = (np.nan if c.projection is None else
                         c.projection[1] / c.projection[0] if c.projection[0] else 0.0)
    return {"projected_support": values}


def plane_features(candidates: Sequence[Candidate]) -> dict[str, np.ndarray]:
    """Each candidate's `log_off_plane` (0 without a pose)."""
    values = np.zeros(len(candidates))
    for i, c in enumerate(candidates):
        if c.pose is not None and len(c.inliers_points3d):
            points = np.asarray(c.inliers_points3d, np.float64)
            depth = np.median(np.abs(c.pose.transform(points)[:, 2]))
            values[i] = np.log1p(off_plane_count(points, PLANE_TOLERANCE * depth))
    return {"log_off_plane": values}


def off_plane_count(points: np.ndarray, tolerance: float,
                    hypotheses: int = PLANE_HYPOTHESES, seed: int = PLANE_SEED) -> int:
    """How many of `points` (N×3) lie farther than `tolerance` from the plane through three
    of them that holds the most (RANSAC: `hypotheses` triplets drawn with `seed`, or every
    triplet when there are no more). Points that span no plane (fewer than 4, or all on a
    line) are all on one: 0."""
    points = np.asarray(points, np.float64)
    n = len(points)
    if n < 4:
        return 0
    triplets = _triplets(n, hypotheses, seed)
    a, b, c = (points[triplets[:, k]] for k in range(3))
    normals = np.cross(b - a, c - a)
    length = np.linalg.norm(normals, axis=1)
    spans = length > 1e-12 * max(np.ptp(points, axis=0).max(), 1e-12) ** 2
    if not spans.any():
        return 0
    normals = normals[spans] / length[spans, None]
    offsets = np.einsum("hk,hk->h", a[spans], normals)
    distance = np.abs(points @ normals.T - offsets)  # N × planes
    return int(n - (distance <= tolerance).sum(axis=0).max())


def _triplets(n: int, hypotheses: int, seed: int) -> np.ndarray:
    """Every index triplet of `n` points when there are at most `hypotheses`, else that
    many drawn with `seed` (one that repeats a point spans no plane and is left out by the
    caller)."""
    if comb(n, 3) <= hypotheses:
        return np.array(list(combinations(range(n), 3)))
    return np.random.default_rng(seed).integers(0, n, size=(hypotheses, 3))
