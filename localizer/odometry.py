"""RGB-D visual odometry between consecutive frames of a sequence.

Frame t−1's keypoints are lifted to 3D in its own camera with its depth, matched with frame
t's (mutual nearest neighbours + ratio test on RootSIFT, as the localizer matches), and PnP
LO-RANSAC gives frame t's pose in frame t−1's camera: `relative` = cam_t ← cam_{t−1}
(cam_from_world convention, so `pose_t = relative * pose_{t−1}`). Its inlier count is the
edge's strength; an edge under `min_inliers` failed (motion blur, a blank wall, a cut in the
sequence) and breaks the chain: the fusion starts a new segment there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.camera import Camera
from core.pose import Pose

from .features import SiftExtractor
from .features import confs as feature_confs
from .lifting import lift_keypoints
from .matching import mutual_nn_ratio
from .pnp import estimate_pose

confs = {
    # min_inliers: below it an edge is not trusted. On the synthetic walks of seeds 0 and 1
    # (development seeds; 845 edges against the true motion) every edge on 30 or more inliers
    # was within 5 cm and 2°, 8 of the 9 on 15-29 within 2 cm (one 10 cm off), the two on
    # fewer than 10 metres off; 30 broke the walk at those 9. (7-Scenes' kitchen: none < 94.)
    "default": {"features": "sift", "ratio": 0.8, "max_error": 4.0, "min_inliers": 15,
                "seed": 0},
}


@dataclass
class Frame:
    """One RGB-D frame: RGB image, its camera, z-depth in metres (0 or NaN: none)."""

    image: np.ndarray
    camera: Camera
    depth: np.ndarray


@dataclass
class Edge:
    """The motion from one frame to the next: cam_t ← cam_{t−1}, or None where it failed."""

    relative: Pose | None
    inliers: int
    matches: int
    reason: str = ""

    @property
    def ok(self) -> bool:
        return self.relative is not None


def camera_points(depth: np.ndarray, camera: Camera) -> np.ndarray:
    """H×W×3 points in the camera's own frame (NaN where the depth is missing)."""
    h, w = depth.shape
    cols, rows = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = camera.unproject(np.stack([cols.ravel(), rows.ravel()], axis=1))
    z = np.asarray(depth, np.float64).ravel()
    points = np.concatenate([rays * z[:, None], z[:, None]], axis=1)
    points[~(np.isfinite(z) & (z > 0))] = np.nan
    return points.reshape(h, w, 3)


class RGBDOdometry:
    """`odometry(previous, current) -> Edge`; each frame's features are computed once (the
    last frame's are kept for the next call)."""

    def __init__(self, conf: str | dict = "default") -> None:
        self.conf = dict(confs[conf] if isinstance(conf, str) else conf)
        self.extractor = SiftExtractor(**feature_confs[self.conf["features"]])
        self._last: tuple[Frame, tuple] | None = None

    def _features(self, frame: Frame) -> tuple[np.ndarray, np.ndarray]:
        if self._last is not None and self._last[0] is frame:
            return self._last[1]
        kp, desc, _ = self.extractor(frame.image)
        self._last = frame, (kp, desc)
        return kp, desc

    def __call__(self, previous: Frame, current: Frame) -> Edge:
        kp0, desc0 = self._features(previous)
        kp1, desc1 = self._features(current)
        matches = mutual_nn_ratio(desc0, desc1, self.conf["ratio"])
        xyz = lift_keypoints(kp0[matches[:, 0]], camera_points(previous.depth, previous.camera))
        valid = np.isfinite(xyz).all(axis=1)
        result = estimate_pose(kp1[matches[valid, 1]], xyz[valid], current.camera,
                               self.conf["max_error"], seed=self.conf["seed"])
        inliers = int(result.inlier_mask.sum())
        if result.pose is None or inliers < self.conf["min_inliers"]:
            return Edge(None, inliers, len(matches),
                        f"{inliers} inliers of {len(matches)} matches (under "
                        f"{self.conf['min_inliers']})")
        return Edge(result.pose, inliers, len(matches))
