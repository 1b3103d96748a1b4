"""Projected support: does the map around a candidate pose look, from that pose, like the
query? A sparse check of the pose against the database, beside PnP's inliers.

PnP's inliers are the matches that agree with the pose; they say nothing of the rest of the
image. A pose on a repeated ceiling, or in the room across the corridor, has many inliers
on the repeated part and none elsewhere, where a right pose's map shows what the query shows
too. So the 3D points of the database images around the pose (the candidate's own and its
neighbours within `radius_m` and `angle_deg`, at most `max_images`) are projected into the
query at the pose, and each projection that lands in the image counts as *supported* when a
query keypoint lies within `pixels` (at 640 px of image width; scaled with the query's
size) with a descriptor within `max_distance` (L2, unit descriptors). No ratio test: the
geometry decides where to look, so a repeated texture is no ambiguity here.

The candidate keeps (points projected into the view, points supported); the confidence
feature `projected_support` is their ratio. Occlusion is not modelled (a sparse map has no
surfaces): points behind a wall count as unsupported, for right and wrong poses alike.
Cost: ~3 ms a candidate on 2 cores (one KD-tree query per candidate; `bench_localize.py`).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Sequence

import numpy as np
from scipy.spatial import cKDTree

from core.camera import Camera
from core.pose import Pose

from .features import as_float32

CONF = {"radius_m": 1.0, "angle_deg": 45.0, "max_images": 8, "pixels": 4.0,
        "max_distance": 0.5, "min_depth": 0.1}
REFERENCE_WIDTH = 640  # `pixels` is at this image width
NEIGHBOURS_CHECKED = 4  # query keypoints looked at around each projection


class DatabasePoses:
    """The database cameras' centres and optical axes, to find the images around a pose."""

    def __init__(self, names: list[str], poses: list[Pose], conf: dict = CONF) -> None:
        self.names, self.conf = list(names), conf
        self.centers = np.array([p.center for p in poses], np.float64).reshape(-1, 3)
        self.axes = np.array([p.R[2] for p in poses], np.float64).reshape(-1, 3)

    def around(self, pose: Pose, own: str) -> list[str]:
        """`own` and the nearest other database images whose centre lies within `radius_m`
        of the pose's and whose optical axis within `angle_deg` of its, `max_images` in all."""
        distance = np.linalg.norm(self.centers - pose.center, axis=1)
        aligned = self.axes @ pose.R[2] >= np.cos(np.radians(self.conf["angle_deg"]))
        near = np.flatnonzero((distance <= self.conf["radius_m"]) & aligned)
        near = near[np.argsort(distance[near], kind="stable")]
        others = [self.names[i] for i in near if self.names[i] != own]
        return [own] + others[: self.conf["max_images"] - 1]


class QueryFeatures:
    """A query's keypoints (a KD-tree) and unit descriptors, built once for its candidates."""

    def __init__(self, keypoints: np.ndarray, descriptors: np.ndarray, camera: Camera) -> None:
        self.keypoints = np.asarray(keypoints)
        self.tree = cKDTree(np.asarray(keypoints, np.float64).reshape(-1, 2))
        self.descriptors = np.asarray(descriptors, np.float32)
        self.camera = camera


def _take_rows(parts: np.ndarray | Sequence[np.ndarray], rows: np.ndarray) -> np.ndarray:
    """Rows `rows` (ascending) of `parts` stacked (one array, or a list of them), gathered
    from each part: a candidate's neighbours' 16,000 descriptors are never copied into one
    array for the few thousand that project into the view."""
    if isinstance(parts, np.ndarray):
        return parts[rows]
    starts = np.cumsum([0, *map(len, parts)])
    pieces = np.split(rows, np.searchsorted(rows, starts[1:-1]))
    return np.concatenate([part[r - start] for part, r, start
                           in zip(parts, pieces, starts[:-1], strict=True)])


def projected_support(pose: Pose, query: QueryFeatures, points: np.ndarray,
                      descriptors: np.ndarray | Sequence[np.ndarray],
                      conf: dict = CONF) -> tuple[int, int]:
    """(database points projected into the query's view at `pose`, those supported by a
    query keypoint near the projection with a matching descriptor). `descriptors`: the
    points', as one array or as the list of each image's (`DatabasePoints.around`)."""
    camera = query.camera
    in_camera = pose.transform(np.asarray(points, np.float64).reshape(-1, 3))
    front = in_camera[:, 2] > conf["min_depth"]
    pixels = camera.project(in_camera[front])
    inside = ((pixels[:, 0] >= 0) & (pixels[:, 1] >= 0) & (pixels[:, 0] < camera.width)
              & (pixels[:, 1] < camera.height))
    if not inside.any() or not len(query.descriptors):
        return int(inside.sum()), 0
    pixels = pixels[inside]
    wanted = as_float32(_take_rows(descriptors, np.flatnonzero(front)[inside]))
    radius = conf["pixels"] * camera.width / REFERENCE_WIDTH
    k = min(NEIGHBOURS_CHECKED, len(query.descriptors))
    dist, index = query.tree.query(pixels, k=k, distance_upper_bound=radius)
    dist, index = dist.reshape(len(pixels), k), index.reshape(len(pixels), k)
    supported = np.zeros(len(pixels), bool)
    for j in range(k):
        near = np.isfinite(dist[:, j])
        gap = np.linalg.norm(query.descriptors[index[near, j]] - wanted[near], axis=1)
        supported[near] |= gap < conf["max_distance"]
    return len(pixels), int(supported.sum())


class DatabasePoints:
    """The database images' 3D points and descriptors (those with 3D, as stored: float32
    and float16), read on demand and kept for the `capacity` images used last (about 0.5 MB
    an image of 2,048 keypoints: one query's ten candidates and their neighbours fit)."""

    def __init__(self, read: Callable[[str], tuple[np.ndarray, np.ndarray]],
                 capacity: int = 96) -> None:
        self.read, self.capacity = read, capacity
        self._cache: OrderedDict[str, tuple[np.ndarray, np.ndarray]] = OrderedDict()

    def __getitem__(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        if name in self._cache:
            self._cache.move_to_end(name)
            return self._cache[name]
        xyz, desc = self.read(name)
        has_3d = np.isfinite(xyz).all(axis=1)
        entry = (np.asarray(xyz[has_3d], np.float32), np.asarray(desc[has_3d]))
        self._cache[name] = entry
        if len(self._cache) > self.capacity:
            self._cache.popitem(last=False)
        return entry

    def around(self, names: list[str]) -> tuple[np.ndarray, list[np.ndarray]]:
        """The images' 3D points stacked, and their descriptors image by image (for
        `projected_support`, which gathers only those of the points in view)."""
        parts = [self[n] for n in names]
        return np.vstack([p[0] for p in parts]), [p[1] for p in parts]
