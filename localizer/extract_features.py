"""Stage 1, local features of the database and the query images, as hloc's
`extract_features`: one crash-safe store per image set, keyed by image name and named by the
features preset (`stages`), work already on disk skipped.

The database store also holds each keypoint's 3D point, lifted from the image's depth (NaN
for an SfM map, whose 3D comes from `triangulation`). A query much larger than the database
images is downscaled to their size for extraction; its keypoints are stored in the query's
own pixels.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import h5py
import numpy as np
from tqdm import tqdm

from core.dataset import MapDataset
from core.store import ShardedH5, clean_temporaries, write_shard

from . import features as features_mod
from . import inputs, stages
from .lifting import lift_keypoints

logger = logging.getLogger("localizer")

confs = features_mod.confs
DOWNSCALE_ABOVE = 1.5  # a query whose longer side exceeds this × the database's is downscaled
DATABASE_SHARD = 16
# Database images extracted at once in one process (without --jobs): OpenCV's SIFT runs
# without the GIL and on one core, so on 2 cores two threads index the demo building's 420
# images in 30–35 s instead of 55 s (the same store); each thread has its own extractor,
# and the shards are written in the images' order. The peak memory of indexing stays as it
# was: the threads' freed heaps are given back before the retrieval index is built.
FEATURE_THREADS = 2


def database_max_side(dataset: MapDataset, names: list[str] | None = None) -> int:
    """The longer side of the largest database image, in pixels."""
    names = dataset.database_names() if names is None else names
    return max(max(c.width, c.height) for c in map(dataset.database_camera, names))


def fit_to_database(image: np.ndarray, max_side: int) -> tuple[np.ndarray, np.ndarray]:
    """A query much larger than the database images (a 6000×4000 photo against 1600 px
    cutouts) downscaled to their size, as matching at a resolution the database lacks only
    costs time and memory; returns the image and the (x, y) factors that map its keypoints
    back to the query's own pixels."""
    h, w = image.shape[:2]
    if max(h, w) <= DOWNSCALE_ABOVE * max_side:
        return image, np.ones(2, np.float32)
    factor = max_side / max(h, w)
    size = (max(1, round(w * factor)), max(1, round(h * factor)))
    small = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    return small, np.array([size[0] / w, size[1] / h], np.float32)


def _write_features(group: h5py.Group, kp, desc, xyz=None, attrs=None) -> None:
    group.create_dataset("keypoints", data=kp)
    group.create_dataset("descriptors", data=desc)
    if xyz is not None:
        group.create_dataset("points3d", data=xyz.astype(np.float32))
    group.attrs.update(attrs or {})


