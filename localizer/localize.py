"""Localize queries against a database, in hloc's stages: features (`extract_features`) →
retrieval pairs (`pairs_from_retrieval`) → matches (`match_features`) → 2D–3D and one PnP
LO-RANSAC per pair, each pose's projected support beside it (`projection`; this module's
pose stage) → `candidates.h5`.

Each stage is cached in the run folder under a name of the confs it depends on (`stages`),
work already on disk is skipped, and a run folder holds several localizer confs side by
side: `candidates-{conf}.journal/` (one atomic shard per finished query) is merged into
`candidates.h5`, the candidates of the conf last run (`localizer_conf.json` says which); a
conf change reruns only the stages it touches. `inputs.json` binds every cache to the
inputs it was computed from (`inputs`).
The dataset is any `core.dataset.MapDataset` (`pipeline.datasets.Dataset` is one). A
dataset whose `has_depth` is False (no per-pixel 3D, e.g. Cambridge Landmarks) gets the
SfM-map variant: the database keypoints' 3D comes from `triangulation` at the known poses.
"""

from __future__ import annotations

import functools
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import NamedTuple

import h5py
import numpy as np

from core.dataset import MapDataset
from core.jsonfile import read_json_object, write_json
from core.store import ShardedH5, decode_names, discard, merge

from . import (
    extract_features,
    inputs,
    match_features,
    pairs_from_retrieval,
    projection,
    stages,
    triangulation,
)
from . import features as features_mod
from . import retrieval as retrieval_mod
from .candidate import Candidate, write_query
from .matching import MATCHERS
from .pnp import estimate_pose

logger = logging.getLogger("localizer")

# `shortlist`, `rerank_keypoints`: the retrieval's shortlist and its rerank (see
# `pairs_from_retrieval`); `retrieval_features`: the features preset retrieval uses, when not
# `features` (the one matched); `matcher` names one of `matching.MATCHERS` (`mnn-ratio` uses
# `ratio`, as the rerank does).
_VLAD64 = {"features": "sift", "retrieval": "vlad64", "matcher": "mnn-ratio", "ratio": 0.8,
           "max_error": 8.0, "top_k": 10, "shortlist": 100, "rerank_keypoints": 512, "seed": 0,
           "triangulation": "default"}
confs = {
    "default": dict(_VLAD64),
    "vlad64": dict(_VLAD64),  # `default` by the name of its retrieval
    # `default` with PCA-whitened VLAD (256 words), whose first ranking is good enough to
    # rerank 30 images instead of 100 (scripts/bench_retrieval.py). Not the default: on
    # seven unseen buildings the gate of a model trained on it accepted 19 of 140 unmapped
    # queries where `default`'s accepted 7 (docs/results.md)
    "whitened": {"features": "sift", "retrieval": "vlad256-w400", "matcher": "mnn-ratio",
                 "ratio": 0.8, "max_error": 8.0, "top_k": 10, "shortlist": 30,
                 "rerank_keypoints": 512, "seed": 0, "triangulation": "default"},
    "vlad": {"features": "sift", "retrieval": "vlad64", "matcher": "mnn-ratio", "ratio": 0.8,
             "max_error": 8.0, "top_k": 10, "shortlist": None, "rerank_keypoints": None,
             "seed": 0, "triangulation": "default"},
    "fast": {"features": "sift-1k", "retrieval": "vlad64", "matcher": "mnn-ratio",
             "ratio": 0.8, "max_error": 8.0, "top_k": 10, "shortlist": None,
             "rerank_keypoints": None, "seed": 0, "triangulation": "default"},
    # the paper's localizer, classical: dense RootSIFT matched by mutual nearest neighbours
    # without a ratio test (InLoc's dense matching), on `default`'s pairs
    "inloc": {"features": "dense", "retrieval_features": "sift", "retrieval": "vlad64",
              "matcher": "mnn", "ratio": 0.8, "max_error": 8.0, "top_k": 10, "shortlist": 100,
              "rerank_keypoints": 512, "seed": 0, "triangulation": "default"},
}

