"""Absolute pose from 2D–3D correspondences: pycolmap's LO-RANSAC with refinement."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pycolmap

from core.camera import Camera
from core.pose import Pose, PoseError

MIN_CORRESPONDENCES = 4  # P3P needs three, and one more to choose among its solutions


@dataclass(frozen=True)
class PnPResult:
    pose: Pose | None
    inlier_mask: np.ndarray  # bool per correspondence
    # (rotation, translation) standard deviations from the refinement's covariance, or None
    pose_std: tuple[float, float] | None = None


def pose_std(covariance) -> tuple[float, float] | None:
    """(rotation std in degrees, translation std in metres) of a refined cam_from_world from
    pycolmap's 6×6 covariance, ordered (rotation, translation) and scaled for a reprojection
    noise of 1 px: the square roots of the two blocks' traces, the rotation's doubled (its
    tangent is the quaternion's, half the rotation angle; checked against the spread of
    repeated noisy estimates in the tests). None when the covariance is missing or not finite
    (a degenerate refinement)."""
    if covariance is None:
        return None
    cov = np.asarray(covariance, dtype=np.float64)
    if cov.shape != (6, 6) or not np.all(np.isfinite(cov)):
        return None
    rotation, translation = np.trace(cov[:3, :3]), np.trace(cov[3:, 3:])
    if rotation < 0 or translation < 0:
        return None
    return float(np.degrees(2.0 * np.sqrt(rotation))), float(np.sqrt(translation))


def estimate_pose(points2d: np.ndarray, points3d: np.ndarray, camera: Camera,
                  max_error: float = 8.0, seed: int = 0, max_iterations: int = 10000,
                  confidence: float = 0.9999, covariance: bool = False) -> PnPResult:
    """LO-RANSAC PnP; a pose of None (and no inliers) when it cannot be estimated. With
    `covariance`, also the pose's standard deviations (`pose_std`), which cost 20–50% more
    time and leave the pose and inliers as they are (checked)."""
    points2d = np.asarray(points2d, dtype=np.float64).reshape(-1, 2)
    points3d = np.asarray(points3d, dtype=np.float64).reshape(-1, 3)
    none = PnPResult(None, np.zeros(len(points2d), dtype=bool))
    if len(points2d) < MIN_CORRESPONDENCES:
        return none
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = float(max_error)
    options.ransac.random_seed = int(seed)
    options.ransac.max_num_trials = int(max_iterations)
    options.ransac.confidence = float(confidence)
    result = pycolmap.estimate_and_refine_absolute_pose(points2d, points3d, camera.to_pycolmap(),
                                                        options, return_covariance=covariance)
    if result is None:
        return none
    try:
        pose = Pose.from_rigid3d(result["cam_from_world"])
    except PoseError:
        return none
    return PnPResult(pose, np.asarray(result["inlier_mask"], dtype=bool),
                     pose_std(result.get("covariance")))
