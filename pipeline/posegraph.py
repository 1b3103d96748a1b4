"""Fusion of odometry and absolute fixes in a pose graph (gtsam), per unbroken segment.

Variables are camera-to-world poses (gtsam's convention). Each working odometry edge is a
between-factor whose standard deviations shrink with its inlier count (σ = σ_odo ·
√(100 / inliers)); each fix used is a prior on its frame with a Cauchy kernel, so a fix far
from what the odometry and the other fixes agree on pulls little. A fix's weight w scales its
standard deviations as σ_fix / w: with `--fixes gamma`, w = γ (a fix at γ = 0.5 counts a
quarter as much as one at γ = 1); with `all` and `inliers`, w = 1. A segment (frames joined by
working edges) without any fix used cannot be placed in the map: its frames get no pose.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from core.pose import Pose
from localizer.odometry import Edge

# Fix: 0.1 m and 2° at weight 1 (a right fix is within a few centimetres; the kernel's scale
# is one σ). Odometry: 1 cm and 0.5° per edge at 100 inliers.
FIX_SIGMA_T, FIX_SIGMA_R = 0.1, np.radians(2.0)
ODO_SIGMA_T, ODO_SIGMA_R = 0.01, np.radians(0.5)
ODO_REFERENCE_INLIERS = 100


@dataclass
class Fix:
    """An absolute pose of one frame (cam_from_world) and how much it is trusted (> 0)."""

    pose: Pose
    weight: float = 1.0


def segments(edges: Sequence[Edge | None]) -> list[range]:
    """Frame index ranges joined by working edges (`edges[i]` joins frame i and i + 1)."""
    out, start = [], 0
    for i, edge in enumerate(edges):
        if edge is None or not edge.ok:
            out.append(range(start, i + 1))
            start = i + 1
    out.append(range(start, len(edges) + 1))
    return out


def _gtsam_pose(pose: Pose):
    import gtsam

    world_from_cam = pose.inverse()
    return gtsam.Pose3(gtsam.Rot3(world_from_cam.R), np.asarray(world_from_cam.t, float))


def _from_gtsam(value) -> Pose:
    return Pose(np.asarray(value.rotation().matrix()), np.asarray(value.translation())).inverse()


def _sigmas(rotation: float, translation: float) -> np.ndarray:
    return np.array([rotation] * 3 + [translation] * 3)  # gtsam's Pose3 tangent: rotation first


def chain(edges: Sequence[Edge | None], frames: range, anchor: int, pose: Pose
          ) -> dict[int, Pose]:
    """Poses of a segment's frames from one frame's pose and the odometry, both ways."""
    poses = {anchor: pose}
    for i in range(anchor + 1, frames.stop):
        poses[i] = edges[i - 1].relative * poses[i - 1]
    for i in range(anchor - 1, frames.start - 1, -1):
        poses[i] = edges[i].relative.inverse() * poses[i + 1]
    return poses


def fuse(edges: Sequence[Edge | None], fixes: dict[int, Fix]) -> list[Pose | None]:
    """The fused pose of every frame (None for frames of a segment without a fix)."""
    out: list[Pose | None] = [None] * (len(edges) + 1)
    for frames in segments(edges):
        used = {i: f for i, f in fixes.items() if i in frames}
        if used:
            for i, pose in _solve(edges, frames, used).items():
                out[i] = pose
    return out


def _solve(edges: Sequence[Edge | None], frames: range, fixes: dict[int, Fix]
           ) -> dict[int, Pose]:
    import gtsam

    graph = gtsam.NonlinearFactorGraph()
    cauchy = gtsam.noiseModel.mEstimator.Cauchy.Create(1.0)
    for i, fix in fixes.items():
        noise = gtsam.noiseModel.Diagonal.Sigmas(_sigmas(FIX_SIGMA_R, FIX_SIGMA_T) / fix.weight)
        graph.add(gtsam.PriorFactorPose3(i, _gtsam_pose(fix.pose),
                                         gtsam.noiseModel.Robust.Create(cauchy, noise)))
    for i in frames[:-1]:
        edge = edges[i]
        scale = np.sqrt(ODO_REFERENCE_INLIERS / max(edge.inliers, 1))
        noise = gtsam.noiseModel.Diagonal.Sigmas(_sigmas(ODO_SIGMA_R, ODO_SIGMA_T) * scale)
        # T_wc(i)⁻¹ · T_wc(i+1) maps cam_{i+1}'s points into cam_i's: the inverse of the
        # edge's cam_{i+1} ← cam_i, which is how _gtsam_pose turns a cam_from_world around
        graph.add(gtsam.BetweenFactorPose3(i, i + 1, _gtsam_pose(edge.relative), noise))
    anchor = max(fixes, key=lambda i: fixes[i].weight)
    initial = gtsam.Values()
    for i, pose in chain(edges, frames, anchor, fixes[anchor].pose).items():
        initial.insert(i, _gtsam_pose(pose))
    result = gtsam.LevenbergMarquardtOptimizer(graph, initial).optimize()
    return {i: _from_gtsam(result.atPose3(i)) for i in frames}
