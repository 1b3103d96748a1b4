"""Stage 2, retrieval pairs, as hloc's `pairs_from_retrieval`: the database's global index,
then per query the `top_k` database images to match, ranked → `pairs-{name}.txt`
(`query db` per line, best first) and, per query, their scores in `pairs-{name}.journal/`.

`shortlist`: VLAD retrieves that many database images, which are reranked by the number of
mutual-NN + ratio matches among the `rerank_keypoints` strongest keypoints of both images;
the best `top_k` are kept (InLoc's shortlist-then-rerank, with cheap matching). A shortlist
of `top_k` (or none) keeps VLAD's order. Any other retrieval's pairs file in that format can
stand in for this stage (`read_pairs`).
"""

from __future__ import annotations

import functools
import logging
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

from core.atomic import atomic_path
from core.dataset import MapDataset
from core.errors import DataError
from core.store import (
    ShardedH5,
    decode_names,
    encode_names,
    is_current,
)

from . import retrieval as retrieval_mod
from . import stages
from .features import as_float32
from .matching import mutual_nn_ratio

logger = logging.getLogger("localizer")

MAX_CODEBOOK_SAMPLES = 200_000
# The rerank's descriptors (the strongest keypoints of each shortlisted database image) are
# kept in memory up to this size per worker: a tiny or small building whole, ~500 images of a
# large one (128 KiB each at 512 keypoints); reading one from HDF5 costs about half its match.
RERANK_CACHE_BYTES = 64 << 20


