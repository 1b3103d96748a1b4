"""Colour agreement: a pose verification that renders nothing. SIFT, RootSIFT and DensePV
compare grey images; many wrong poses land where the walls are of another colour (the room
across the corridor, the unmapped wing). The candidate's database image, with its depth,
sampled every `step` px, is projected into the query at the candidate pose; the score is the
share of the samples landing in the view whose chroma (r, g over r + g + b: brightness does
not count) is within `max_gap` (L1) of the query pixel's. 0 with under `min_samples` in view.

Measured before it was built (`scripts/colour_agreement.py`, the development seeds 0 and 1 of
the default building): right most-inliers finals have a median share of 0.92–0.95, wrong ones
0.32–0.47, unmapped ones 0.15–0.25; on the real 7-Scenes kitchen, whose wrong poses are near
misses in the same room, it adds little. `localize --pv --pv-conf colour` uses it as the PV
score (the datasets with database depth: the synthetic buildings, 7-Scenes, InLoc's cutouts).
"""

from __future__ import annotations

import functools
from collections import OrderedDict
from collections.abc import Iterable

import cv2
import numpy as np

from core.camera import Camera
from core.dataset import MapDataset
from core.pose import Pose

from .densepv import PVResult, finite_pose

confs = {"colour": {"step": 8, "max_gap": 0.03, "min_samples": 20}}
MIN_DEPTH_M = 0.1


def chroma(rgb: np.ndarray) -> np.ndarray:
    """(r, g) / (r + g + b) of uint8 RGB, with 1 added to each channel (black is grey)."""
    rgb = np.asarray(rgb, np.float32) + 1.0
    return rgb[..., :2] / rgb.sum(axis=-1, keepdims=True)


def as_rgb(image: np.ndarray) -> np.ndarray:
    """A grey image as three equal channels (every chroma then agrees: no colour, no cue)."""
    image = np.asarray(image)
    return np.repeat(image[..., None], 3, axis=-1) if image.ndim == 2 else image


class DatabaseSamples:
    """The database images' 3D points and chroma every `step` px (those with depth): the
    colour verifier's dense model. The `capacity` images used last stay in memory (~150 KB an
    image at 640 × 480 and step 8)."""

    def __init__(self, dataset: MapDataset, step: int, capacity: int = 512) -> None:
        self.dataset, self.step, self.capacity = dataset, int(step), capacity
        self._cache: OrderedDict[str, tuple[np.ndarray, np.ndarray]] = OrderedDict()

    def renderer_for(self, db_name: str) -> tuple[np.ndarray, np.ndarray]:
        if db_name in self._cache:
            self._cache.move_to_end(db_name)
            return self._cache[db_name]
        rgb = as_rgb(self.dataset.database_image(db_name))[::self.step, ::self.step]
        rgb = rgb.reshape(-1, 3)
        points = self.dataset.database_points(db_name)  # only the samples' pixels computed
        rows, cols = np.meshgrid(np.arange(0, points.shape[0], self.step),
                                 np.arange(0, points.shape[1], self.step), indexing="ij")
        xyz = np.asarray(points[rows.ravel(), cols.ravel()]).reshape(-1, 3)
        has_3d = np.isfinite(xyz).all(axis=1)
        self._cache[db_name] = (xyz[has_3d].astype(np.float64), chroma(rgb[has_3d]))
        if len(self._cache) > self.capacity:
            self._cache.popitem(last=False)
        return self._cache[db_name]

    def render_order(self, candidates: list) -> list[int]:
        return list(range(len(candidates)))

    def close(self) -> None:
        self._cache.clear()


def make_check(dataset: MapDataset, step: int, max_gap: float, min_samples: int
               ) -> tuple[ColourPV, DatabaseSamples]:
    """The check of a conf's values and the database samples it scores against."""
    return ColourPV(max_gap, min_samples), DatabaseSamples(dataset, step)


class ColourPV:
    """Scores candidate poses of a query by colour agreement with their database image's
    samples (`DatabaseSamples.renderer_for`); the interface of `DensePV.score_all`."""

    def __init__(self, max_gap: float = 0.03, min_samples: int = 20) -> None:
        self.max_gap, self.min_samples = float(max_gap), int(min_samples)

    def score_all(self, query_image: np.ndarray, camera: Camera,
                  items: Iterable[tuple[Pose | None, tuple[np.ndarray, np.ndarray] | None]]
                  ) -> list[PVResult]:
        score = self.scorer(query_image, camera)
        return [score(pose, samples) for pose, samples in items]

    def scorer(self, query_image: np.ndarray, camera: Camera):
        """(pose, samples) → `score` of one query's candidate (`DensePV.scorer`'s interface)."""
        return functools.partial(self.score, as_rgb(query_image), camera)

    def score(self, query_image: np.ndarray, camera: Camera, pose: Pose | None,
              samples: tuple[np.ndarray, np.ndarray] | None) -> PVResult:
        """The share of a candidate's samples in view that agree with the query image's
        chroma there (computed at those pixels only)."""
        return self.score_with_agreement(query_image, camera, pose, samples)[0]

    def score_with_agreement(self, query_image: np.ndarray, camera: Camera, pose: Pose | None,
                             samples: tuple[np.ndarray, np.ndarray] | None
                             ) -> tuple[PVResult, tuple[np.ndarray, np.ndarray] | None]:
        """`score`, and the `agreement` it counted (None without a finite pose): the
        inspection site draws the one it scores."""
        if not finite_pose(pose):
            return PVResult(0.0, 0.0, None, "no finite pose"), None
        pixels, agree = self.agreement(query_image, camera, pose, samples)
        seen_fraction = len(pixels) / max(len(samples[0]), 1)
        if len(pixels) < self.min_samples:
            return (PVResult(0.0, seen_fraction, None, "the database image is not in view"),
                    (pixels, agree))
        return PVResult(float(agree.mean()), seen_fraction, None), (pixels, agree)

    def agreement(self, query_image: np.ndarray, camera: Camera, pose: Pose,
                  samples: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """(query pixels (x, y) of the samples in view at `pose`, whether each one's chroma
        agrees with the query's there): what `score` counts, and what the inspection site
        draws."""
        xyz, db_chroma = samples
        in_camera = pose.transform(xyz)
        front = in_camera[:, 2] > MIN_DEPTH_M
        pixels = np.rint(camera.project(in_camera[front])).astype(np.int64)
        height, width = query_image.shape[:2]
        inside = ((pixels[:, 0] >= 0) & (pixels[:, 1] >= 0) & (pixels[:, 0] < width)
                  & (pixels[:, 1] < height))
        pixels = pixels[inside]
        gap = np.abs(chroma(query_image[pixels[:, 1], pixels[:, 0]]) - db_chroma[front][inside])
        return pixels, gap.sum(axis=1) < self.max_gap


AGREE_RGB, DISAGREE_RGB = (40, 220, 60), (235, 40, 40)


def agreement_image(query_image: np.ndarray, pixels: np.ndarray, agree: np.ndarray,
                    radius: int = 3) -> np.ndarray:
    """The query, dimmed, with each sample in view drawn at its pixel: green where its
    chroma agrees with the query's, red where it does not (the inspection site's view of the
    check)."""
    canvas = (0.45 * as_rgb(query_image).astype(np.float32)).astype(np.uint8)
    for (x, y), ok in zip(pixels.tolist(), agree.tolist(), strict=True):
        cv2.circle(canvas, (x, y), radius, AGREE_RGB if ok else DISAGREE_RGB, -1)
    return canvas
