"""Localize queries against a database: features → retrieval → matching → 2D–3D → PnP.

The database stages and the candidates are cached in HDF5 keyed by image name, as hloc does,
and work already on disk is skipped (query features are computed afresh, not cached):
`features/` (database keypoints, RootSIFT and the keypoints' 3D points, in atomic shards),
`retrieval.h5` (codebook and database descriptors), `candidates.journal/` (one atomic shard per
finished query) merged into `candidates.h5` at the end of every run; `inputs.json` binds them
to the inputs they were computed from (`inputs`).
The dataset is any `core.dataset.MapDataset` (`pipeline.datasets.Dataset` is one). A
dataset whose `has_depth` is False (no per-pixel 3D, e.g. Cambridge Landmarks) gets the
SfM-map variant: the database keypoints' 3D comes from `triangulation` at the known poses.
"""

from __future__ import annotations

import functools
import json
import logging
import time
from pathlib import Path

import cv2
import h5py
import numpy as np
from tqdm import tqdm

from core.atomic import atomic_path
from core.dataset import MapDataset
from core.jsonfile import read_json_object, write_json
from core.store import (
    ShardedH5,
    batches,
    clean_temporaries,
    decode_names,
    discard,
    encode_names,
    is_current,
    merge,
    write_shard,
)

from . import features as features_mod
from . import inputs, triangulation
from . import retrieval as retrieval_mod
from .candidate import Candidate, write_query
from .lifting import lift_keypoints
from .matching import mutual_nn_ratio
from .pnp import estimate_pose

logger = logging.getLogger("localizer")

# `shortlist`: VLAD retrieves that many database images, which are reranked by the number of
# mutual-NN + ratio matches among the `rerank_keypoints` strongest keypoints of both images;
# the best `top_k` become the candidates (InLoc's shortlist-then-rerank, with cheap matching).
# A shortlist of `top_k` (or none) keeps VLAD's order.
confs = {
    "default": {"features": "sift", "retrieval": "vlad64", "ratio": 0.8, "max_error": 8.0,
                "top_k": 10, "shortlist": 100, "rerank_keypoints": 512, "seed": 0,
                "triangulation": "default"},
    "vlad": {"features": "sift", "retrieval": "vlad64", "ratio": 0.8, "max_error": 8.0,
             "top_k": 10, "shortlist": None, "rerank_keypoints": None, "seed": 0,
             "triangulation": "default"},
    "fast": {"features": "sift-1k", "retrieval": "vlad64", "ratio": 0.8, "max_error": 8.0,
             "top_k": 10, "shortlist": None, "rerank_keypoints": None, "seed": 0,
             "triangulation": "default"},
}

FEATURES, RETRIEVAL, CANDIDATES = "features", "retrieval.h5", "candidates.h5"
CONF_FILE = "localizer_conf.json"  # the conf the run's candidates were made with
JOURNAL = "candidates.journal"  # one atomic shard per finished query; candidates.h5 is merged
MAX_CODEBOOK_SAMPLES = 200_000
# Queries per task of a worker (joblib, Dask): small enough to balance 2–16 workers over a
# few hundred queries, large enough that opening the feature store is paid once per batch.
QUERY_BATCH = 4
DOWNSCALE_ABOVE = 1.5  # a query whose longer side exceeds this × the database's is downscaled
# The rerank's descriptors (the strongest keypoints of each shortlisted database image) are
# kept in memory up to this size per worker: a tiny or small building whole, ~500 images of a
# large one (128 KiB each at 512 keypoints); reading one from HDF5 costs about half its match.
RERANK_CACHE_BYTES = 64 << 20


def _extractor(conf: dict) -> features_mod.SiftExtractor:
    return features_mod.SiftExtractor(**features_mod.confs[conf["features"]])


def _write_db_features(group: h5py.Group, kp, desc, xyz) -> None:
    group.create_dataset("keypoints", data=kp)
    group.create_dataset("descriptors", data=desc.astype(np.float16))
    group.create_dataset("points3d", data=xyz.astype(np.float32))


def _extract_batch(dataset: MapDataset, conf: dict, names: list[str]) -> list[tuple]:
    """(name, keypoints, RootSIFT, 3D points) of a batch of database images (any process)."""
    extractor = _extractor(conf)
    out = []
    for name in names:
        try:
            image = dataset.database_image(name)
        except ValueError as err:  # the dataset's error names the file
            raise type(err)(f"{err}; a damaged database image can be left out with "
                            f"--exclude-database {name}") from None
        kp, desc, _ = extractor(image)
        xyz = (lift_keypoints(kp, dataset.database_xyz(name)) if dataset.has_depth
               else np.full((len(kp), 3), np.nan))  # filled by triangulation
        out.append((name, kp, desc, xyz))
    return out


