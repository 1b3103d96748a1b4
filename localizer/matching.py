"""Descriptor matching: mutual nearest neighbours with Lowe's ratio test, vectorised."""

from __future__ import annotations

import numpy as np


def mutual_nn_ratio(desc_a: np.ndarray, desc_b: np.ndarray, ratio: float = 0.8) -> np.ndarray:
    """M×2 index pairs (i in a, j in b): j is i's nearest neighbour and i is j's, and i's
    nearest is closer than `ratio` times its second nearest (distances, not squared).

    Descriptors are unit-norm (RootSIFT), so squared distance = 2 − 2·similarity.
    One similarity product serves both directions: i is j's nearest when its similarity is
    the column's maximum (a column-wise max is fast where a column-wise argmax over a C-ordered
    matrix is ~15× slower than the product); of rows tied for a column's maximum the first
    wins, as an argmax would choose, before the ratio test.
    """
    if len(desc_a) == 0 or len(desc_b) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    sim = np.asarray(desc_a, np.float32) @ np.asarray(desc_b, np.float32).T
    rows = np.arange(len(sim))
    nn_ab = np.argmax(sim, axis=1)
    best = sim[rows, nn_ab]
    kept = rows[best == sim.max(axis=0)[nn_ab]]
    _, first = np.unique(nn_ab[kept], return_index=True)  # rows tied for a column: the first
    kept = kept[np.sort(first)]
    if sim.shape[1] >= 2 and np.isfinite(ratio):  # ratio=inf: no ratio test
        sim[rows, nn_ab] = -np.inf  # two max passes are much faster than a partition
        second = sim[kept].max(axis=1)
        dist_best = np.sqrt(np.maximum(2.0 - 2.0 * best[kept], 0.0))
        dist_second = np.sqrt(np.maximum(2.0 - 2.0 * second, 0.0))
        kept = kept[dist_best < ratio * dist_second]
    return np.stack([kept, nn_ab[kept]], axis=1).astype(np.int64)


def mutual_nn(desc_a: np.ndarray, desc_b: np.ndarray) -> np.ndarray:
    """M×2 index pairs (i in a, j in b) that are each other's nearest neighbour, with no
    ratio test (InLoc's dense matching, which keeps the matches repeated structure gives);
    of rows tied for a column's maximum the first wins, as in `mutual_nn_ratio`."""
    return mutual_nn_ratio(desc_a, desc_b, ratio=np.inf)


# A localizer conf's "matcher" names one; each takes (desc_a, desc_b, conf) → M×2.
MATCHERS = {
    "mnn-ratio": lambda a, b, conf: mutual_nn_ratio(a, b, conf["ratio"]),
    "mnn": lambda a, b, conf: mutual_nn(a, b),
}
