"""The pose-verification stage: the DensePV score of every candidate with a pose, cached in
RUN/pv.h5 keyed by query name (a rerun skips finished queries; a cached score is used only
for the same candidates and PV conf).

The dense model is the dataset's mesh (`dataset.dense_model`: synthetic GLB, 7-Scenes TSDF
PLY), rendered with one pyrender renderer for the whole run, or, for a dataset that
`has_scans` (InLoc: `scan_for(db_name) -> (scan file, 4×4 alignment)`), the laser scan each
candidate's database image was cut from, projected with a z-buffer as InLoc does.

The `colour` conf verifies without a dense model: the colour agreement of the candidate's
database RGB-D with the query (`colour.py`), for datasets with database depth.

With `images` (every query, or the queries named), DensePV's render and error map of each
candidate verified are kept in pv.h5 too, encoded as the inspection site writes them
(`read_images`), so that `trustloc inspect --pv` shows them without rendering again (~20 KB
a candidate at the default conf)."""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import multiprocessing
import multiprocessing.util
import time
from collections.abc import Collection, Iterator
from pathlib import Path

import cv2
import h5py
import numpy as np
from tqdm import tqdm

from core.dataset import MapDataset
from core.images import encode
from core.processes import unordered_in_processes

from . import colour
from .densepv import DensePV
from .densepv import confs as dense_confs
from .model import DenseModelError, load_mesh
from .pointcloud import PointCloudRenderer, read_ptx_mat
from .render import Renderer

logger = logging.getLogger("verification")

PV_FILE = "pv.h5"
PV_JOURNAL = "pv.journal"
IMAGE_SUFFIX = {"render": ".jpg", "pv_error": ".png"}  # DensePV's images of a candidate
BLANK = np.zeros((8, 8, 3), np.uint8)  # where there is nothing to show
confs = {**dense_confs, **colour.confs}  # every PV conf, DensePV's and the colour check's


def check_dense_model(dataset: MapDataset) -> Path:
    """The dataset's dense model, or a clear error before any work starts."""
    path = dataset.dense_model
    if path is None and dataset.has_scans:
        raise DenseModelError(
            f"{dataset.root}: the scans for pose verification are missing; InLoc ships them "
            "as database/scans/<FLOOR>/<bldg>_scan_<scan>.ptx.mat")
    if path is None:
        raise DenseModelError(
            f"{dataset.root}: this dataset has no dense model, so --pv cannot run; "
            "synthetic buildings ship model/mesh.glb")
    return Path(path)


def load_dense_model(dataset: MapDataset, conf: str = "default") -> Path | None:
    """Check the dense model `conf` verifies with can be used before any work: a mesh is
    loaded whole (a corrupt GLB is refused now, not after every query was localized); scans
    are checked per cutout when rendered; the colour check needs the database's depth."""
    if conf in colour.confs:
        if not dataset.has_depth:
            raise DenseModelError(f"{dataset.root}: --pv-conf {conf} needs the database "
                                  "images' depth, which this dataset has not")
        return None
    path = check_dense_model(dataset)
    if not dataset.has_scans:
        load_mesh(path)
    return path


def candidates_key(candidates, conf: str) -> str:
    """A digest of what a query's PV scores are computed from: the PV conf and each
    candidate's database image, rank and pose. A cached score with another key is stale."""
    parts = [conf] + [[c.db_name, c.rank, None if c.pose is None else
                       [*map(float, c.pose.qvec), *map(float, c.pose.t)]] for c in candidates]
    return hashlib.sha256(json.dumps(parts).encode()).hexdigest()[:20]


class MeshModel:
    """One renderer of the dataset's mesh for every candidate."""

    def __init__(self, path: Path, platform: str | None = None) -> None:
        self.renderer = Renderer(load_mesh(path), platform=platform)

    def renderer_for(self, db_name: str) -> Renderer:
        return self.renderer

    def render_order(self, candidates: list) -> list[int]:
        return list(range(len(candidates)))

    def close(self) -> None:
        self.renderer.close()


# InLoc's scans are tens of millions of points (15 bytes each here): a few fit in 2 GiB
SCAN_CACHE_BYTES = 2 << 30


