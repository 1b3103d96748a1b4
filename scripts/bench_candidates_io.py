"""Candidates file I/O: the time to write and to read a query's candidates in the packed
layout (`localizer.candidate`, five datasets a query) against the layout before it (a
subgroup with ten attributes and three datasets per candidate), on a run's own candidates,
both in the same run, each read back and compared field by field. Prints a table and writes
JSON.

    python scripts/bench_candidates_io.py RUN [--queries 100] [--repeat 3]
        [--out bench_candidates_io.json]

Every pose stage writes its queries this way, `store.merge` copies them into candidates.h5,
and everything downstream (train, evaluate, localize --model, inspect) reads them back.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _write_legacy(group, candidates) -> None:
    for candidate in candidates:
        candidate.write(group.create_group(str(candidate.rank)))


def measure(candidates: dict, repeat: int) -> dict:
    """Best of `repeat` for each layout's write and read, ms a query; and whether both read
    back the same candidates."""
    import h5py

    from localizer.candidate import read_candidates, write_query

    writers = {"packed": lambda g, c: write_query(g, c, {}), "subgroups": _write_legacy}
    times, back = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for layout, write in writers.items():
            path = Path(tmp) / f"{layout}.h5"
            best_write = best_read = float("inf")
            for _ in range(repeat):
                start = time.perf_counter()
                with h5py.File(path, "w") as h5:
                    for query, cands in candidates.items():
                        write(h5.create_group(query), cands)
                best_write = min(best_write, time.perf_counter() - start)
                start = time.perf_counter()
                with h5py.File(path, "r") as h5:
                    back[layout] = {q: read_candidates(h5, q) for q in candidates}
                best_read = min(best_read, time.perf_counter() - start)
            n = len(candidates)
            times[layout] = {"write_ms_per_query": 1e3 * best_write / n,
                             "read_ms_per_query": 1e3 * best_read / n,
                             "file_kb_per_query": path.stat().st_size / 1024 / n}
    same = all([c.stored_fields() for c in back["packed"][q]]
               == [c.stored_fields() for c in back["subgroups"][q]] for q in candidates)
    return {"queries": len(candidates),
            "candidates": sum(len(c) for c in candidates.values()),
            "layouts": times, "read_back_identical": same}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="a finished `trustloc localize` run")
    parser.add_argument("--queries", type=int, default=100)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--out", type=Path, default=Path("bench_candidates_io.json"))
    args = parser.parse_args(argv)
    import h5py

    from localizer.candidate import read_candidates

    path = args.run / "candidates.h5"
    if not path.is_file():
        sys.exit(f"bench_candidates_io: {path} is missing; run `trustloc localize` first")
    with h5py.File(path, "r") as h5:
        candidates = {q: read_candidates(h5, q) for q in list(h5)[:args.queries]}
    result = measure(candidates, args.repeat)
    print(f"{result['queries']} queries, {result['candidates']} candidates "
          f"(best of {args.repeat})")
    print(f"{'layout':>10s} {'write ms/query':>15s} {'read ms/query':>14s} {'KB/query':>9s}")
    for layout, t in result["layouts"].items():
        print(f"{layout:>10s} {t['write_ms_per_query']:15.2f} {t['read_ms_per_query']:14.2f} "
              f"{t['file_kb_per_query']:9.1f}")
    print(f"read back identical: {result['read_back_identical']}")
    args.out.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
