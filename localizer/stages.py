"""What the localizer's stages share: the run folder's file names, the binding of each cache
to the conf it was computed with, per-query shards, and running per-query work in batches.

Each stage's output is named by the confs it depends on, so a run folder holds several
localizer confs side by side and a conf change reruns only the stages it touches:

    features-{features}-database/   keypoints, descriptors, 3D points of the database images
    features-{features}-queries/    keypoints (query pixels) and descriptors of the queries
    retrieval-{features}-{retrieval}.h5      the global index of the database
    pairs-{pairs}.txt               `query db` per line, each query's candidates ranked
    pairs-{pairs}.journal/          per query: the ranked database images and their scores
    matches-{pairs}-{features}-{matcher}/   per query and pair: the matched keypoints
    candidates-{conf}.journal/      per query: the candidates (merged into candidates.h5)

where {pairs} is `{retrieval features}-{retrieval}-top{k}` (with `-rerank{S}x{K}r{R}` for a
shortlist of S reranked on K keypoints at ratio R), {matcher} the matcher and its ratio
(`mnn-ratio0.8`, `mnn`), and {conf} the localizer conf's name (a preset's, `default-top5`
with another `top_k`, `custom-{digest}` for a conf of one's own). Every store folder holds
`conf.json`, the parameters it was computed with (presets spelled out): a store made with
other parameters under the same name is refused, or removed with `recompute`. Every
per-query entry carries the digest of the query's inputs (`inputs` attribute).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import hashlib
import itertools
import json
import logging
import os
import pickle
import threading
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from tqdm import tqdm

from core import heap
from core.jsonfile import read_json_object, write_json
from core.store import ShardedH5, batches, clean_temporaries, discard, write_shard

from . import inputs

logger = logging.getLogger("localizer")

STAGE_CONF = "conf.json"
# Queries per task of a worker (joblib, Dask): small enough to balance 2–16 workers over a
# few hundred queries, large enough that opening the stores is paid once per batch.
QUERY_BATCH = 4


def database_features(out: Path, features: str) -> Path:
    return Path(out) / f"features-{features}-database"


def query_features(out: Path, features: str) -> Path:
    return Path(out) / f"features-{features}-queries"


def retrieval_features(conf: dict) -> str:
    """The features preset retrieval and its rerank use: the conf's `retrieval_features`
    (the `inloc` conf matches dense features on sparse SIFT's pairs), else its `features`."""
    return conf.get("retrieval_features") or conf["features"]


def index_file(out: Path, conf: dict) -> Path:
    return Path(out) / f"retrieval-{retrieval_features(conf)}-{conf['retrieval']}.h5"


def pairs_name(conf: dict) -> str:
    name = f"{retrieval_features(conf)}-{conf['retrieval']}-top{conf['top_k']}"
    if shortlist_size(conf) > conf["top_k"]:
        name += f"-rerank{conf['shortlist']}x{conf['rerank_keypoints']}r{conf['ratio']}"
    return name


def shortlist_size(conf: dict) -> int:
    return max(int(conf["top_k"]), int(conf.get("shortlist") or conf["top_k"]))


def pairs_journal(out: Path, conf: dict) -> Path:
    return Path(out) / f"pairs-{pairs_name(conf)}.journal"


def pairs_file(out: Path, conf: dict) -> Path:
    return Path(out) / f"pairs-{pairs_name(conf)}.txt"


def matches_store(out: Path, conf: dict) -> Path:
    return Path(out) / f"matches-{pairs_name(conf)}-{conf['features']}-{matcher_name(conf)}"


def matcher_name(conf: dict) -> str:
    return conf["matcher"] + (f"{conf['ratio']}" if conf["matcher"] == "mnn-ratio" else "")


def candidates_journal(out: Path, conf_name: str) -> Path:
    return Path(out) / f"candidates-{conf_name}.journal"


def conf_name(conf: dict, presets: dict[str, dict]) -> str:
    """The preset's name when `conf` is one, else `custom-` and a digest of its values."""
    for name, preset in presets.items():
        if preset == conf:
            return name
    text = json.dumps(conf, sort_keys=True, default=str)
    return "custom-" + hashlib.sha256(text.encode()).hexdigest()[:8]


def stage_params(conf: dict, stage: str) -> dict:
    """What a stage's output depends on, its upstream stages' parameters included (presets
    spelled out, so a changed preset shows too)."""
    from . import features, projection, retrieval, triangulation

    used = retrieval_features(conf)
    params = {"retrieval_features": used, "retrieval_features_params": features.confs[used]}
    params |= {k: conf.get(k) for k in ("retrieval", "top_k", "shortlist", "rerank_keypoints")}
    params |= {"retrieval_params": retrieval.confs[conf["retrieval"]],
               "rerank_ratio": conf.get("ratio")}
    if stage == "pairs":
        return params
    params |= {"features": conf["features"], "features_params": features.confs[conf["features"]],
               "matcher": conf["matcher"], "ratio": conf.get("ratio")}
    if stage == "matches":
        return params
    tri = conf.get("triangulation", "default")
    return params | {"max_error": conf["max_error"], "seed": conf["seed"],
                     "triangulation": tri, "triangulation_params": triangulation.confs[tri],
                     "projection": projection.CONF}


def bind_store(folder: Path, params: dict, recompute: bool) -> None:
    """Record the parameters a store folder is computed with, or check them against the
    record: a store of the same name made with other parameters (a preset changed) is
    refused, or with `recompute` removed."""
    folder = Path(folder)
    path = folder / STAGE_CONF
    current = json.loads(json.dumps(params, sort_keys=True, default=str))
    if path.is_file():
        recorded = read_json_object(path, "a stage's conf", inputs.InputsChanged)
        if recorded == current:
            return
        if not recompute:
            changed = sorted(k for k in set(recorded) | set(current)
                             if recorded.get(k) != current.get(k))
            raise inputs.InputsChanged(
                f"{folder}: computed with other parameters (differs in "
                f"{', '.join(changed) or 'its form'}); use a new output folder, or --recompute")
        logger.warning("%s was computed with other parameters: recomputing it", folder.name)
        inputs.remove([folder])
    elif folder.is_dir() and any(folder.glob("shard-*.h5")):
        if not recompute:
            raise inputs.InputsChanged(f"{folder}: holds entries but no {STAGE_CONF}; use a "
                                       "new output folder, or --recompute")
        inputs.remove([folder])
    folder.mkdir(parents=True, exist_ok=True)
    write_json(path, current, sort_keys=True)


def stale_entries(folder: Path, digests: dict[str, str]) -> list[str]:
    """The queries a store holds with other inputs than `digests` says (failed ones aside)."""
    with ShardedH5(folder) as store:
        held = {q: store.inputs(q) for q in digests if q in store}
    return [q for q, (inputs, failed) in held.items() if not failed and inputs != digests[q]]


def to_compute(folder: Path, queries: Iterable[str], digests: dict[str, str]) -> list[str]:
    """The queries a store lacks, holds with other inputs, or holds as failed (tried again)."""
    queries = list(queries)
    with ShardedH5(folder) as store:
        held = {q: store.inputs(q) for q in queries if q in store}
    return [q for q in queries if q not in held or held[q][1] or held[q][0] != digests.get(q)]


def extracted_queries(out: Path, features: str) -> dict[str, str]:
    """The queries of a query features store and their inputs digests: what a later stage
    run alone (its CLI) works on (read with the store's names, no shard opened for them)."""
    with ShardedH5(query_features(out, features)) as store:
        return {q: str(store.inputs(q)[0] or "") for q in store.names()}


def stage_cli(doc: str, argv: list[str] | None, presets: dict, default: str,
              dataset: bool = True) -> argparse.Namespace:
    """The command line of a stage module run alone (`python -m localizer.<stage>`):
    [DATASET] --out RUN [--conf PRESET] [--jobs N] [--recompute]."""
    parser = argparse.ArgumentParser(description=doc,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    if dataset:
        parser.add_argument("dataset", type=Path, help="the dataset folder (any format)")
    parser.add_argument("--out", type=Path, required=True, metavar="RUN")
    parser.add_argument("--conf", default=default, choices=list(presets))
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--recompute", action="store_true")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if dataset:  # the loaders live with the formats, in `pipeline` (only the CLI needs them)
        from pipeline.datasets import load_dataset

        args.dataset = load_dataset(args.dataset)
    return args


def run_stage(folder: Path, params: dict, make_worker: Callable, queries: list[str],
              digests: dict[str, str], fill: Callable, desc: str, jobs: int = 1, client=None,
              recompute: bool = False, threaded: bool = False) -> Path:
    """Run a per-query stage into its store (bound to `params`) on the queries it lacks,
    holds with other inputs, or holds as failed; each result is written as it arrives as
    one shard (`fill(group, result, digest)`). A query whose worker gives None (its features
    failed) loses the entry an earlier image of it may have left. `threaded`: the work runs
    without the GIL, so `jobs` > 1 runs it in that many threads of this process instead of
    processes (a Dask `client` is used all the same)."""
    bind_store(folder, params, recompute)
    clean_temporaries(folder)
    todo = to_compute(folder, queries, digests)
    workers = {"threads": jobs} if threaded and client is None else {"jobs": jobs}
    failed = []
    for query, result in tqdm(run_batches(make_worker, todo, client=client, **workers),
                              total=len(todo), desc=desc, unit="query"):
        if result is None:
            failed.append(query)
        else:
            write_shard(folder, {query: functools.partial(fill, result=result,
                                                          digest=digests[query])})
    discard(folder, failed)
    return folder


def run_batches(make_worker: Callable, todo: list[str], jobs: int = 1,
                client=None, threads: int = 1) -> Iterator[tuple]:
    """Yield each query's result as batches finish: serially with one worker, with joblib
    processes, or on a Dask cluster (`client`). `make_worker()` (picklable) returns a
    callable on one query with a `close()`; results do not depend on how they are run.
    In one process (`jobs` ≤ 1, no client), `threads` > 1 runs that many workers in
    threads, in order: for work that runs without the GIL (OpenCV's SIFT)."""
    if client is not None:
        from dask.distributed import as_completed

        futures = [client.submit(_run_batch, make_worker, b, pure=False)
                   for b in job_batches(todo, sum(client.nthreads().values()))]
        for future in as_completed(futures):
            yield from future.result()
    elif jobs > 1:
        from joblib import Parallel, delayed

        parallel = Parallel(n_jobs=jobs, backend="loky", return_as="generator_unordered")
        run, factory = f"{os.getpid()}-{next(_RUNS)}", _PickledOnce(make_worker)
        try:
            for batch in parallel(delayed(_run_batch)(factory, b, run)
                                  for b in job_batches(todo, jobs)):
                yield from batch
        finally:  # where joblib ran the batches here (nested in a worker, say): not kept
            _release(run)
    elif todo and threads > 1:
        with heap.held(), _opencv_threads(1):
            yield from _in_worker_threads(make_worker, todo, threads)
    elif todo:
        worker = make_worker()
        try:
            with heap.held():
                for query in todo:
                    yield query, worker(query)
        finally:
            worker.close()


def job_batches(todo: list[str], jobs: int) -> list[list[str]]:
    """The queries in batches of QUERY_BATCH for `jobs` workers, the last `jobs` ×
    QUERY_BATCH one a batch: a stage ends when its last batch does, and a last batch of
    four left the other workers idle for up to three queries' time (three times a run,
    once a query stage)."""
    tail = max(0, len(todo) - max(1, jobs) * QUERY_BATCH)
    return [*batches(todo[:tail], QUERY_BATCH), *([q] for q in todo[tail:])]


def _in_threads(work: Callable, items: Iterable, threads: int) -> Iterator:
    """`work(item)` of each item, in the items' order, computed in `threads` threads with
    at most two results a thread computed ahead of the consumer (the memory stays that of a
    few items however many there are). An exception is raised where its item's result
    would have been yielded; the items not yet started are then not computed."""
    pending: deque = deque()
    # leaving waits for the items running
    with heap.one_heap(), ThreadPoolExecutor(threads) as pool:
        try:
            for item in items:
                pending.append(pool.submit(work, item))
                if len(pending) >= 2 * threads:
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()
        finally:
            for future in pending:
                future.cancel()


@contextlib.contextmanager
def _opencv_threads(count: int) -> Iterator[None]:
    """OpenCV's own threads limited to `count` inside, as before after. Where trustloc's
    threads already fill the cores (SIFT in `threads` workers), OpenCV's pool only adds its
    hand-offs: the demo's query features in two threads took a median 51 against 58 ms of
    wall a query with one OpenCV thread each (six rounds alternated; the same features)."""
    import cv2

    before = cv2.getNumThreads()
    cv2.setNumThreads(count)
    try:
        yield
    finally:
        cv2.setNumThreads(before)


def _in_worker_threads(make_worker: Callable, todo: list[str], threads: int
                       ) -> Iterator[tuple]:
    """(query, result) of each query in order, by one worker per thread."""
    local, made, lock = threading.local(), [], threading.Lock()

    def run(query: str) -> tuple:
        if not hasattr(local, "worker"):
            local.worker = make_worker()
            with lock:
                made.append(local.worker)
        return query, local.worker(query)

    try:
        yield from _in_threads(run, todo, threads)
    finally:
        for worker in made:
            worker.close()


def _run_batch(make_worker: Callable, queries: list[str], run: str | None = None
               ) -> list[tuple]:
    """One batch's results; with `run` (the id of a `run_batches` call), by the worker this
    process made for that run's first batch it got (`_held_worker`)."""
    # a worker process's (or Dask worker's) heap, which holds it between batches: trimmed at
    # the end of each batch (`heap.held`), the matching workers faulted 4× the pages
    heap.hold_freed_memory()
    if run is not None:
        worker = _held_worker(make_worker, run)
        return [(q, worker(q)) for q in queries]
    worker = make_worker()
    try:
        return [(q, worker(q)) for q in queries]
    finally:
        worker.close()


class _PickledOnce:
    """A worker factory pickled once for all of a run's batches. joblib pickles each task's
    arguments anew, and the pose stage's factory holds the dataset (258 KB on the demo
    building: ~14 ms to pickle, with joblib's array reducers more, and ~9 ms to load, for
    every batch of 4 queries); as bytes a batch carries a copy, and a process loads them
    only to make its run's worker (`_held_worker`)."""

    def __init__(self, make_worker: Callable) -> None:
        self.payload = pickle.dumps(make_worker, pickle.HIGHEST_PROTOCOL)

    def __call__(self):
        return pickle.loads(self.payload)()


# A worker process keeps the worker of the run it serves between that run's batches, so its
# caches (the rerank's database descriptors, the pose stage's 3D points) warm up over the
# run instead of being read again every few queries (the retrieval of the demo building,
# batches of 4: 184 → 143 ms a query); the first batch of another run closes it.
_RUNS = itertools.count()
_HELD: dict[str, object] = {}


def _held_worker(make_worker: Callable, run: str):
    if run not in _HELD:
        _release()
        _HELD[run] = make_worker()
    return _HELD[run]


def _release(run: str | None = None) -> None:
    """Close the worker this process keeps (only if it is `run`'s, with `run`)."""
    for held in [r for r in _HELD if run in (None, r)]:
        _HELD.pop(held).close()
