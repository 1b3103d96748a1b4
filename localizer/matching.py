"""Descriptor matching: mutual nearest neighbours with Lowe's ratio test, vectorised."""

from __future__ import annotations

import numpy as np


def mutual_nn_ratio(desc_a: np.ndarray, desc_b: np.ndarray, ratio: float = 0.8) -> np.ndarray:
    """M×2 index pairs (i in a, j in b): j is i's nearest neighbour and i is j's, and i's
    nearest is closer than `ratio` times its second nearest (distances, not squared).

    Descriptors are unit-norm (RootSIFT), so squared distance = 2 − 2·similarity.
    """
    if len(desc_a) == 0 or len(desc_b) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    desc_a = np.asarray(desc_a, np.float32)
    desc_b = np.asarray(desc_b, np.float32)
    sim = desc_a @ desc_b.T
    nn_ab = np.argmax(sim, axis=1)
    # a column-wise argmax over a C-ordered matrix is ~30x slower than a second product
    nn_ba = np.argmax(desc_b @ desc_a.T, axis=1)
    rows = np.arange(len(desc_a))
    mutual = nn_ba[nn_ab] == rows
    if sim.shape[1] >= 2:
        best = sim[rows, nn_ab]
        sim[rows, nn_ab] = -np.inf  # two argmax passes are much faster than a partition
        second = sim.max(axis=1)
        dist_best = np.sqrt(np.maximum(2.0 - 2.0 * best, 0.0))
        dist_second = np.sqrt(np.maximum(2.0 - 2.0 * second, 0.0))
        passes = dist_best < ratio * dist_second
    else:
        passes = np.ones(len(desc_a), dtype=bool)
    keep = mutual & passes
    return np.stack([rows[keep], nn_ab[keep]], axis=1).astype(np.int64)
