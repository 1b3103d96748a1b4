"""InLoc's dense pose verification (DensePV, `parfor_densePV.m`), fast.

Render the dense model at the candidate pose at a reduced resolution; compare grey images:
invalid rendered pixels inpainted, both normalised to zero mean and unit std over the valid
pixels, dense SIFT (bin size 8 px, step 4 px) made RootSIFT, the L2 distance per grid point
whose rendered pixel is valid; score = 1 / median distance. The score is 0 when the pose is
not finite, when nothing is rendered, or when under 5% of the grid is valid.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from core.camera import Camera
from core.pose import Pose
from localizer.features import dense_sift

from .render import Renderer

confs = {
    "default": {"width": 320, "bin_size": 8, "step": 4, "min_valid": 0.05},
    "fast": {"width": 160, "bin_size": 8, "step": 4, "min_valid": 0.05},
    "inloc": {"width": 504, "bin_size": 8, "step": 4, "min_valid": 0.05},
}


@dataclass
class PVResult:
    score: float
    valid_fraction: float
    error_map: np.ndarray | None  # distances on the descriptor grid, NaN where invalid
    reason: str = ""
    rendered: np.ndarray | None = None  # the RGB render at PV's resolution, where one was made


def finite_pose(pose: Pose | None) -> bool:
    """Whether a candidate has a pose PV can score (one with a finite rotation and
    translation)."""
    return pose is not None and bool(np.all(np.isfinite(pose.R)) and np.all(np.isfinite(pose.t)))


def _normalised(gray: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Zero mean, unit std over the valid pixels."""
    values = gray[valid]
    return (gray - float(values.mean())) / max(float(values.std()), 1e-6)


class DensePV:
    """Scores candidate poses of queries against renders of a dense model (each call names
    the renderer: the mesh's, or for InLoc the scan of the candidate's cutout)."""

    def __init__(self, width: int = 320, bin_size: int = 8, step: int = 4,
                 min_valid: float = 0.05) -> None:
        self.width, self.bin_size, self.step, self.min_valid = width, bin_size, step, min_valid
        self._grids: dict[tuple[int, int], np.ndarray] = {}

    def _grid(self, width: int, height: int) -> np.ndarray:
        """Descriptor centres every `step` px, far enough from the border for 4 bins."""
        key = (width, height)
        if key not in self._grids:
            half = 2 * self.bin_size
            xs = np.arange(half, width - half + 1, self.step)
            ys = np.arange(half, height - half + 1, self.step)
            self._grids[key] = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
        return self._grids[key]

    def _small(self, camera: Camera) -> Camera:
        return camera.scaled(self.width / camera.width)

    def query_descriptors(self, query_image: np.ndarray, camera: Camera) -> np.ndarray:
        """The query's dense descriptors at PV's resolution: the same for every candidate of
        the query, so computed once and passed to `score`."""
        small = self._small(camera)
        query = cv2.resize(query_image, (small.width, small.height), interpolation=cv2.INTER_AREA)
        q_gray = cv2.cvtColor(query, cv2.COLOR_RGB2GRAY).astype(np.float32)
        everywhere = np.ones(q_gray.shape, bool)
        return dense_sift(_normalised(q_gray, everywhere), self._grid(small.width, small.height),
                          self.bin_size, fast=True)

    def score(self, query_image: np.ndarray, camera: Camera, pose: Pose | None,
              renderer: Renderer | None, query_descriptors: np.ndarray | None = None
              ) -> PVResult:
        """The score of `pose` rendered by `renderer` (anything with the renderer's
        `render`; None only where there is no pose to render). `query_descriptors`, from
        `query_descriptors(query_image, camera)`, saves recomputing them per candidate."""
        rendered = self._render(camera, pose, renderer)
        if isinstance(rendered, PVResult):
            return rendered
        d_query = (self.query_descriptors(query_image, camera) if query_descriptors is None
                   else query_descriptors)
        return self._compare(*rendered, self._small(camera), d_query)

    def scorer(self, query_image: np.ndarray, camera: Camera):
        """(pose, renderer) → `score` of one query's candidate, the query described once (for
        candidates verified one at a time, each decided by the one before)."""
        return functools.partial(self.score, query_image, camera,
                                 query_descriptors=self.query_descriptors(query_image, camera))

    def score_all(self, query_image: np.ndarray, camera: Camera,
                  items: Iterable[tuple[Pose | None, Renderer | None]]) -> list[PVResult]:
        """The result of each (pose, renderer) of one query, in order: the same as `score`
        one by one. The renders are made in this thread (the one whose GL context they use)
        while a second thread describes the query and compares each render made before: on
        two cores a query takes about 0.7 of the time. `items` is consumed one at a time, a
        renderer only when its pose is drawn (a generator keeps one InLoc scan loaded at once,
        as the scan cache intends)."""
        small = self._small(camera)
        with ThreadPoolExecutor(1, thread_name_prefix="densepv") as worker:
            # one worker thread runs its tasks in order: the query's descriptors come first
            described = worker.submit(self.query_descriptors, query_image, camera)
            pending = []
            for pose, renderer in items:
                rendered = self._render(camera, pose, renderer)
                pending.append(rendered if isinstance(rendered, PVResult) else worker.submit(
                    lambda r=rendered: self._compare(*r, small, described.result())))
            return [p if isinstance(p, PVResult) else p.result() for p in pending]

    def _render(self, camera: Camera, pose: Pose | None, renderer: Renderer | None
                ) -> tuple[np.ndarray, np.ndarray] | PVResult:
        """The flat render (colour, depth) at PV's resolution, or the result of a pose that
        cannot be scored."""
        if not finite_pose(pose):
            return PVResult(0.0, 0.0, None, "no finite pose")
        return renderer.render(self._small(camera), pose, flat=True)

    def _compare(self, color: np.ndarray, depth: np.ndarray, small: Camera,
                 d_query: np.ndarray) -> PVResult:
        """The score of a render against the query's descriptors."""
        valid = depth > 0
        if valid.mean() < self.min_valid:
            return PVResult(0.0, float(valid.mean()), None, "the model is not in view", color)
        r_gray = cv2.cvtColor(color, cv2.COLOR_RGB2GRAY)
        if not valid.all():  # inpainting nothing returns the image (and costs 0.7 ms)
            r_gray = cv2.inpaint(r_gray, (~valid).astype(np.uint8), 3, cv2.INPAINT_TELEA)
        r_gray = r_gray.astype(np.float32)
        grid = self._grid(small.width, small.height)
        grid_valid = valid[grid[:, 1], grid[:, 0]]
        if grid_valid.mean() < self.min_valid:
            return PVResult(0.0, float(grid_valid.mean()), None, "too few valid grid points",
                            color)
        # the render's descriptors only where they are compared (its valid grid points);
        # summed in float64 and rounded to float32: a float32 sum's last bit depends on where
        # numpy's SIMD loop starts in the buffer, i.e. on the allocation
        d_render = dense_sift(_normalised(r_gray, valid), grid[grid_valid], self.bin_size,
                              fast=True)
        dist = np.full(len(grid), np.nan, np.float32)
        dist[grid_valid] = np.sqrt(np.square(d_query[grid_valid] - d_render,
                                             dtype=np.float64).sum(axis=1))
        median = float(np.nanmedian(dist))
        rows = len(np.unique(grid[:, 1]))
        return PVResult(1.0 / max(median, 1e-9), float(grid_valid.mean()),
                        dist.reshape(rows, -1), rendered=color)
