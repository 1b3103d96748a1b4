"""Descriptor matching: mutual nearest neighbours with Lowe's ratio test, vectorised."""

from __future__ import annotations

import numpy as np

# The similarity matrix is computed and reduced a block of rows at a time, a block of about
# BLOCK_ELEMENTS float32 (1 MB), so it stays in cache for the passes over it (argmax, column
# max, second max) where a whole 2,048 × 2,048 matrix went to memory and back for each. On
# 1,000 pairs of default seed 0 (the same matches) a query's matching took 48 → 41 ms while
# the machine's memory was slow and 31 → 30 ms while it was not. The rerank's 512 × 512 is
# one block, as before. Never fewer than MIN_BLOCK_ROWS: smaller products lose the gain to
# their overhead (and OpenBLAS rounds 64 rows differently).
BLOCK_ELEMENTS = 1 << 18
MIN_BLOCK_ROWS = 128


def mutual_nn_ratio(desc_a: np.ndarray, desc_b: np.ndarray, ratio: float = 0.8) -> np.ndarray:
    """M×2 index pairs (i in a, j in b): j is i's nearest neighbour and i is j's, and i's
    nearest is closer than `ratio` times its second nearest (distances, not squared).

    Descriptors are unit-norm (RootSIFT), so squared distance = 2 − 2·similarity.
    The similarities are computed and reduced a block of rows at a time: each row's
    nearest and second nearest, and a running maximum of each column, so i is j's nearest
    when its similarity is the column's maximum; of rows tied for a column's maximum the
    first wins, as an argmax would choose, before the ratio test.
    """
    if len(desc_a) == 0 or len(desc_b) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    desc_a = np.asarray(desc_a, np.float32)
    desc_b_t = np.asarray(desc_b, np.float32).T
    ratio_test = desc_b_t.shape[1] >= 2 and np.isfinite(ratio)  # ratio=inf: no ratio test
    nearest = np.empty(len(desc_a), np.intp)
    best = np.empty(len(desc_a), np.float32)
    second = np.full(len(desc_a), -np.inf, np.float32)
    column_max = np.full(desc_b_t.shape[1], -np.inf, np.float32)
    step = max(MIN_BLOCK_ROWS, BLOCK_ELEMENTS // desc_b_t.shape[1])
    for start in range(0, len(desc_a), step):
        block = desc_a[start:start + step] @ desc_b_t
        rows, done = np.arange(len(block)), slice(start, start + len(block))
        nearest[done] = block_nearest = block.argmax(axis=1)
        best[done] = block[rows, block_nearest]
        np.maximum(column_max, block.max(axis=0), out=column_max)
        if ratio_test:
            # the second nearest: the block's maxima put aside in place, one more max pass
            # (faster than a partition, and than copying out the rows that can still be
            # kept, as before: 8–15% less time a match, the same matches)
            block[rows, block_nearest] = -np.inf
            block.max(axis=1, out=second[done])
    kept = np.flatnonzero(best == column_max[nearest])
    _, first = np.unique(nearest[kept], return_index=True)  # rows tied for a column: the first
    kept = kept[np.sort(first)]
    if ratio_test:
        dist_best = np.sqrt(np.maximum(2.0 - 2.0 * best[kept], 0.0))
        dist_second = np.sqrt(np.maximum(2.0 - 2.0 * second[kept], 0.0))
        kept = kept[dist_best < ratio * dist_second]
    return np.stack([kept, nearest[kept]], axis=1).astype(np.int64)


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
