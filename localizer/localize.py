"""Localize queries against a database: features → retrieval → matching → 2D–3D → PnP.

Each stage caches its output in HDF5 keyed by image name, as hloc does, and skips work already
on disk: `features.h5` (keypoints, RootSIFT, and for database images the keypoints' 3D points),
`retrieval.h5` (codebook and database descriptors), `candidates.h5` (the top-k candidates of
every finished query). The dataset is any object with the `pipeline.datasets.Dataset` methods.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

from . import features as features_mod
from . import retrieval as retrieval_mod
from .candidate import Candidate, is_complete, write_candidates
from .lifting import lift_keypoints
from .matching import mutual_nn_ratio
from .pnp import estimate_pose

logger = logging.getLogger("localizer")

confs = {
    "default": {"features": "sift", "retrieval": "vlad64", "ratio": 0.8, "max_error": 8.0,
                "top_k": 10, "seed": 0},
    "fast": {"features": "sift-1k", "retrieval": "vlad64", "ratio": 0.8, "max_error": 8.0,
             "top_k": 10, "seed": 0},
}

FEATURES, RETRIEVAL, CANDIDATES = "features.h5", "retrieval.h5", "candidates.h5"


def _extractor(conf: dict) -> features_mod.SiftExtractor:
    return features_mod.SiftExtractor(**features_mod.confs[conf["features"]])


def extract_database(dataset, out: Path, conf: dict) -> None:
    """Features and 3D points of every database image not yet in features.h5."""
    extractor = _extractor(conf)
    with h5py.File(out / FEATURES, "a") as h5:
        db = h5.require_group("db")
        todo = [n for n in dataset.database_names() if n not in db]
        for name in tqdm(todo, desc="database features", unit="img"):
            kp, desc, _ = extractor(dataset.database_image(name))
            xyz = lift_keypoints(kp, dataset.database_xyz(name))
            group = db.create_group(name)
            group.create_dataset("keypoints", data=kp)
            group.create_dataset("descriptors", data=desc.astype(np.float16))
            group.create_dataset("points3d", data=xyz.astype(np.float32))


def build_index(dataset, out: Path, conf: dict) -> None:
    """The VLAD codebook and the database's global descriptors, once per database."""
    names = dataset.database_names()
    rconf = retrieval_mod.confs[conf["retrieval"]]
    with h5py.File(out / RETRIEVAL, "a") as h5:
        if "names" in h5 and [n.decode() for n in h5["names"][()]] == names:
            return
        for key in list(h5):
            del h5[key]
        index = retrieval_mod.VladIndex(rconf["num_words"], rconf["pca_dim"], rconf["seed"])
        rng = np.random.default_rng(rconf["seed"])
        with h5py.File(out / FEATURES, "r") as feats:
            samples = []
            for name in names:
                desc = feats["db"][name]["descriptors"]
                take = np.sort(rng.permutation(len(desc))[: rconf["sample_per_image"]])
                samples.append(np.asarray(desc[()][take], np.float32))
            index.fit_codebook(np.concatenate(samples))
            vlads = h5.create_dataset("vlad", shape=(len(names), index.centroids.size),
                                      dtype=np.float32)
            for i, name in enumerate(tqdm(names, desc="database VLAD", unit="img")):
                vlads[i] = index.vlad(feats["db"][name]["descriptors"][()])
        index.fit_pca(vlads[()] if rconf["pca_dim"] else None)
        final = h5.create_dataset("descriptors", shape=(len(names),
                                  index.project(vlads[0:1]).shape[1]), dtype=np.float32)
        for start in range(0, len(names), 1024):
            final[start:start + 1024] = index.project(vlads[start:start + 1024])
        for key, value in index.state().items():
            h5.create_dataset(f"index/{key}", data=value)
        h5.create_dataset("names", data=np.array(names, dtype="S"))


