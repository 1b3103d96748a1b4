"""Image retrieval with VLAD over RootSIFT (DenseVLAD-style, no learned weights).

A codebook is learned with k-means on database descriptors; an image's descriptor is the
VLAD of its local descriptors with intra-normalisation, signed square root and L2
normalisation. Similarity is the cosine. With `assignments` > 1 each descriptor adds its
residual to that many nearest words (multiple assignment, Jégou & Chum 2012), which softens
the quantisation of descriptors that fall between two words. With `whiten` the VLADs are
projected on the database VLADs' principal axes, each divided by its standard deviation
(PCA whitening, as DenseVLAD does; Jégou & Chum 2012): co-occurring, bursty components —
repeated texture fills many words at once — stop dominating the cosine.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from core.errors import DataError

confs = {
    "vlad64": {"num_words": 64, "sample_per_image": 300, "seed": 0},
    # larger vocabularies and multiple assignment, measured against vlad64 by
    # scripts/bench_retrieval.py (none of them pays on version 2: see docs/results.md)
    "vlad128": {"num_words": 128, "sample_per_image": 300, "seed": 0},
    "vlad256": {"num_words": 256, "sample_per_image": 300, "seed": 0},
    "vlad64-ma3": {"num_words": 64, "sample_per_image": 300, "seed": 0, "assignments": 3},
    # PCA-whitened to at most 400 dimensions (fewer with fewer than 401 database images)
    "vlad256-w400": {"num_words": 256, "sample_per_image": 300, "seed": 0, "whiten": 400},
}
# The whitening is learnt on at most this many database VLADs (drawn with the conf's seed):
# 1,000 × 32,768 floats for 256 words is 128 MiB.
MAX_WHITENING_SAMPLES = 1000


WHITENING_BLOCK = 2048  # columns of the VLAD sample the whitening holds at a time


class ColumnBlocks:
    """Rows of float32 stored as blocks of `block` columns, each in a file of `folder` (or,
    from `of`, an array in memory), read back one block of every row at a time: the
    whitening's sample of 1,000 VLADs of 32,768 dimensions is 128 MiB, a block of it 16 MiB,
    so indexing a large database holds the one, not the other."""

    def __init__(self, folder: Path | None, width: int, block: int = WHITENING_BLOCK) -> None:
        self.width, self.rows = int(width), 0
        self.slices = [slice(c, min(c + block, self.width)) for c in range(0, self.width, block)]
        self._array: np.ndarray | None = None
        self._paths = [] if folder is None else [Path(folder) / f"columns{j}.f32"
                                                 for j in range(len(self.slices))]
        self._files = [path.open("wb") for path in self._paths]

    @classmethod
    def of(cls, array: np.ndarray, block: int = WHITENING_BLOCK) -> ColumnBlocks:
        """An array's rows as blocks (read without copying the array's other columns)."""
        blocks = cls(None, array.shape[1], block)
        blocks._array, blocks.rows = np.asarray(array, np.float32), len(array)
        return blocks

    def append(self, row: np.ndarray) -> None:
        row = np.asarray(row, np.float32)
        for file, columns in zip(self._files, self.slices, strict=True):
            file.write(np.ascontiguousarray(row[columns]).tobytes())
        self.rows += 1

    def __getitem__(self, j: int) -> np.ndarray:
        """Block j of every row: a fresh rows × block array (the caller may change it)."""
        if self._array is not None:
            return self._array[:, self.slices[j]].copy()
        self._files[j].flush()
        width = self.slices[j].stop - self.slices[j].start
        return np.fromfile(self._paths[j], np.float32).reshape(self.rows, width)

    def close(self) -> None:
        for file in self._files:
            file.close()


def _sum_by_word(words: np.ndarray, residuals: np.ndarray, num_words: int) -> np.ndarray:
    """num_words × d: the residuals of each word summed (float32, in their order: the same
    bits as `np.add.at` on zeros) by a sparse one-hot product."""
    import scipy.sparse

    ones = np.ones(len(words), np.float32)
    one_hot = scipy.sparse.csr_matrix((ones, (words, np.arange(len(words)))),
                                      shape=(num_words, len(words)))
    return np.asarray(one_hot @ residuals, np.float32)


class VladIndex:
    """A VLAD codebook learned from database descriptors."""

    def __init__(self, num_words: int = 64, seed: int = 0, assignments: int = 1) -> None:
        if not 1 <= int(assignments) <= int(num_words):
            raise ValueError(f"assignments must be in [1, {num_words}], got {assignments}")
        self.num_words = int(num_words)
        self.seed = int(seed)
        self.assignments = int(assignments)
        self.centroids: np.ndarray | None = None
        self.mean: np.ndarray | None = None  # the whitening, when fitted
        self.projection: np.ndarray | None = None

    @classmethod
    def from_conf(cls, rconf: dict) -> VladIndex:
        """The (unfitted) index of a retrieval preset (`confs`)."""
        return cls(rconf["num_words"], rconf["seed"], rconf.get("assignments", 1))

    def fit_codebook(self, samples: np.ndarray) -> VladIndex:
        if len(samples) < self.num_words:
            raise DataError(f"need at least {self.num_words} descriptors to learn the "
                             f"codebook, got {len(samples)}")
        from sklearn.cluster import MiniBatchKMeans  # a second to import: only here

        kmeans = MiniBatchKMeans(n_clusters=self.num_words, random_state=self.seed,
                                 n_init=3, batch_size=4096, max_iter=100)
        kmeans.fit(np.asarray(samples, dtype=np.float32))
        c = kmeans.cluster_centers_.astype(np.float32)
        self.centroids = c / np.maximum(np.linalg.norm(c, axis=1, keepdims=True), 1e-12)
        return self

    def vlad(self, descriptors: np.ndarray) -> np.ndarray:
        """The VLAD vector (the global descriptor) of one image, unit L2 norm (zeros if
        empty)."""
        assert self.centroids is not None, "fit_codebook first"
        k, d = self.centroids.shape
        out = np.zeros((k, d), dtype=np.float32)
        if len(descriptors):
            desc = np.asarray(descriptors, dtype=np.float32)
            for n, words in enumerate(self._words(desc)):
                residuals = desc - self.centroids[words]
                if n == 0:  # each word's residuals summed in order, as np.add.at, 4× faster
                    out = _sum_by_word(words, residuals, k)
                else:  # further assignments add onto those sums one residual at a time
                    np.add.at(out, words, residuals)
            out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)  # intra-norm
        out = np.sign(out) * np.sqrt(np.abs(out))  # power normalisation
        out = out.ravel()
        return out / max(float(np.linalg.norm(out)), 1e-12)

    def fit_whitening(self, vlads: np.ndarray | ColumnBlocks, dims: int) -> VladIndex:
        """PCA whitening learnt on database VLADs (rows, float32: an array, or `ColumnBlocks`
        read a block at a time): at most `dims` axes, and fewer than there are VLADs (the
        centred rows span one dimension less). The axes come from the n×n Gram matrix,
        accumulated in float64 over column blocks (an SVD of 1,000 × 32,768 in float64 needs a
        gigabyte), each block centred on its columns' mean as it is read."""
        blocks = vlads if isinstance(vlads, ColumnBlocks) else ColumnBlocks.of(vlads)
        means, gram = [], None
        for j in range(len(blocks.slices)):
            x = blocks[j]
            means.append(x.mean(axis=0, dtype=np.float64).astype(np.float32))
            x -= means[-1]
            part = x.astype(np.float64) @ x.T.astype(np.float64)
            gram = part if gram is None else gram + part
        self.mean = np.concatenate(means)
        eig, vec = np.linalg.eigh(gram)
        order = np.argsort(eig)[::-1]
        s = np.sqrt(np.maximum(eig[order], 0.0))
        n = blocks.rows
        keep = min(int(dims), n - 1, int(np.sum(s > 1e-6 * s[0])) if len(s) else 0)
        if keep < 1:
            raise DataError(f"whitening needs at least two different database images, got {n}")
        vec, s = vec[:, order[:keep]], s[:keep]
        std = s / np.sqrt(n)
        scale = 1.0 / (s * (std + 1e-6 * std[0]))  # unit axes (vecᵀx / s), then 1 / std
        self.projection = np.empty((keep, blocks.width), np.float32)
        for j, b in enumerate(blocks.slices):
            x = blocks[j]
            x -= means[j]
            self.projection[:, b] = (vec.T @ x.astype(np.float64)) * scale[:, None]
        return self

    def describe(self, descriptors: np.ndarray) -> np.ndarray:
        """The image's global descriptor: its VLAD, whitened if the index is, unit L2 norm."""
        vlad = self.vlad(descriptors)
        if self.projection is None:
            return vlad
        white = self.projection @ (vlad - self.mean)
        return white / max(float(np.linalg.norm(white)), 1e-12)

    def _words(self, desc: np.ndarray) -> list[np.ndarray]:
        """Each descriptor's `assignments` nearest words (one array per assignment)."""
        sim = desc @ self.centroids.T
        if self.assignments == 1:
            return [np.argmax(sim, axis=1)]
        return list(np.argpartition(-sim, self.assignments - 1, axis=1)[:, :self.assignments].T)

    def state(self) -> dict[str, np.ndarray]:
        whitening = ({} if self.projection is None else
                     {"mean": self.mean, "projection": self.projection})
        return {"centroids": self.centroids, **whitening}

    def load_state(self, state: dict[str, np.ndarray]) -> VladIndex:
        self.centroids = np.asarray(state["centroids"], dtype=np.float32)
        if "projection" in state:
            self.mean = np.asarray(state["mean"], dtype=np.float32)
            self.projection = np.asarray(state["projection"], dtype=np.float32)
        return self


def top_k(query: np.ndarray, database_chunks: Iterable[np.ndarray], k: int) -> tuple[
        np.ndarray, np.ndarray]:
    """Indices and cosine scores of the k most similar database descriptors, best first.

    The database comes in chunks (rows of unit vectors) so it never has to fit in memory.
    Ties are broken by the lower index, so results are deterministic.
    """
    best_idx = np.zeros(0, dtype=np.int64)
    best_score = np.zeros(0, dtype=np.float32)
    offset = 0
    for chunk in database_chunks:
        scores = np.asarray(chunk, dtype=np.float32) @ np.asarray(query, dtype=np.float32)
        idx = np.concatenate([best_idx, offset + np.arange(len(scores))])
        sc = np.concatenate([best_score, scores])
        order = np.lexsort((idx, -sc))[:k]
        best_idx, best_score = idx[order], sc[order]
        offset += len(scores)
    return best_idx, best_score


def chunks(array_like, size: int = 1024) -> Iterator[np.ndarray]:
    """Read an HDF5 dataset (or array) in row chunks."""
    for start in range(0, len(array_like), size):
        yield np.asarray(array_like[start:start + size])
