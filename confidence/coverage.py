"""Coverage maps and scores (Ferranti et al., Section 4.2).

A pixel is covered when an inlier lies in the rectangle centred on it whose sides are a
fraction (1/15 by default) of the image's width and height. The coverage score is the share
of covered pixels.

Rounding rule, so that the rectangle has a definite size in pixels: its sides are
`max(1, floor(fraction · size + 0.5))` pixels (640 px · 1/15 = 42.67 → 43). An odd side is
centred on the pixel; an even side reaches one pixel further right (or down) than left (or
up). An inlier at COLMAP coordinates (x, y) lies in pixel (floor(y), floor(x)) — pixel c spans
[c, c + 1). So one inlier far from the borders covers exactly side_w × side_h pixels, and near
a border the rectangle is clipped to the image.

The map is computed exactly in O(pixels + inliers) with a 2-D difference array.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

DEFAULT_FRACTION = 1.0 / 15.0


def rectangle_sides(width: int, height: int, fraction: float = DEFAULT_FRACTION) -> tuple[int, int]:
    if not 0 < fraction <= 1:
        raise ValueError(f"coverage fraction must be in (0, 1], got {fraction}")
    return (max(1, math.floor(fraction * width + 0.5)),
            max(1, math.floor(fraction * height + 0.5)))


def _rectangles(points: np.ndarray, width: int, height: int, fraction: float):
    """Half-open pixel ranges [r0, r1) × [c0, c1) that each inlier covers, clipped."""
    side_w, side_h = rectangle_sides(width, height, fraction)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    pts = pts[np.isfinite(pts).all(axis=1)]
    cols = np.floor(pts[:, 0]).astype(np.int64)
    rows = np.floor(pts[:, 1]).astype(np.int64)
    inside = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    cols, rows = cols[inside], rows[inside]
    # an inlier in pixel p covers the centres c with c − (s−1)//2 ≤ p ≤ c + s//2
    c0 = np.clip(cols - side_w // 2, 0, width)
    c1 = np.clip(cols + (side_w - 1) // 2 + 1, 0, width)
    r0 = np.clip(rows - side_h // 2, 0, height)
    r1 = np.clip(rows + (side_h - 1) // 2 + 1, 0, height)
    return r0, r1, c0, c1


def _covered_cells(r0, r1, c0, c1, num_rows: int, num_cols: int) -> np.ndarray:
    """A 2-D difference array turned into a covered mask: O(cells + rectangles)."""
    stride = num_cols + 1
    corners = np.concatenate([r0 * stride + c0, r1 * stride + c1, r0 * stride + c1,
                              r1 * stride + c0])
    weights = np.repeat(np.array([1, 1, -1, -1], dtype=np.int32), len(r0))
    size = (num_rows + 1) * stride
    diff = np.bincount(corners, weights, minlength=size).astype(np.float32)
    # OpenCV's integral image is the double cumulative sum, ~20x faster than numpy's cumsum
    # along axis 0; float32 is exact for these small integer counts
    sums = cv2.integral(diff.reshape(num_rows + 1, stride), sdepth=cv2.CV_32F)
    return sums[1:num_rows + 1, 1:num_cols + 1] > 0.5


def coverage_map(points: np.ndarray, width: int, height: int,
                 fraction: float = DEFAULT_FRACTION) -> np.ndarray:
    """H×W bool map of covered pixels for N×2 inlier positions (COLMAP pixels)."""
    return _covered_cells(*_rectangles(points, width, height, fraction), height, width)


def coverage_score(points: np.ndarray, width: int, height: int,
                   fraction: float = DEFAULT_FRACTION) -> float:
    """The share of covered pixels, in [0, 1]. Exact.

    With few inliers the union of rectangles is computed on the grid of their edges
    (coordinate compression: at most 2N × 2N cells), which is far smaller than the image;
    with many, on the pixels themselves.
    """
    r0, r1, c0, c1 = _rectangles(points, width, height, fraction)
    if len(r0) == 0:
        return 0.0
    if 16 * len(r0) ** 2 >= width * height:
        return float(_covered_cells(r0, r1, c0, c1, height, width).mean())
    ys, yi = np.unique(np.concatenate([r0, r1]), return_inverse=True)
    xs, xi = np.unique(np.concatenate([c0, c1]), return_inverse=True)
    n = len(r0)
    covered = _covered_cells(yi[:n], yi[n:], xi[:n], xi[n:], len(ys) - 1, len(xs) - 1)
    area = np.diff(ys)[:, None] * np.diff(xs)[None, :]
    return float(area[covered].sum() / (width * height))
