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

The map is computed exactly in O(pixels + inliers) with a 2-D difference array. The score,
which needs only the number of covered pixels, is computed on bit rows: each image row is a
row of 64-bit words, an inlier sets its rectangle's columns in its own row, and a sliding OR
over the rectangle's height (log₂ of it in doublings) spreads them to the rows it covers, then
the bits are counted — exact, and 10 words a row instead of 640 pixels.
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


def _inlier_pixels(points: np.ndarray, width: int, height: int):
    """(rows, cols) of the pixels holding the finite inliers inside the image, and the mask
    of the points they come from."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    keep = np.isfinite(pts).all(axis=1)
    cols = np.floor(np.where(keep, pts[:, 0], -1)).astype(np.int64)
    rows = np.floor(np.where(keep, pts[:, 1], -1)).astype(np.int64)
    keep &= (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    return rows[keep], cols[keep], keep


def _span(pixel: np.ndarray, side: int, size: int):
    """The half-open range of centres an inlier in `pixel` covers, clipped: an inlier in
    pixel p covers the centres c with c − (s−1)//2 ≤ p ≤ c + s//2."""
    return np.clip(pixel - side // 2, 0, size), np.clip(pixel + (side - 1) // 2 + 1, 0, size)


def _rectangles(points: np.ndarray, width: int, height: int, fraction: float):
    """Half-open pixel ranges [r0, r1) × [c0, c1) that each inlier covers, clipped."""
    side_w, side_h = rectangle_sides(width, height, fraction)
    rows, cols, _ = _inlier_pixels(points, width, height)
    return (*_span(rows, side_h, height), *_span(cols, side_w, width))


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


WORD = 64
ALL_ONES = np.uint64(0xFFFF_FFFF_FFFF_FFFF)


def _run_masks(c0: np.ndarray, c1: np.ndarray):
    """The 64-bit words of the column runs [c0, c1): (owner index, word index, mask)."""
    first, last = c0 // WORD, (c1 - 1) // WORD
    count = last - first + 1
    owner = np.repeat(np.arange(len(c0)), count)
    word = first[owner] + np.arange(len(owner)) - np.repeat(np.cumsum(count) - count, count)
    lo = np.maximum(c0[owner] - word * WORD, 0).astype(np.uint64)
    length = (np.minimum(c1[owner] - word * WORD, WORD) - lo.astype(np.int64)).astype(np.uint64)
    ones = np.where(length >= WORD, ALL_ONES,
                    (np.uint64(1) << np.minimum(length, np.uint64(WORD - 1))) - np.uint64(1))
    return owner, word, ones << lo


def _sliding_or(rows: np.ndarray, length: int) -> np.ndarray:
    """out[:, i] = OR of rows[:, i : i + length] (rows past the end count as zero), by
    doubling the window: ⌈log₂ length⌉ passes."""
    acc, span = rows.copy(), 1
    while span < length:
        step = min(span, length - span)
        acc[:, :-step] |= acc[:, step:]
        span += step
    return acc


def coverage_scores(point_sets: list[np.ndarray], width: int, height: int,
                    fraction: float = DEFAULT_FRACTION) -> np.ndarray:
    """The coverage score of each of several N×2 inlier sets in images of one size, in one
    vectorised pass (the bit-row count of the module doc); exact."""
    side_w, side_h = rectangle_sides(width, height, fraction)
    sets = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in point_sets]
    if not sets:
        return np.zeros(0)
    rows, cols, keep = _inlier_pixels(np.concatenate(sets), width, height)
    owner_set = np.repeat(np.arange(len(sets)), [len(p) for p in sets])[keep]
    top = (side_h - 1) // 2  # rows of centres above an inlier that it covers
    bits = np.zeros((len(sets), height + top + side_h, (width + WORD - 1) // WORD), np.uint64)
    if len(rows):
        owner, word, masks = _run_masks(*_span(cols, side_w, width))
        np.bitwise_or.at(bits, (owner_set[owner], rows[owner] + top, word), masks)
    covered = _sliding_or(bits, side_h)[:, :height]
    return np.bitwise_count(covered).sum(axis=(1, 2), dtype=np.int64) / (width * height)


def coverage_score(points: np.ndarray, width: int, height: int,
                   fraction: float = DEFAULT_FRACTION) -> float:
    """The share of covered pixels, in [0, 1]. Exact."""
    return float(coverage_scores([points], width, height, fraction)[0])