CANDIDATES = "candidates.h5"
# threads of the pose stage in one process (one a process with --jobs: the processes share
# the cores already)
POSE_THREADS = 2
KEYPOINTS_KEPT = 256  # database images whose keypoints and 3D a pose worker keeps
CONF_FILE = "localizer_conf.json"  # the conf whose candidates candidates.h5 holds
LEGACY = ("features", "retrieval.h5", "candidates.journal", "sfm_matches", "triangulation.h5")


class PoseEstimator:
    """One worker's pose stage: a query's candidates from its pairs' matches. With
    `threads` > 1 the PnPs of a query's pairs run in that many threads (pycolmap's runs
    without the GIL), each from its own seed, so the candidates are the same. (Only the
    PnPs: the projected support in threads took longer and 45 MB more memory.)"""

    def __init__(self, dataset: MapDataset, out: Path, conf: dict, threads: int = 1) -> None:
        self.dataset, self.conf = dataset, conf
        self._pool = ThreadPoolExecutor(threads) if threads > 1 else None
        self.queries = ShardedH5(stages.query_features(out, conf["features"]))
        self.database = ShardedH5(stages.database_features(out, conf["features"]))
        self.retrieval_queries = (
            None if stages.retrieval_features(conf) == conf["features"] else
            ShardedH5(stages.query_features(out, stages.retrieval_features(conf))))
        self.pairs = ShardedH5(stages.pairs_journal(out, conf))
        self.matches = ShardedH5(stages.matches_store(out, conf))
        self.sfm = (None if dataset.has_depth else
                    h5py.File(triangulation.triangulation_file(out, conf["features"]), "r"))
        names = dataset.database_names()
        self.around = projection.DatabasePoses(names, [dataset.database_pose(n) for n in names])
        # a database image's keypoints and their 3D (40 KB an image of 2,048), kept for the
        # images used last: a kept worker (`stages`) meets each image again and again, as a
        # pair and as a neighbour of the projected support
        self._keypoints_3d = functools.lru_cache(maxsize=KEYPOINTS_KEPT)(
            lambda name: (self.database[name]["keypoints"][()], self.points3d(name)))
        self.points = projection.DatabasePoints(
            lambda name: (self._keypoints_3d(name)[1], self.database[name]["descriptors"][()]))

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
        for store in (self.queries, self.database, self.pairs, self.matches,
                      self.retrieval_queries):
            if store is not None:
                store.close()
        if self.sfm is not None:
            self.sfm.close()

    def points3d(self, db_name: str) -> np.ndarray:
        """The database keypoints' 3D: lifted from depth, or triangulated (SfM map)."""
        if self.sfm is None:
            return self.database[db_name]["points3d"][()]
        return self.sfm["points3d"][db_name][()]

    def __call__(self, query: str) -> tuple[list[Candidate], dict[str, float], str | None]:
        """The query's candidates, its timings (of every stage), and why it failed (None if
        it did not): a query whose image cannot be read fails alone, named."""
        features = self.queries[query]
        if "error" in features.attrs:
            return [], {}, str(features.attrs["error"])
        pairs, matched = self.pairs[query], self.matches[query]
        timings = {k[5:]: float(v) for group in (features, pairs, matched)
                   for k, v in group.attrs.items() if k.startswith("time_")}
        if self.retrieval_queries is not None:  # the retrieval's own features, extracted too
            timings["features"] += float(
                self.retrieval_queries[query].attrs.get("time_features", 0.0))
        seen = projection.QueryFeatures(features["keypoints"][()], features["descriptors"][()],
                                        self.dataset.query_camera(query))
        candidates = self.estimate(query, seen, decode_names(pairs["db_names"][()]),
                                   pairs["scores"][()], match_features.read_matches(matched),
                                   timings)
        return candidates, timings, None

    def estimate(self, query: str, seen: projection.QueryFeatures, db_names: list[str],
                 scores: np.ndarray, by_db: dict[str, np.ndarray],
                 timings: dict[str, float]) -> list[Candidate]:
        """A query's candidates from its features, its ranked database images with their
        scores, and its matches with each; adds the time of each step to `timings`."""
        timings.setdefault("matching", 0.0)
        start = time.perf_counter()
        lifted = [self._lifted(rank, db_name, float(scores[rank]), by_db[db_name])
                  for rank, db_name in enumerate(db_names)]
        timings["matching"] += time.perf_counter() - start
        start = time.perf_counter()
        work = functools.partial(self._pnp, seen)
        posed = list(map(work, lifted) if self._pool is None else self._pool.map(work, lifted))
        timings["pnp"] = time.perf_counter() - start
        start = time.perf_counter()
        candidates = [self._candidate(query, seen, pair, result)
                      for pair, result in zip(lifted, posed, strict=True)]
        timings["projection"] = time.perf_counter() - start
        return candidates

    def _lifted(self, rank: int, db_name: str, score: float, matches: np.ndarray) -> _Pair:
        db_kp, db_xyz = self._keypoints_3d(db_name)
        corr = matches[np.isfinite(db_xyz[matches[:, 1]]).all(axis=1)]
        return _Pair(rank, db_name, score, matches, corr, db_kp, db_xyz)

    def _pnp(self, seen: projection.QueryFeatures, pair: _Pair):
        return estimate_pose(seen.keypoints[pair.corr[:, 0]], pair.db_xyz[pair.corr[:, 1]],
                             seen.camera, self.conf["max_error"], seed=self.conf["seed"],
                             covariance=True)

    def _candidate(self, query: str, seen: projection.QueryFeatures, pair: _Pair,
                   result) -> Candidate:
        """One pair's candidate from its PnP, with the pose's projected support."""
        support = (None if result.pose is None else projection.projected_support(
            result.pose, seen,
            *self.points.around(self.around.around(result.pose, pair.db_name))))
        inl = pair.corr[result.inlier_mask]
        return Candidate(query, pair.db_name, pair.rank, pair.score, len(pair.matches),
                         len(pair.corr), len(inl), result.pose, seen.keypoints[inl[:, 0]],
                         pair.db_kp[inl[:, 1]], pair.db_xyz[inl[:, 1]], result.pose_std,
                         support)


