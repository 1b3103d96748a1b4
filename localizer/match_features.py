"""Stage 3, matches, as hloc's `match_features`: per query, its keypoints matched with those
of each database image of its pairs → `matches-{pairs}-{matcher}/`, one crash-safe entry per
query holding every pair's matches (`read_matches` gives them by database image).

Matchers are named in `matching.MATCHERS`: `mnn-ratio` (mutual nearest neighbours and Lowe's
ratio test, the `default` conf) and `mnn` (mutual nearest neighbours alone, as InLoc).
"""

from __future__ import annotations

import functools
import logging
import time
from pathlib import Path

import h5py
import numpy as np

from core.store import (
    ShardedH5,
    decode_names,
    encode_names,
)

from . import stages
from .features import as_float32
from .matching import MATCHERS

logger = logging.getLogger("localizer")


class Matcher:
    """One worker's matching: a query's matches with each image of its pairs."""

    def __init__(self, out: Path, conf: dict) -> None:
        self.conf, self.match = conf, MATCHERS[conf["matcher"]]
        self.queries = ShardedH5(stages.query_features(out, conf["features"]))
        self.database = ShardedH5(stages.database_features(out, conf["features"]))
        self.pairs = ShardedH5(stages.pairs_journal(out, conf))

    def close(self) -> None:
        for store in (self.queries, self.database, self.pairs):
            store.close()

    def __call__(self, query: str) -> tuple[list[str], list[np.ndarray], float] | None:
        """None for a query with no pairs (its features failed)."""
        if query not in self.pairs or "error" in self.queries[query].attrs:
            return None
        return self.match_all(self.queries[query]["descriptors"][()],
                              decode_names(self.pairs[query]["db_names"][()]))

    def match_all(self, desc: np.ndarray, db_names: list[str]
                  ) -> tuple[list[str], list[np.ndarray], float]:
        """A query's descriptors matched with each of `db_names`' (and the seconds taken)."""
        start = time.perf_counter()
        desc = as_float32(desc)  # once for every pair
        matches = [self.match(desc, as_float32(self.database[db]["descriptors"][()]),
                              self.conf) for db in db_names]
        return db_names, matches, time.perf_counter() - start


def _write_matches(group: h5py.Group, result: tuple, digest: str) -> None:
    db_names, matches, seconds = result
    group.create_dataset("db_names", data=encode_names(db_names))
    group.create_dataset("offsets", data=np.cumsum([0] + [len(m) for m in matches]))
    group.create_dataset("matches", data=np.concatenate(
        [np.asarray(m, np.int32).reshape(-1, 2) for m in matches] or [np.zeros((0, 2))]
    ).astype(np.int32))
    group.attrs.update({"inputs": digest, "time_matching": seconds})


def read_matches(group: h5py.Group) -> dict[str, np.ndarray]:
    """One query's entry as {database image: M×2 (query keypoint, database keypoint)}."""
    offsets, matches = group["offsets"][()], group["matches"][()].astype(np.int64)
    return {db: matches[offsets[i]:offsets[i + 1]]
            for i, db in enumerate(decode_names(group["db_names"][()]))}


def main(out: str | Path, conf: dict, queries: list[str] | None = None,
         digests: dict[str, str] | None = None, jobs: int = 1, client=None,
         recompute: bool = False) -> Path:
    """Match `queries` (default: every query whose features are in RUN) not yet matched with
    the images of their pairs; returns the matches store."""
    if digests is None:
        digests = stages.extracted_queries(Path(out), conf["features"])
    queries = list(digests) if queries is None else queries
    return stages.run_stage(stages.matches_store(out, conf), stages.stage_params(conf, "matches"),
                            functools.partial(Matcher, Path(out), conf), queries, digests,
                            _write_matches, "matching", jobs, client, recompute)


if __name__ == "__main__":  # the package's copy of this module, so workers can find it
    from localizer import match_features as stage
    from localizer.localize import confs

    args = stages.stage_cli(__doc__, None, confs, "default", dataset=False)
    print(stage.main(args.out, confs[args.conf], jobs=args.jobs, recompute=args.recompute))
