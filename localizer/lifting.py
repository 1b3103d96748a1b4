"""2D–3D: database keypoints → world points from the image's per-pixel XYZ map."""

from __future__ import annotations

import numpy as np


def lift_keypoints(keypoints: np.ndarray, xyz: np.ndarray, max_spread: float = 0.05) -> np.ndarray:
    """N×3 world points for N keypoints (COLMAP pixels) from an H×W×3 map (NaN = no 3D).

    Bilinear interpolation where the four neighbouring pixels are all valid and agree (no two
    farther apart than `max_spread` metres, i.e. not across a depth edge); the nearest pixel
    otherwise; NaN where that pixel has no 3D.
    """
    h, w = xyz.shape[:2]
    kp = np.asarray(keypoints, dtype=np.float64).reshape(-1, 2)
    # pixel centres are at +0.5: continuous index = coordinate − 0.5
    u, v = kp[:, 0] - 0.5, kp[:, 1] - 0.5
    x0 = np.clip(np.floor(u).astype(int), 0, w - 2)
    y0 = np.clip(np.floor(v).astype(int), 0, h - 2)
    fx = np.clip(u - x0, 0.0, 1.0)[:, None]
    fy = np.clip(v - y0, 0.0, 1.0)[:, None]
    p00, p01 = xyz[y0, x0], xyz[y0, x0 + 1]
    p10, p11 = xyz[y0 + 1, x0], xyz[y0 + 1, x0 + 1]
    corners = np.stack([p00, p01, p10, p11], axis=1)  # N×4×3
    # fmax/fmin skip NaN without warning; `agree` below rejects any NaN corner anyway
    spread = np.fmax.reduce(corners, axis=1) - np.fmin.reduce(corners, axis=1)
    agree = np.all(np.isfinite(corners), axis=(1, 2))
    with np.errstate(invalid="ignore"):
        agree &= np.all(spread <= max_spread, axis=1)
    bilinear = (p00 * (1 - fx) * (1 - fy) + p01 * fx * (1 - fy)
                + p10 * (1 - fx) * fy + p11 * fx * fy)
    nx = np.clip(np.rint(u).astype(int), 0, w - 1)
    ny = np.clip(np.rint(v).astype(int), 0, h - 1)
    nearest = xyz[ny, nx]
    return np.where(agree[:, None], bilinear, nearest)