class _Pair(NamedTuple):
    """A retrieved database image of a query, matched: its rank and retrieval score, the
    M×2 matches (query keypoint, database keypoint), those whose database keypoint has 3D
    (the 2D–3D correspondences), and the database image's keypoints and their 3D."""

    rank: int
    db_name: str
    score: float
    matches: np.ndarray
    corr: np.ndarray
    db_kp: np.ndarray
    db_xyz: np.ndarray


def estimate_poses(dataset: MapDataset, out: Path, conf: dict, name: str, queries: list[str],
                   digests: dict[str, str], jobs: int = 1, client=None,
                   recompute: bool = False) -> Path:
    """Stage 4: the candidates of every query not yet in the conf's journal, one atomic
    shard per query (an interrupted run loses none); returns the journal."""
    return stages.run_stage(stages.candidates_journal(out, name),
                            stages.stage_params(conf, "candidates"),
                            functools.partial(PoseEstimator, dataset, out, conf,
                                              POSE_THREADS if jobs <= 1 and client is None
                                              else 1), queries,
                            digests, _write_candidates, "localize", jobs, client, recompute)


def _write_candidates(group: h5py.Group, result: tuple, digest: str) -> None:
    candidates, timings, error = result
    write_query(group, candidates, timings, inputs=digest, error=error)


def resolve_conf(conf: dict | str, top_k: int | None) -> tuple[dict, str]:
    """The conf's values and its name (the preset's, `{preset}-top{k}` with another `top_k`,
    or `custom-…`)."""
    conf = dict(confs[conf] if isinstance(conf, str) else conf)
    base = stages.conf_name(conf, confs)
    if top_k is not None and int(top_k) != conf["top_k"]:
        conf["top_k"] = int(top_k)
        if not base.startswith("custom-"):
            return _checked(conf), f"{base}-top{conf['top_k']}"
    return _checked(conf), stages.conf_name(conf, confs)