def _sample_size(rconf: dict, num_images: int) -> int:
    """Descriptors per image for the codebook, capped so the sample stays ~200k rows."""
    return max(10, min(rconf["sample_per_image"], MAX_CODEBOOK_SAMPLES // max(num_images, 1)))


def build_index(dataset: MapDataset, out: Path, conf: dict) -> Path:
    """The VLAD codebook and the database's global descriptors, once per database and
    features preset; written to a temporary file and renamed, so the index is either
    complete or absent."""
    names = dataset.database_names()
    rconf = retrieval_mod.confs[conf["retrieval"]]
    path = stages.index_file(out, conf)
    if is_current(path, names):
        return path
    index = retrieval_mod.VladIndex.from_conf(rconf)
    rng = np.random.default_rng(rconf["seed"])
    per_image = _sample_size(rconf, len(names))
    with (ShardedH5(stages.database_features(out, stages.retrieval_features(conf))) as feats,
          atomic_path(path) as tmp, h5py.File(tmp, "w") as h5):
        samples = []
        for name in names:
            desc = feats[name]["descriptors"]
            take = np.sort(rng.permutation(len(desc))[:per_image])
            samples.append(np.asarray(desc[()][take], np.float32))
        index.fit_codebook(np.concatenate(samples))
        del samples
        if rconf.get("whiten"):
            _fit_whitening(index, feats, names, rconf, rng)
        size = index.centroids.size if index.projection is None else len(index.projection)
        vlads = h5.create_dataset("descriptors", shape=(len(names), size), dtype=np.float32)
        for i, name in enumerate(tqdm(names, desc="database VLAD", unit="img")):
            vlads[i] = index.describe(feats[name]["descriptors"][()])
        for key, value in index.state().items():
            h5.create_dataset(f"index/{key}", data=value)
        h5.create_dataset("names", data=encode_names(names))
        h5.attrs["conf"] = repr(sorted(rconf.items()))
    return path


def _fit_whitening(index, feats: ShardedH5, names: list[str], rconf: dict,
                   rng: np.random.Generator) -> None:
    """The whitening, from the VLADs of at most MAX_WHITENING_SAMPLES database images (they
    are computed again for the index: cheaper than holding every VLAD), kept in column
    blocks in a temporary folder while it is learnt (`ColumnBlocks`)."""
    take = np.sort(rng.permutation(len(names))[:retrieval_mod.MAX_WHITENING_SAMPLES])
    with tempfile.TemporaryDirectory(prefix="trustloc-whitening-") as tmp:
        vlads = retrieval_mod.ColumnBlocks(Path(tmp), index.centroids.size)
        try:
            for i in tqdm(take, desc="whitening", unit="img"):
                vlads.append(index.vlad(feats[names[i]]["descriptors"][()]))
            index.fit_whitening(vlads, rconf["whiten"])
        finally:
            vlads.close()


class Retriever:
    """One worker's retrieval: a query's ranked database images, scores and timings."""

    def __init__(self, out: Path, conf: dict) -> None:
        self.conf = conf
        features = stages.retrieval_features(conf)
        self.queries = ShardedH5(stages.query_features(out, features))
        self.database = ShardedH5(stages.database_features(out, features))
        self.index_file = h5py.File(stages.index_file(out, conf), "r")
        rconf = retrieval_mod.confs[conf["retrieval"]]
        self.index = retrieval_mod.VladIndex.from_conf(rconf).load_state(
            {k: v[()] for k, v in self.index_file["index"].items()})
        self.db_names = decode_names(self.index_file["names"][()])
        self._rerank_cache: dict[str, np.ndarray] = {}  # float16, most recently used last
        self._rerank_bytes = 0

    def close(self) -> None:
        self.queries.close()
        self.database.close()
        self.index_file.close()

    def rerank(self, desc: np.ndarray, shortlist: np.ndarray) -> np.ndarray:
        """The shortlist's order by the number of matches among the strongest keypoints
        (both sides store them strongest first); ties keep VLAD's order."""
        query = as_float32(desc[:int(self.conf["rerank_keypoints"])])  # once, not per image
        counts = [len(mutual_nn_ratio(query, self._rerank_descriptors(self.db_names[int(i)]),
                                      self.conf["ratio"])) for i in shortlist]
        return np.argsort(-np.asarray(counts), kind="stable")

    def _rerank_descriptors(self, db_name: str) -> np.ndarray:
        cache = self._rerank_cache
        if db_name in cache:
            cache[db_name] = cache.pop(db_name)
        else:
            cache[db_name] = self.database[db_name]["descriptors"][
                :int(self.conf["rerank_keypoints"])]
            self._rerank_bytes += cache[db_name].nbytes
            while len(cache) > 1 and self._rerank_bytes > RERANK_CACHE_BYTES:
                self._rerank_bytes -= cache.pop(next(iter(cache))).nbytes
        return as_float32(cache[db_name])

    def __call__(self, query: str) -> tuple[list[str], np.ndarray, dict[str, float]] | None:
        """None for a query whose features failed."""
        group = self.queries[query]
        if "error" in group.attrs:
            return None
        return self.retrieve(group["descriptors"][()])

    def retrieve(self, desc: np.ndarray) -> tuple[list[str], np.ndarray, dict[str, float]]:
        """The ranked database images of a query's descriptors, their scores and timings."""
        timings = {}
        start = time.perf_counter()
        top_k, shortlist = int(self.conf["top_k"]), stages.shortlist_size(self.conf)
        idx, scores = retrieval_mod.top_k(self.index.describe(desc),
                                          retrieval_mod.chunks(self.index_file["descriptors"]),
                                          shortlist)
        timings["retrieval"] = time.perf_counter() - start
        if shortlist > top_k:
            start = time.perf_counter()
            keep = self.rerank(desc, idx)[:top_k]
            idx, scores = idx[keep], scores[keep]
            timings["rerank"] = time.perf_counter() - start
        return [self.db_names[int(i)] for i in idx], scores, timings


def _write_pairs(group: h5py.Group, result: tuple, digest: str) -> None:
    db_names, scores, timings = result
    group.create_dataset("db_names", data=encode_names(db_names))
    group.create_dataset("scores", data=np.asarray(scores, np.float32))
    group.attrs["inputs"] = digest
    for step, seconds in timings.items():
        group.attrs[f"time_{step}"] = seconds


def read_pairs(path: str | Path) -> dict[str, list[str]]:
    """A pairs file (`query db` per line, each query's images best first) as
    {query: [db, …]}; a malformed line is named."""
    pairs: dict[str, list[str]] = {}
    for number, line in enumerate(Path(path).read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 2:
            raise DataError(f"{path}, line {number}: expected `query db`, got {line!r}")
        pairs.setdefault(parts[0], []).append(parts[1])
    return pairs


def write_pairs_file(journal: Path, path: Path) -> Path:
    """Every query's pairs of the journal, as hloc's plain-text format, written whole."""
    with ShardedH5(journal) as store, atomic_path(path) as tmp:
        lines = [f"{q} {db}" for q in store.names()
                 for db in decode_names(store[q]["db_names"][()])]
        Path(tmp).write_text("".join(line + "\n" for line in lines), encoding="utf-8")
    return path


def main(dataset: MapDataset, out: str | Path, conf: dict, queries: list[str] | None = None,
         digests: dict[str, str] | None = None, jobs: int = 1, client=None,
         recompute: bool = False) -> Path:
    """Retrieve and rank the database images of `queries` (default: every query whose
    features are in RUN, with their inputs digests) not yet paired; returns the pairs file."""
    out = Path(out)
    if digests is None:
        digests = stages.extracted_queries(out, stages.retrieval_features(conf))
    queries = list(digests) if queries is None else queries
    build_index(dataset, out, conf)
    journal = stages.run_stage(stages.pairs_journal(out, conf),
                               stages.stage_params(conf, "pairs"),
                               functools.partial(Retriever, out, conf), queries, digests,
                               _write_pairs, "retrieval", jobs, client, recompute)
    return write_pairs_file(journal, stages.pairs_file(out, conf))


if __name__ == "__main__":  # the package's copy of this module, so workers can find it
    from localizer import pairs_from_retrieval as stage
    from localizer.localize import bind_run, confs

    args = stages.stage_cli(__doc__, None, confs, "default")
    bind_run(args.dataset, args.out, args.recompute)
    print(stage.main(args.dataset, args.out, confs[args.conf], jobs=args.jobs,
                     recompute=args.recompute))