def extract_database(dataset: MapDataset, out: Path, conf: dict, shard_size: int = 16,
                     jobs: int = 1) -> None:
    """Features and 3D points of every database image not yet in the features store,
    written in atomic shards (a kill loses at most the shards being computed). With
    `jobs` > 1 the images are processed by that many processes; this process writes."""
    folder = out / FEATURES
    clean_temporaries(folder)
    with ShardedH5(folder) as store:
        todo = [n for n in dataset.database_names() if n not in store]
    if not todo:
        return
    if jobs > 1:
        from joblib import Parallel, delayed

        results = Parallel(n_jobs=jobs, backend="loky", return_as="generator")(
            delayed(_extract_batch)(dataset, conf, b) for b in batches(todo, shard_size))
    else:
        results = (_extract_batch(dataset, conf, b) for b in batches(todo, shard_size))
    with tqdm(total=len(todo), desc="database features", unit="img") as bar:
        for batch in results:
            write_shard(folder, {name: functools.partial(_write_db_features, kp=kp, desc=desc,
                                                         xyz=xyz)
                                 for name, kp, desc, xyz in batch})
            bar.update(len(batch))


def _sample_size(rconf: dict, num_images: int) -> int:
    """Descriptors per image for the codebook, capped so the sample stays ~200k rows."""
    return max(10, min(rconf["sample_per_image"], MAX_CODEBOOK_SAMPLES // max(num_images, 1)))


def database_max_side(dataset: MapDataset, names: list[str]) -> int:
    """The longer side of the largest database image, in pixels (queries far larger are
    downscaled to it)."""
    return max(max(c.width, c.height) for c in map(dataset.database_camera, names))


def build_index(dataset: MapDataset, out: Path, conf: dict) -> None:
    """The VLAD codebook and the database's global descriptors, once per database; written
    to a temporary file and renamed, so retrieval.h5 is either complete or absent."""
    names = dataset.database_names()
    rconf = retrieval_mod.confs[conf["retrieval"]]
    path = out / RETRIEVAL
    if is_current(path, names):
        return
    index = retrieval_mod.VladIndex(rconf["num_words"], rconf["seed"])
    rng = np.random.default_rng(rconf["seed"])
    per_image = _sample_size(rconf, len(names))
    with (ShardedH5(out / FEATURES) as feats, atomic_path(path) as tmp,
          h5py.File(tmp, "w") as h5):
        samples = []
        for name in names:
            desc = feats[name]["descriptors"]
            take = np.sort(rng.permutation(len(desc))[:per_image])
            samples.append(np.asarray(desc[()][take], np.float32))
        index.fit_codebook(np.concatenate(samples))
        del samples
        vlads = h5.create_dataset("descriptors", shape=(len(names), index.centroids.size),
                                  dtype=np.float32)
        for i, name in enumerate(tqdm(names, desc="database VLAD", unit="img")):
            vlads[i] = index.vlad(feats[name]["descriptors"][()])
        for key, value in index.state().items():
            h5.create_dataset(f"index/{key}", data=value)
        h5.create_dataset("names", data=encode_names(names))
        h5.attrs["max_side"] = database_max_side(dataset, names)


class _Localizer:
    """Per-query work, with the database read from disk one retrieved image at a time."""

    def __init__(self, dataset: MapDataset, out: Path, conf: dict) -> None:
        self.dataset, self.conf = dataset, conf
        self.extractor = _extractor(conf)
        self.features = ShardedH5(out / FEATURES)
        self.retrieval = h5py.File(out / RETRIEVAL, "r")
        rconf = retrieval_mod.confs[conf["retrieval"]]
        self.index = retrieval_mod.VladIndex(rconf["num_words"]).load_state(
            {k: v[()] for k, v in self.retrieval["index"].items()})
        self.db_names = decode_names(self.retrieval["names"][()])
        self.sfm = (None if dataset.has_depth
                    else h5py.File(out / triangulation.TRIANGULATION, "r"))
        # recorded with the index (computed here for an index made before it was recorded)
        self.max_side = int(self.retrieval.attrs.get("max_side", 0)
                            or database_max_side(dataset, self.db_names))
        self._said_downscaled = False
        self._rerank_cache: dict[str, np.ndarray] = {}  # float16, most recently used last
        self._rerank_bytes = 0

    def fit_to_database(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A query much larger than the database images (a 6000×4000 photo against 1600 px
        cutouts) is downscaled to their size for feature extraction, as matching at a
        resolution the database lacks only costs time and memory; returns the image and the
        (x, y) factors that map its keypoints back to the query's own pixels."""
        h, w = image.shape[:2]
        if max(h, w) <= DOWNSCALE_ABOVE * self.max_side:
            return image, np.ones(2, np.float32)
        factor = self.max_side / max(h, w)
        size = (max(1, round(w * factor)), max(1, round(h * factor)))
        if not self._said_downscaled:
            logger.info("queries over %.1f× the database images' %d px are downscaled to it for "
                        "features (%dx%d → %dx%d); poses are in the query's own pixels",
                        DOWNSCALE_ABOVE, self.max_side, w, h, *size)
            self._said_downscaled = True
        small = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        return small, np.array([size[0] / w, size[1] / h], np.float32)

    def close(self) -> None:
        self.features.close()
        self.retrieval.close()
        if self.sfm is not None:
            self.sfm.close()

    def points3d(self, db_name: str, group: h5py.Group) -> np.ndarray:
        """The database keypoints' 3D: lifted from depth, or triangulated (SfM map)."""
        if self.sfm is None:
            return group["points3d"][()]
        return self.sfm["points3d"][db_name][()]

    def rerank(self, desc: np.ndarray, shortlist: np.ndarray) -> np.ndarray:
        """The shortlist's order by the number of matches among the strongest keypoints
        (both sides store them strongest first); ties keep VLAD's order."""
        query = desc[:int(self.conf["rerank_keypoints"])]
        counts = [len(mutual_nn_ratio(query, self._rerank_descriptors(self.db_names[int(i)]),
                                      self.conf["ratio"])) for i in shortlist]
        return np.argsort(-np.asarray(counts), kind="stable")

    def _rerank_descriptors(self, db_name: str) -> np.ndarray:
        cache = self._rerank_cache
        if db_name in cache:
            cache[db_name] = cache.pop(db_name)
        else:
            cache[db_name] = self.features[db_name]["descriptors"][
                :int(self.conf["rerank_keypoints"])]
            self._rerank_bytes += cache[db_name].nbytes
            while len(cache) > 1 and self._rerank_bytes > RERANK_CACHE_BYTES:
                self._rerank_bytes -= cache.pop(next(iter(cache))).nbytes
        return cache[db_name].astype(np.float32)

    def __call__(self, query: str) -> tuple[list[Candidate], dict[str, float], str | None]:
        """The query's candidates, its timings, and why it failed (None if it did not): a
        query whose image cannot be read (truncated, corrupt) fails alone, named."""
        timings = {}
        t = time.perf_counter()
        camera = self.dataset.query_camera(query)
        try:
            image = self.dataset.query_image(query)
        except ValueError as err:  # the dataset's error names the file
            logger.warning("query %s failed: %s", query, err)
            return [], {}, str(err)
        image, factors = self.fit_to_database(image)
        kp, desc, _ = self.extractor(image)
        kp = kp / factors  # COLMAP pixels scale with the image's borders
        timings["features"] = time.perf_counter() - t

        t = time.perf_counter()
        global_desc = self.index.vlad(desc)
        top_k = self.conf["top_k"]
        shortlist = max(top_k, self.conf.get("shortlist") or top_k)
        idx, scores = retrieval_mod.top_k(global_desc,
                                          retrieval_mod.chunks(self.retrieval["descriptors"]),
                                          shortlist)
        timings["retrieval"] = time.perf_counter() - t
        if shortlist > top_k:
            t = time.perf_counter()
            keep = self.rerank(desc, idx)[:top_k]
            idx, scores = idx[keep], scores[keep]
            timings["rerank"] = time.perf_counter() - t

        timings["matching"] = timings["pnp"] = 0.0
        candidates = []
        for rank, (i, score) in enumerate(zip(idx, scores, strict=True)):
            db_name = self.db_names[int(i)]
            t = time.perf_counter()
            group = self.features[db_name]
            db_kp, db_xyz = group["keypoints"][()], self.points3d(db_name, group)
            matches = mutual_nn_ratio(desc, group["descriptors"][()].astype(np.float32),
                                      self.conf["ratio"])
            valid = np.isfinite(db_xyz[matches[:, 1]]).all(axis=1)
            corr = matches[valid]
            timings["matching"] += time.perf_counter() - t
            t = time.perf_counter()
            result = estimate_pose(kp[corr[:, 0]], db_xyz[corr[:, 1]], camera,
                                   self.conf["max_error"], seed=self.conf["seed"],
                                   covariance=True)
            timings["pnp"] += time.perf_counter() - t
            inl = corr[result.inlier_mask]
            candidates.append(Candidate(
                query, db_name, rank, float(score), len(matches), len(corr), len(inl),
                result.pose, kp[inl[:, 0]], db_kp[inl[:, 1]], db_xyz[inl[:, 1]],
                result.pose_std))
        return candidates, timings, None


def _localize_batch(dataset: MapDataset, out: Path, conf: dict, queries: list[str]):
    """Localize a batch of queries in one worker (a process of joblib or Dask)."""
    localizer = _Localizer(dataset, Path(out), conf)
    try:
        return [(q, *localizer(q)) for q in queries]
    finally:
        localizer.close()


def _run_batches(dataset: MapDataset, out: Path, conf: dict, todo: list[str], jobs: int,
                 client=None):
    """Yield (query, candidates, timings) as batches finish: serially, with joblib
    processes, or on a Dask cluster. Results do not depend on which (PnP is seeded)."""
    if client is not None:
        from dask.distributed import as_completed

        futures = [client.submit(_localize_batch, dataset, out, conf, b, pure=False)
                   for b in batches(todo, QUERY_BATCH)]
        for future in as_completed(futures):
            yield from future.result()
    elif jobs > 1:
        from joblib import Parallel, delayed

        parallel = Parallel(n_jobs=jobs, backend="loky", return_as="generator_unordered")
        for batch in parallel(delayed(_localize_batch)(dataset, out, conf, b)
                              for b in batches(todo, QUERY_BATCH)):
            yield from batch
    else:
        localizer = _Localizer(dataset, out, conf)
        try:
            for query in todo:
                yield (query, *localizer(query))
        finally:
            localizer.close()


def _resolved(conf: dict) -> dict:
    """The conf with the presets it names spelled out, so a changed preset shows too."""
    return {**conf, "features_params": features_mod.confs[conf["features"]],
            "retrieval_params": retrieval_mod.confs[conf["retrieval"]],
            "triangulation_params": triangulation.confs[conf.get("triangulation", "default")]}


def _check_conf(out: Path, conf: dict) -> None:
    """A run folder holds the candidates of one localizer conf: a rerun with another would
    mix them, so it is refused (the first run records its conf, presets resolved)."""
    path = out / CONF_FILE
    current = json.loads(json.dumps(_resolved(conf)))  # as it reads back from the file
    recorded = (read_json_object(path, "the run's localizer conf", inputs.InputsChanged)
                if path.is_file() else None)
    if recorded is not None and recorded != current:
        changed = sorted(k for k in set(recorded) | set(current)
                         if recorded.get(k) != current.get(k))
        raise inputs.InputsChanged(
            f"{path}: the run's candidates were made with another localizer conf (differs in "
            f"{', '.join(changed) or 'its form'}); use a new output folder")
    if recorded is None:
        write_json(path, current, sort_keys=True)


DATABASE_CACHES = (FEATURES, RETRIEVAL, triangulation.MATCHES, triangulation.TRIANGULATION,
                   JOURNAL, CANDIDATES)  # everything computed from the database


def _computed_from(out: Path, names) -> bool:
    """Whether any cache depends on these database images yet: their features, or anything
    built from the whole database. (An image left out after its extraction failed, before
    the index was built, changes nothing computed.)"""
    if not inputs.is_empty_run(out, DATABASE_CACHES[1:]):
        return True
    with ShardedH5(out / FEATURES) as store:
        return any(n in store for n in names)


def _bind_database(dataset: MapDataset, out: Path, recompute: bool) -> dict | None:
    """Check the run's caches against the database they were computed from (RUN/inputs.json);
    refuse on a change, or with `recompute` drop what depends on the changed images."""
    previous = inputs.read_record(out)
    if previous is None and not inputs.is_empty_run(out, DATABASE_CACHES):
        if not recompute:
            raise inputs.InputsChanged(
                f"{out}: holds caches but no {inputs.RECORD} (made by an older trustloc), so "
                "they cannot be checked against the dataset; use a new output folder, or "
                "--recompute")
        inputs.remove(out / c for c in DATABASE_CACHES)
    database, changes = inputs.database_changes(dataset, previous)
    if previous is not None and changes and _computed_from(out, changes):
        if not recompute:
            raise inputs.InputsChanged(
                f"{out}: the dataset's database changed since this run was made: "
                f"{inputs.describe(changes)}; use a new output folder, or --recompute to "
                "redo what depends on it")
        logger.warning("the database changed (%s): recomputing its features, the index and "
                       "every query", inputs.describe(changes))
        discard(out / FEATURES, changes)
        inputs.remove(out / c for c in DATABASE_CACHES[1:])
    return {"version": inputs.RECORD_VERSION, "database": database,
            "queries": (previous or {}).get("queries", {})}


def _bind_queries(dataset: MapDataset, out: Path, record: dict, queries: list[str],
                  recompute: bool) -> tuple[dict[str, str], list[str]]:
    """Each query's inputs digest, and the queries still to localize: those not in the
    journal, and (with `recompute`) those whose image or camera changed since."""
    records = inputs.query_records(dataset, queries, record)
    digests = {q: inputs.query_digest(r) for q, r in records.items()}
    inputs.write_record(out, {**record, "queries": {**record["queries"], **records}})
    with ShardedH5(out / JOURNAL) as done:
        changed = [q for q in queries if q in done and done[q].attrs.get("inputs") != digests[q]
                   and "error" not in done[q].attrs]
        todo = [q for q in queries if q not in done or q in changed
                or "error" in done[q].attrs]  # a failed query is tried again
    if changed and not recompute:
        raise inputs.InputsChanged(
            f"{out}: query {changed[0]}"
            + (f" (and {len(changed) - 1} more)" if len(changed) > 1 else "")
            + " is not the image localized into this run under that name (its image or "
            "camera changed); use a new output folder, or --recompute")
    return digests, todo


def check_inputs(dataset: MapDataset, out: str | Path, queries: list[str]) -> None:
    """Refuse to read a finished run back (train, evaluate) when its dataset's database or
    queries are no longer what its candidates were computed from."""
    out = Path(out)
    record = inputs.read_record(out)
    if record is None:
        raise inputs.InputsChanged(f"{out}: no {inputs.RECORD}; its candidates cannot be "
                                   "checked against the dataset (rerun `trustloc localize`)")
    _, changes = inputs.database_changes(dataset, record)
    if changes:
        raise inputs.InputsChanged(
            f"{out}: the dataset's database changed since this run was made: "
            f"{inputs.describe(changes)}; rerun `trustloc localize` (with --recompute)")
    records = inputs.query_records(dataset, queries, record)
    with h5py.File(out / CANDIDATES, "r") as h5:
        changed = [q for q in queries if q in h5 and
                   h5[q].attrs.get("inputs") != inputs.query_digest(records[q])]
    if changed:
        raise inputs.InputsChanged(
            f"{out}: query {changed[0]} is not the image its candidates were computed from; "
            "rerun `trustloc localize` (with --recompute)")


def main(dataset: MapDataset, out: str | Path, conf: dict | str = "default",
         top_k: int | None = None, queries: list[str] | None = None, jobs: int = 1, client=None,
         recompute: bool = False, before_work=None) -> Path:
    """Localize every query (or `queries`) of `dataset`; returns the candidates file.

    `jobs` > 1 runs the per-query work in that many processes (joblib); `client`, a
    `dask.distributed.Client`, runs it on a cluster whose workers see the same paths.
    Finished queries are written as they arrive, so an interrupted run loses none. The
    caches are bound to the inputs they were computed from (`inputs`): a changed database
    image or query is refused, or with `recompute` recomputed with what depends on it.
    `before_work`, if given, is called once the inputs are checked, before anything is
    computed (the pipeline removes the previous run's results files there).
    """
    conf = dict(confs[conf] if isinstance(conf, str) else conf)
    if top_k is not None:
        conf["top_k"] = int(top_k)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _check_conf(out, conf)
    record = _bind_database(dataset, out, recompute)
    queries = dataset.query_names() if queries is None else queries
    digests, todo = _bind_queries(dataset, out, record, queries, recompute)
    if before_work is not None:
        before_work()
    extract_database(dataset, out, conf, jobs=jobs)
    if not dataset.has_depth:
        triangulation.main(dataset, out, out / FEATURES, conf.get("triangulation", "default"))
    build_index(dataset, out, conf)
    journal = out / JOURNAL
    clean_temporaries(journal)
    if len(todo) < len(queries):
        logger.info("%d of %d queries already localized", len(queries) - len(todo),
                    len(queries))
    results = _run_batches(dataset, out, conf, todo, jobs, client)
    for query, candidates, timings, error in tqdm(results, total=len(todo), desc="localize",
                                                  unit="query"):
        write_shard(journal, {query: functools.partial(write_query, candidates=candidates,
                                                       timings=timings, inputs=digests[query],
                                                       error=error)})
    merge(journal, out / CANDIDATES)
    return out / CANDIDATES