class ScanModel:
    """The scan each candidate's database image came from (InLoc). The most recently used
    scans stay in memory up to `max_bytes` (at least one), and a query's candidates are
    rendered grouped by scan, so each scan is read once per query at most (a read is ~50 ms
    even for the tests' small scans)."""

    def __init__(self, dataset: MapDataset, max_bytes: int = SCAN_CACHE_BYTES) -> None:
        self.dataset, self.max_bytes = dataset, max_bytes
        self._loaded: dict[Path, PointCloudRenderer] = {}

    def renderer_for(self, db_name: str) -> PointCloudRenderer:
        path, p_after = self.dataset.scan_for(db_name)
        if path not in self._loaded:
            self._loaded[path] = PointCloudRenderer(*read_ptx_mat(path, p_after))
        self._loaded[path] = self._loaded.pop(path)  # most recently used last
        while len(self._loaded) > 1 and self.loaded_bytes() > self.max_bytes:
            self._loaded.pop(next(iter(self._loaded)))
        return self._loaded[path]

    def loaded_bytes(self) -> int:
        return sum(r.points.nbytes + r.colors.nbytes for r in self._loaded.values())

    def render_order(self, candidates: list) -> list[int]:
        """Candidate indices grouped by scan (in order of first appearance)."""
        scans = [str(self.dataset.scan_for(c.db_name)[0]) for c in candidates]
        first = {scan: i for i, scan in reversed(list(enumerate(scans)))}
        return sorted(range(len(candidates)), key=lambda i: (first[scans[i]], i))

    def close(self) -> None:
        self._loaded = {}


def _renderer(model, candidate):
    """The renderer of a candidate's dense model; none is loaded for a candidate without pose
    (its score is 0 without rendering)."""
    return model.renderer_for(candidate.db_name) if candidate.pose is not None else None


def _score_query(pv: DensePV, model, dataset: MapDataset, query: str, cands: list,
                 plan=None) -> tuple[list[int], list]:
    """The ranks verified and their PV results: every candidate's, or with `plan` (a
    `confidence.cascade.SequentialPlan` of `cands` in its order) those it verifies in turn.
    The query's image is not even read when there are none, as for a query the PV cascade
    skips."""
    if not cands:
        return [], []
    if plan is not None:
        return _score_in_turn(pv, model, dataset, query, cands, plan)
    order = model.render_order(cands)
    scored = pv.score_all(dataset.query_image(query), dataset.query_camera(query),
                          ((cands[i].pose, _renderer(model, cands[i])) for i in order))
    results = [None] * len(cands)
    for i, result in zip(order, scored, strict=True):
        results[i] = result
    return [c.rank for c in cands], results


def _score_in_turn(pv, model, dataset: MapDataset, query: str, cands: list, plan
                   ) -> tuple[list[int], list]:
    score = pv.scorer(dataset.query_image(query), dataset.query_camera(query))
    results = {}

    def verify(i: int) -> float:
        results[i] = score(cands[i].pose, _renderer(model, cands[i]))
        return results[i].score

    verified = plan.verify(verify)
    return [cands[i].rank for i in verified], [results[i] for i in verified]


def open_dense_model(dataset: MapDataset, platform: str | None = None):
    path = check_dense_model(dataset)
    if dataset.has_scans:
        return ScanModel(dataset)
    return MeshModel(path, platform)


def _write_scores(group, results, ranks, seconds, key, cascade, image_keys) -> None:
    """A query's scores; and where `results` carry images, each candidate's under images/RANK
    with the digest of the candidate they show (`image_keys`: rank → digest)."""
    group.attrs["key"] = key
    group.attrs["cascade"] = cascade  # scores of the candidates the cascade chose only
    group.create_dataset("score", data=np.asarray([r[0] for r in results], np.float64))
    group.create_dataset("valid_fraction", data=np.asarray([r[1] for r in results], np.float64))
    group.create_dataset("rank", data=np.asarray(ranks, np.int64))
    group.attrs["time_pv"] = seconds
    for rank, (_, _, images) in zip(ranks, results, strict=True):
        if images is not None:
            held = group.create_group(f"images/{rank}")
            held.attrs["candidate"] = image_keys[rank]
            for role, data in images.items():
                held.create_dataset(role, data=np.frombuffer(data, np.uint8))