def _checked(conf: dict) -> dict:
    """The conf, its presets checked to exist."""
    conf.setdefault("matcher", "mnn-ratio")
    tables = (("features", features_mod.confs), ("retrieval", retrieval_mod.confs),
              ("matcher", MATCHERS), ("retrieval_features", {None: None, **features_mod.confs}))
    unknown = [k for k, table in tables if conf.get(k) not in table]
    if unknown:
        raise ValueError(f"unknown {unknown[0]} preset {conf[unknown[0]]!r}")
    return conf


def _write_conf(out: Path, conf: dict, name: str) -> None:
    """RUN/localizer_conf.json: which conf candidates.h5 is of, its parameters spelled out."""
    path = out / CONF_FILE
    if path.is_file():
        old = read_json_object(path, "the run's localizer conf", inputs.InputsChanged).get("name")
        if not isinstance(old, str):
            raise inputs.InputsChanged(f"{path}: not a localizer conf record (no name); use a "
                                       "new output folder")
        if old != name:
            logger.info("the run's localizer conf changes from %s to %s: the stages they "
                        "share are reused", old, name)
    write_json(path, {"name": name, **stages.stage_params(conf, "candidates")}, sort_keys=True)


def _database_caches(out: Path) -> list[Path]:
    """Everything of the run computed from the database, of every conf."""
    patterns = ("features-*-database", "retrieval-*.h5", "pairs-*", "matches-*",
                "candidates-*.journal", "sfm_matches-*", "triangulation-*.h5", CANDIDATES)
    return sorted({p for pattern in patterns for p in Path(out).glob(pattern)})


def _computed_from(out: Path, names) -> bool:
    """Whether any cache depends on these database images yet: their features, or anything
    built from the whole database. (An image left out after its extraction failed, before
    the index was built, changes nothing computed.)"""
    caches = _database_caches(out)
    if any(not p.name.endswith("-database") for p in caches):
        return True
    for folder in caches:
        with ShardedH5(folder) as store:
            if any(n in store for n in names):
                return True
    return False


def _refuse_legacy(out: Path, recompute: bool) -> None:
    """A run folder of the fused localizer (before the stages) cannot be reused."""
    legacy = [out / name for name in LEGACY if (out / name).exists()]
    if not legacy:
        return
    if not recompute:
        raise inputs.InputsChanged(
            f"{out}: made by an older trustloc (one fused localizer stage, {legacy[0].name}); "
            "use a new output folder, or --recompute")
    logger.warning("%s: removing the caches of an older trustloc's localizer", out)
    inputs.remove(legacy)


def _bind_database(dataset: MapDataset, out: Path, recompute: bool) -> dict | None:
    """Check the run's caches against the database they were computed from (RUN/inputs.json);
    refuse on a change, or with `recompute` drop what depends on the changed images."""
    previous = inputs.read_record(out)
    if previous is None and _database_caches(out):
        if not recompute:
            raise inputs.InputsChanged(
                f"{out}: holds caches but no {inputs.RECORD} (made by an older trustloc), so "
                "they cannot be checked against the dataset; use a new output folder, or "
                "--recompute")
        inputs.remove(_database_caches(out))
    database, changes = inputs.database_changes(dataset, previous)
    if previous is not None and changes and _computed_from(out, changes):
        if not recompute:
            raise inputs.InputsChanged(
                f"{out}: the dataset's database changed since this run was made: "
                f"{inputs.describe(changes)}; use a new output folder, or --recompute to "
                "redo what depends on it")
        logger.warning("the database changed (%s): recomputing its features, the index and "
                       "every query", inputs.describe(changes))
        caches = _database_caches(out)
        for folder in caches:
            if folder.name.endswith("-database"):
                discard(folder, changes)
        inputs.remove(p for p in caches if not p.name.endswith("-database"))
    return {"version": inputs.RECORD_VERSION, "database": database,
            "queries": (previous or {}).get("queries", {})}


