"""Image retrieval with VLAD over RootSIFT (DenseVLAD-style, no learned weights).

A codebook is learned with k-means on database descriptors; an image's descriptor is the
VLAD of its local descriptors with intra-normalisation, signed square root and L2
normalisation, optionally PCA-whitened. Similarity is the cosine.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import numpy as np
from sklearn.cluster import MiniBatchKMeans
from sklearn.decomposition import PCA

from .errors import DataError

confs = {
    "vlad128": {"num_words": 128, "sample_per_image": 300, "pca_dim": None, "seed": 0},
    "vlad64": {"num_words": 64, "sample_per_image": 300, "pca_dim": None, "seed": 0},
    "vlad64-pca": {"num_words": 64, "sample_per_image": 300, "pca_dim": 256, "seed": 0},
}


class VladIndex:
    """A VLAD codebook (and optional PCA whitening) learned from database descriptors."""

    def __init__(self, num_words: int = 64, pca_dim: int | None = None, seed: int = 0) -> None:
        self.num_words = int(num_words)
        self.pca_dim = pca_dim
        self.seed = int(seed)
        self.centroids: np.ndarray | None = None
        self.pca_mean: np.ndarray | None = None
        self.pca_components: np.ndarray | None = None  # whitened: rows scaled by 1/sqrt(var)

    def fit_codebook(self, samples: np.ndarray) -> VladIndex:
        if len(samples) < self.num_words:
            raise DataError(f"need at least {self.num_words} descriptors to learn the "
                             f"codebook, got {len(samples)}")
        kmeans = MiniBatchKMeans(n_clusters=self.num_words, random_state=self.seed,
                                 n_init=3, batch_size=4096, max_iter=100)
        kmeans.fit(np.asarray(samples, dtype=np.float32))
        c = kmeans.cluster_centers_.astype(np.float32)
        self.centroids = c / np.maximum(np.linalg.norm(c, axis=1, keepdims=True), 1e-12)
        return self

    def vlad(self, descriptors: np.ndarray) -> np.ndarray:
        """The raw (un-whitened) VLAD vector of one image, unit L2 norm (zeros if empty)."""
        assert self.centroids is not None, "fit_codebook first"
        k, d = self.centroids.shape
        out = np.zeros((k, d), dtype=np.float32)
        if len(descriptors):
            desc = np.asarray(descriptors, dtype=np.float32)
            words = np.argmax(desc @ self.centroids.T, axis=1)
            np.add.at(out, words, desc - self.centroids[words])
            out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)  # intra-norm
        out = np.sign(out) * np.sqrt(np.abs(out))  # power normalisation
        out = out.ravel()
        return out / max(float(np.linalg.norm(out)), 1e-12)

    def fit_pca(self, vlads: np.ndarray) -> VladIndex:
        if self.pca_dim is None:
            return self
        dim = min(self.pca_dim, len(vlads) - 1)
        pca = PCA(n_components=dim, whiten=True, random_state=self.seed).fit(vlads)
        self.pca_mean = pca.mean_.astype(np.float32)
        self.pca_components = (pca.components_ / np.sqrt(pca.explained_variance_)[:, None]
                               ).astype(np.float32)
        return self

    def project(self, vlads: np.ndarray) -> np.ndarray:
        """The final global descriptors (PCA-whitened if configured), unit L2 norm."""
        vlads = np.atleast_2d(np.asarray(vlads, dtype=np.float32))
        if self.pca_components is not None:
            vlads = (vlads - self.pca_mean) @ self.pca_components.T
            vlads /= np.maximum(np.linalg.norm(vlads, axis=1, keepdims=True), 1e-12)
        return vlads

    def state(self) -> dict[str, np.ndarray]:
        out = {"centroids": self.centroids}
        if self.pca_components is not None:
            out |= {"pca_mean": self.pca_mean, "pca_components": self.pca_components}
        return out

    def load_state(self, state: dict[str, np.ndarray]) -> VladIndex:
        self.centroids = np.asarray(state["centroids"], dtype=np.float32)
        if "pca_components" in state:
            self.pca_mean = np.asarray(state["pca_mean"], dtype=np.float32)
            self.pca_components = np.asarray(state["pca_components"], dtype=np.float32)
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