def read_images(path: str | Path, query: str, candidates, conf: str
                ) -> dict[int, dict[str, bytes]]:
    """rank → {role: the file's bytes} of the query's `candidates` whose DensePV images
    pv.h5 holds for that very candidate (database image, rank, pose) and conf; {} where it
    holds none."""
    path = Path(path)
    if not path.is_file():
        return {}
    found = {}
    with h5py.File(path, "r") as h5:
        held = h5.get(f"{query}/images") or {}
        for c in candidates:
            kept = held.get(str(c.rank))
            if (kept is not None and kept.attrs.get("candidate") == candidates_key([c], conf)
                    and all(role in kept for role in IMAGE_SUFFIX)):
                found[c.rank] = {role: kept[role][()].tobytes() for role in IMAGE_SUFFIX}
    return found


def result_images(result) -> dict[str, np.ndarray]:
    """DensePV's images of a candidate's `PVResult`: the view rendered at its pose (RGB, at
    PV's resolution) and the error map (the inferno colour map of the descriptor distances,
    black where invalid, at the descriptor grid's resolution)."""
    color = BLANK if result.rendered is None else np.asarray(result.rendered, np.uint8)
    if result.error_map is None:
        return {"render": color, "pv_error": BLANK}
    error = result.error_map
    scaled = np.nan_to_num(error / max(float(np.nanmax(error)), 1e-9), nan=0.0)
    heat = cv2.applyColorMap((255 * scaled).astype(np.uint8), cv2.COLORMAP_INFERNO)
    heat[np.isnan(error)] = 0
    return {"render": color, "pv_error": cv2.cvtColor(heat, cv2.COLOR_BGR2RGB)}


def encoded_images(result) -> dict[str, bytes]:
    """`result_images` encoded as their files (`IMAGE_SUFFIX`)."""
    return {role: encode(image, IMAGE_SUFFIX[role])
            for role, image in result_images(result).items()}


class _Scorer:
    """The dense model opened once (it costs seconds, a query a few hundred milliseconds) and
    a (query, candidates, plan, keep images) → (query, ranks verified, their (score, valid
    fraction, encoded images or None), seconds) callable on it. Only these are handed on: a
    worker sent each render and error map as arrays (2.7 MB a query of 10 at the default
    conf), which nobody read; for a query whose images are kept (DensePV's), their JPEG and
    PNG (~0.2 MB)."""

    def __init__(self, dataset: MapDataset, conf: str, platform: str | None) -> None:
        self.dataset = dataset
        self.dense = conf not in colour.confs
        if conf in colour.confs:
            self.pv, self.model = colour.make_check(dataset, **colour.confs[conf])
        else:
            self.pv, self.model = DensePV(**confs[conf]), open_dense_model(dataset, platform)

    def __call__(self, item: tuple[str, list, object, bool]
                 ) -> tuple[str, list[int], list, float]:
        query, cands, plan, images = item
        start = time.perf_counter()
        ranks, results = _score_query(self.pv, self.model, self.dataset, query, cands, plan)
        scores = [(float(r.score), float(r.valid_fraction),
                   encoded_images(r) if images and self.dense else None) for r in results]
        return query, ranks, scores, time.perf_counter() - start

    def close(self) -> None:
        self.model.close()


# A PV worker process's scorer, made once by its pool's initializer (`_open_worker`).
_WORKER: dict = {}


def _open_worker(dataset: MapDataset, conf: str, platform: str | None) -> None:
    scorer = _WORKER["scorer"] = _Scorer(dataset, conf, platform)
    # the GL context is closed at the worker's exit, before the interpreter's shutdown (where
    # PyOpenGL can no longer import what deleting it needs, and says so on stderr)
    multiprocessing.util.Finalize(scorer, scorer.close, exitpriority=10)


def _score_in_worker(item: tuple[str, list, object, bool]
                     ) -> tuple[str, list[int], list, float]:
    return _WORKER["scorer"](item)