def _query_stores(out: Path, conf: dict, name: str) -> list[Path]:
    """The per-query stores of a conf, upstream first."""
    used = dict.fromkeys([stages.retrieval_features(conf), conf["features"]])
    return [*(stages.query_features(out, f) for f in used), stages.pairs_journal(out, conf),
            stages.matches_store(out, conf), stages.candidates_journal(out, name)]


def _bind_queries(dataset: MapDataset, out: Path, record: dict, conf: dict, name: str,
                  queries: list[str], recompute: bool) -> tuple[dict[str, str], list[str]]:
    """Each query's inputs digest, and the queries still to localize: those not in the
    conf's journal, failed before, or (with `recompute`) whose image or camera changed since
    any of the conf's stages saw it."""
    digests = _record_queries(dataset, out, record, queries)
    changed = sorted({q for store in _query_stores(out, conf, name)
                      for q in stages.stale_entries(store, digests)})
    if changed and not recompute:
        raise inputs.InputsChanged(
            f"{out}: query {changed[0]}"
            + (f" (and {len(changed) - 1} more)" if len(changed) > 1 else "")
            + " is not the image localized into this run under that name (its image or "
            "camera changed); use a new output folder, or --recompute")
    # bound before `todo` is read: a journal of other parameters (a preset changed) is
    # refused here, or with `recompute` emptied, so that every query is localized again
    # (a journal not made yet is made by the pose stage: none made before the database's
    # features are, whose failure may still leave an image out)
    journal = stages.candidates_journal(out, name)
    if journal.is_dir():
        stages.bind_store(journal, stages.stage_params(conf, "candidates"), recompute)
    todo = stages.to_compute(journal, queries, digests)
    return digests, sorted(set(todo) | set(changed), key=queries.index)


def bind_run(dataset: MapDataset, out: str | Path, recompute: bool = False) -> dict[str, str]:
    """Bind RUN to the dataset (inputs.json) as `main` does, for a stage run alone (the
    stage modules' command lines); returns every query's inputs digest."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _refuse_legacy(out, recompute)
    return _record_queries(dataset, out, _bind_database(dataset, out, recompute),
                           dataset.query_names())


def _record_queries(dataset: MapDataset, out: Path, record: dict,
                    queries: list[str]) -> dict[str, str]:
    """Add the queries' inputs to RUN/inputs.json; returns each one's inputs digest."""
    records = inputs.query_records(dataset, queries, record)
    inputs.write_record(out, {**record, "queries": {**record["queries"], **records}})
    return {q: inputs.query_digest(r) for q, r in records.items()}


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
    conf, name = resolve_conf(conf, top_k)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _refuse_legacy(out, recompute)
    record = _bind_database(dataset, out, recompute)
    queries = dataset.query_names() if queries is None else queries
    digests, todo = _bind_queries(dataset, out, record, conf, name, queries, recompute)
    _write_conf(out, conf, name)
    if before_work is not None:
        before_work()
    used = list(dict.fromkeys([stages.retrieval_features(conf), conf["features"]]))
    for features in used:
        extract_features.extract_database(dataset, out, features, jobs, recompute)
    if not dataset.has_depth:
        triangulation.main(dataset, out, conf["features"], conf.get("triangulation", "default"))
    pairs_from_retrieval.build_index(dataset, out, conf)
    if len(todo) < len(queries):
        logger.info("%d of %d queries already localized", len(queries) - len(todo),
                    len(queries))
    for features in used:
        extract_features.extract_queries(dataset, out, features, todo, digests, jobs, client,
                                         recompute)
    pairs_from_retrieval.main(dataset, out, conf, todo, digests, jobs, client, recompute)
    match_features.main(out, conf, todo, digests, jobs, client, recompute)
    journal = estimate_poses(dataset, out, conf, name, todo, digests, jobs, client, recompute)
    merge(journal, out / CANDIDATES)
    return out / CANDIDATES


if __name__ == "__main__":  # every stage in turn; the package's copy, so workers find it
    from localizer import localize as stage

    args = stages.stage_cli(__doc__, None, confs, "default")
    print(stage.main(args.dataset, args.out, args.conf, jobs=args.jobs,
                     recompute=args.recompute))