class DatabaseExtractor:
    """One worker's database extraction: an image's (keypoints, descriptors, 3D points)."""

    def __init__(self, dataset: MapDataset, conf: str) -> None:
        self.dataset = dataset
        self.extractor = features_mod.make_extractor(conf)

    def __call__(self, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        try:
            image = self.dataset.database_image(name)
        except ValueError as err:  # the dataset's error names the file
            raise type(err)(f"{err}; a damaged database image can be left out with "
                            f"--exclude-database {name}") from None
        kp, desc, _ = self.extractor(image)
        xyz = (lift_keypoints(kp, self.dataset.database_points(name)) if self.dataset.has_depth
               else np.full((len(kp), 3), np.nan))  # filled by triangulation
        return kp, desc, xyz

    def close(self) -> None:
        pass


def _in_shards(results: Iterator[tuple], size: int) -> Iterator[list[tuple]]:
    """(name, result) pairs as lists of (name, *result), `size` at a time."""
    shard = []
    for name, result in results:
        shard.append((name, *result))
        if len(shard) == size:
            yield shard
            shard = []
    if shard:
        yield shard


def extract_database(dataset: MapDataset, out: Path, conf: str = "sift", jobs: int = 1,
                     recompute: bool = False) -> Path:
    """Features and 3D points of every database image not yet in the store, in atomic
    shards of 16 images (a kill loses at most the shards being computed); descriptors are
    stored as float16. Extracted in max(`jobs`, FEATURE_THREADS) threads of this process
    (OpenCV's SIFT runs without the GIL), which writes: on 2 cores two threads indexed the
    demo building at 14.2 images a second, two processes (`--jobs 2`, as before) at 10.5."""
    folder = stages.database_features(out, conf)
    stages.bind_store(folder, {"features": conf, "params": confs[conf],
                               "depth": dataset.has_depth}, recompute)
    clean_temporaries(folder)
    with ShardedH5(folder) as store:
        todo = [n for n in dataset.database_names() if n not in store]
    if not todo:
        return folder
    results = _in_shards(stages.run_batches(
        functools.partial(DatabaseExtractor, dataset, conf), todo,
        threads=max(jobs, FEATURE_THREADS)), DATABASE_SHARD)
    # closed here, not whenever an exception's traceback lets go of it: a signal or an error
    # leaves the stage with its threads ended
    with contextlib.closing(results), \
            tqdm(total=len(todo), desc="database features", unit="img") as bar:
        for batch in results:
            write_shard(folder, {name: functools.partial(
                _write_features, kp=kp, desc=desc.astype(np.float16), xyz=xyz)
                for name, kp, desc, xyz in batch})
            bar.update(len(batch))
    return folder


class QueryExtractor:
    """One worker's query extraction: (keypoints, descriptors, seconds, error)."""

    def __init__(self, dataset: MapDataset, conf: str, max_side: int) -> None:
        self.dataset, self.max_side = dataset, max_side
        self.extractor = features_mod.make_extractor(conf)

    def __call__(self, query: str) -> tuple:
        start = time.perf_counter()
        try:
            image = self.dataset.query_image(query)
        except ValueError as err:  # the dataset's error names the file
            logger.warning("query %s failed: %s", query, err)
            return None, None, 0.0, str(err)
        kp, desc = self.features_of(image)
        return kp, desc, time.perf_counter() - start, None

    def features_of(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A query image's (keypoints N×2 in its own COLMAP pixels, descriptors N×D)."""
        image, factors = fit_to_database(image, self.max_side)
        kp, desc, _ = self.extractor(image)
        return kp / factors, desc  # COLMAP pixels scale with the image's borders

    def close(self) -> None:
        pass


def _write_query(group: h5py.Group, result: tuple, digest: str) -> None:
    kp, desc, seconds, error = result
    group.attrs.update({"inputs": digest, "time_features": seconds})
    if error is not None:
        group.attrs["error"] = error
    else:
        _write_features(group, kp, desc)


def extract_queries(dataset: MapDataset, out: Path, conf: str = "sift",
                    queries: list[str] | None = None, digests: dict[str, str] | None = None,
                    jobs: int = 1, client=None, recompute: bool = False) -> Path:
    """Features of the queries not yet in the store (or failed before, or whose inputs
    digest changed), one atomic shard per query; descriptors are kept as float32, the
    precision they are matched at. A query whose image cannot be read is stored as failed
    (tried again on the next run). With `jobs` > 1, extracted in that many threads of this
    process (OpenCV's SIFT runs without the GIL), as the database is: the demo's 200 queries
    in 11.1 s with two threads, 19.6 s with two processes, 14.3 s one at a time (which stays
    the way without --jobs: each query's time is then its own, not shared with another's,
    and one image is held at once, 206 against 292 MB)."""
    queries = dataset.query_names() if queries is None else queries
    digests = digests if digests is not None else query_digests(dataset, queries)
    max_side = database_max_side(dataset)
    sides = {q: max(dataset.query_camera(q).width, dataset.query_camera(q).height)
             for q in queries}
    larger = [q for q in queries if sides[q] > DOWNSCALE_ABOVE * max_side]
    if larger:
        logger.info("%d queries over %.1f× the database images' %d px are downscaled to it for "
                    "features; poses are in the queries' own pixels", len(larger),
                    DOWNSCALE_ABOVE, max_side)
    params = {"features": conf, "params": confs[conf], "max_side": max_side,
              "downscale_above": DOWNSCALE_ABOVE}
    return stages.run_stage(stages.query_features(out, conf), params,
                            functools.partial(QueryExtractor, dataset, conf, max_side), queries,
                            digests, _write_query, "query features", jobs, client, recompute,
                            threaded=True)


def query_digests(dataset: MapDataset, queries: list[str]) -> dict[str, str]:
    """Each query's inputs digest (camera and image content), as the run records it."""
    records = inputs.query_records(dataset, queries, None)
    return {q: inputs.query_digest(r) for q, r in records.items()}


def main(dataset: MapDataset, out: str | Path, conf: str = "sift", which: str = "database",
         queries: list[str] | None = None, jobs: int = 1, recompute: bool = False) -> Path:
    """Extract the features of the database (`which="database"`), of the queries
    (`"queries"`, or only `queries`) or of both (`"all"`) into RUN's stores of preset `conf`;
    returns the (last) store's folder."""
    if which == "all":
        extract_database(dataset, Path(out), conf, jobs, recompute)
        which = "queries"
    if which == "database":
        return extract_database(dataset, Path(out), conf, jobs, recompute)
    if which == "queries":
        return extract_queries(dataset, Path(out), conf, queries, jobs=jobs,
                               recompute=recompute)
    raise ValueError(f"which must be 'database', 'queries' or 'all', not {which!r}")


if __name__ == "__main__":  # the package's copy of this module, so workers can find it
    from localizer import extract_features as stage
    from localizer.localize import bind_run

    args = stages.stage_cli(__doc__, None, confs, "sift")
    bind_run(args.dataset, args.out, args.recompute)
    print(stage.main(args.dataset, args.out, args.conf, "all", jobs=args.jobs,
                     recompute=args.recompute))