def _scored(dataset: MapDataset, candidates: dict, todo: list[str], conf: str,
            platform: str | None, jobs: int, plans: dict, images: set[str]
            ) -> Iterator[tuple[str, list[int], list, float]]:
    """(query, the ranks verified, their (PV score, valid fraction, images), seconds) as each
    query is scored: here, or in `jobs` spawned processes that open the dense model once each
    (a GL context is not shared across a fork); the scores do not depend on which. The
    images of the queries in `images` are kept."""
    items = [(q, candidates[q], plans.get(q), q in images) for q in todo]
    if jobs > 1 and len(todo) > 1:  # a worker that dies fails the stage (`core.processes`)
        yield from unordered_in_processes(
            _score_in_worker, items, min(jobs, len(todo)), _open_worker,
            (dataset, conf, platform),
            "pose verification", "the queries verified are kept: rerun to resume, with fewer "
            "--jobs if memory ran out")
        return
    scorer = _Scorer(dataset, conf, platform)
    try:
        for item in items:
            yield scorer(item)
    finally:
        scorer.close()


def main(dataset: MapDataset, candidates: dict, out: str | Path, conf: str = "default",
         platform: str | None = None, cascade: bool = False, jobs: int = 1,
         plans: dict | None = None, images: bool | Collection[str] = False) -> Path:
    """Score `candidates` ({query: [Candidate]}) into out/pv.h5; returns its path. With
    `cascade`, `candidates` are those the PV cascade chose (some of each query's, or none),
    and pv.h5 says so: `read_scores` gives them only to a caller that asks for partial
    scores. `plans` ({query: `confidence.cascade.SequentialPlan`}, a cascade's) verify each
    query's candidates (in the plan's order) in turn, as far as its plan goes.
    `jobs` > 1 scores queries in that many processes. `images`: keep DensePV's images of
    the queries scored now (`read_images`), of all (True) or of those named (a query
    already scored is not scored again for them).

    Each finished query is journalled in an atomic shard (out/pv.journal), so an interrupted
    run loses no finished query; pv.h5 is merged from the journal at the end.
    """
    from core.store import ShardedH5, clean_temporaries, merge, write_shard

    if conf not in confs:
        raise ValueError(f"unknown PV conf {conf!r}; choose one of {', '.join(confs)}")
    out = Path(out)
    journal = out / PV_JOURNAL
    clean_temporaries(journal)
    plans = plans or {}
    keys = {q: candidates_key(candidates[q], conf + ("+cascade" if cascade else "")
                              + (json.dumps(plans[q].digest()) if q in plans else ""))
            for q in candidates}
    with ShardedH5(journal) as done:
        todo = [q for q in sorted(candidates) if q not in done or
                done[q].attrs.get("key") != keys[q]]
    if todo:
        keep = set(candidates) if images is True else set(images or ())
        scored = _scored(dataset, candidates, todo, conf, platform, jobs, plans, keep)
        for query, ranks, results, seconds in tqdm(scored, total=len(todo),
                                                   desc="pose verification", unit="query"):
            image_keys = ({c.rank: candidates_key([c], conf) for c in candidates[query]}
                          if query in keep else {})
            write_shard(journal, {query: functools.partial(
                _write_scores, results=results, ranks=ranks, seconds=seconds,
                key=keys[query], cascade=cascade, image_keys=image_keys)})
    merge(journal, out / PV_FILE)
    return out / PV_FILE


def read_scores(path: str | Path, queries, partial: bool = False
                ) -> tuple[dict[str, dict[int, float]], dict[str, float]] | None:
    """Per query, rank → PV score, and the seconds PV took; None if a query is missing, or
    if the scores are a PV cascade's (some candidates only) and `partial` is not asked for:
    a model must not learn a score of 0 for the candidates the cascade did not verify."""
    with h5py.File(path, "r") as h5:
        if not all(q in h5 for q in queries):
            return None
        if not partial and any(h5[q].attrs.get("cascade", False) for q in queries):
            logger.warning("%s: the scores of a PV cascade (some candidates only) are not "
                           "used as a feature; localize with --pv for every candidate's", path)
            return None
        scores = {q: dict(zip(h5[q]["rank"][()].tolist(), h5[q]["score"][()].tolist(),
                              strict=True)) for q in queries}
        return scores, {q: float(h5[q].attrs["time_pv"]) for q in queries}