class _Localizer:
    """Per-query work, with the database read from disk one retrieved image at a time."""

    def __init__(self, dataset, out: Path, conf: dict) -> None:
        self.dataset, self.conf = dataset, conf
        self.extractor = _extractor(conf)
        self.features = h5py.File(out / FEATURES, "r")
        self.retrieval = h5py.File(out / RETRIEVAL, "r")
        rconf = retrieval_mod.confs[conf["retrieval"]]
        self.index = retrieval_mod.VladIndex(rconf["num_words"], rconf["pca_dim"]).load_state(
            {k: v[()] for k, v in self.retrieval["index"].items()})
        self.db_names = [n.decode() for n in self.retrieval["names"][()]]

    def close(self) -> None:
        self.features.close()
        self.retrieval.close()

    def __call__(self, query: str) -> tuple[list[Candidate], dict[str, float]]:
        timings = {}
        t = time.perf_counter()
        camera = self.dataset.query_camera(query)
        kp, desc, _ = self.extractor(self.dataset.query_image(query))
        timings["features"] = time.perf_counter() - t

        t = time.perf_counter()
        global_desc = self.index.project(self.index.vlad(desc))[0]
        idx, scores = retrieval_mod.top_k(global_desc,
                                          retrieval_mod.chunks(self.retrieval["descriptors"]),
                                          self.conf["top_k"])
        timings["retrieval"] = time.perf_counter() - t

        timings["matching"] = timings["pnp"] = 0.0
        candidates = []
        for rank, (i, score) in enumerate(zip(idx, scores, strict=True)):
            db_name = self.db_names[int(i)]
            t = time.perf_counter()
            group = self.features["db"][db_name]
            db_kp, db_xyz = group["keypoints"][()], group["points3d"][()]
            matches = mutual_nn_ratio(desc, group["descriptors"][()].astype(np.float32),
                                      self.conf["ratio"])
            valid = np.isfinite(db_xyz[matches[:, 1]]).all(axis=1)
            corr = matches[valid]
            timings["matching"] += time.perf_counter() - t
            t = time.perf_counter()
            result = estimate_pose(kp[corr[:, 0]], db_xyz[corr[:, 1]], camera,
                                   self.conf["max_error"], seed=self.conf["seed"])
            timings["pnp"] += time.perf_counter() - t
            inl = corr[result.inlier_mask]
            candidates.append(Candidate(
                query, db_name, rank, float(score), len(matches), len(corr), len(inl),
                result.pose, kp[inl[:, 0]], db_kp[inl[:, 1]], db_xyz[inl[:, 1]]))
        return candidates, timings


def _localize_batch(dataset, out: Path, conf: dict, queries: list[str]):
    """Localize a batch of queries in one worker (a process of joblib or Dask)."""
    localizer = _Localizer(dataset, Path(out), conf)
    try:
        return [(q, *localizer(q)) for q in queries]
    finally:
        localizer.close()


def _batches(queries: list[str], size: int) -> list[list[str]]:
    return [queries[i:i + size] for i in range(0, len(queries), size)]


def _run_batches(dataset, out: Path, conf: dict, todo: list[str], jobs: int,
                 client=None):
    """Yield (query, candidates, timings) as batches finish: serially, with joblib
    processes, or on a Dask cluster. Results do not depend on which (PnP is seeded)."""
    if client is not None:
        from dask.distributed import as_completed

        futures = [client.submit(_localize_batch, dataset, out, conf, b, pure=False)
                   for b in _batches(todo, 4)]
        for future in as_completed(futures):
            yield from future.result()
    elif jobs > 1:
        from joblib import Parallel, delayed

        parallel = Parallel(n_jobs=jobs, backend="loky", return_as="generator_unordered")
        for batch in parallel(delayed(_localize_batch)(dataset, out, conf, b)
                              for b in _batches(todo, 4)):
            yield from batch
    else:
        localizer = _Localizer(dataset, out, conf)
        try:
            for query in todo:
                yield (query, *localizer(query))
        finally:
            localizer.close()


def main(dataset, out: str | Path, conf: dict | str = "default", top_k: int | None = None,
         queries: list[str] | None = None, jobs: int = 1, client=None) -> Path:
    """Localize every query (or `queries`) of `dataset`; returns the candidates file.

    `jobs` > 1 runs the per-query work in that many processes (joblib); `client`, a
    `dask.distributed.Client`, runs it on a cluster whose workers see the same paths.
    Finished queries are written as they arrive, so an interrupted run loses none.
    """
    conf = dict(confs[conf] if isinstance(conf, str) else conf)
    if top_k is not None:
        conf["top_k"] = int(top_k)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    extract_database(dataset, out, conf)
    build_index(dataset, out, conf)
    queries = dataset.query_names() if queries is None else queries
    with h5py.File(out / CANDIDATES, "a") as h5:
        todo = [q for q in queries if not is_complete(h5, q)]
        if len(todo) < len(queries):
            logger.info("%d of %d queries already localized", len(queries) - len(todo),
                        len(queries))
        results = _run_batches(dataset, out, conf, todo, jobs, client)
        for query, candidates, timings in tqdm(results, total=len(todo), desc="localize",
                                               unit="query"):
            write_candidates(h5, query, candidates, timings)
            h5.flush()
    return out / CANDIDATES
