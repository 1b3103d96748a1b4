"""Localizer speed: database indexing (images per second), per-stage time per query with 10
candidates, and peak memory, for each localizer conf side by side (the `fast` conf, 1k
keypoints, is the baseline). Each conf runs in its own process so peak memory is its own.
Prints a table and writes JSON.

    python scripts/bench_localize.py [--dataset DIR | --size small] [--queries 40]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CHILD = """
import json, resource, sys, time, logging
logging.disable(logging.INFO)
from pipeline.datasets import load_dataset
from localizer import localize
from localizer.candidate import read_timings
import h5py
dataset, out, conf, n = load_dataset(sys.argv[1]), sys.argv[2], sys.argv[3], int(sys.argv[4])
c = localize.confs[conf]
t = time.perf_counter()
from pathlib import Path
Path(out).mkdir(parents=True, exist_ok=True)
localize.extract_database(dataset, Path(out), c)
localize.build_index(dataset, Path(out), c)
index_s = time.perf_counter() - t
queries = dataset.query_names()[:n]
localize.main(dataset, out, conf=conf, queries=queries)
with h5py.File(Path(out) / "candidates.h5") as h5:
    timings = [read_timings(h5, q) for q in queries]
stages = {s: sum(t[s] for t in timings) / len(timings) for s in timings[0]}
print(json.dumps({"database_images": len(dataset.database_names()),
                  "index_images_per_s": len(dataset.database_names()) / index_s,
                  "queries": len(queries), "s_per_query": stages,
                  "total_s_per_query": sum(stages.values()),
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def run_conf(dataset: Path, conf: str, queries: int) -> dict:
    with tempfile.TemporaryDirectory() as out:
        result = subprocess.run([sys.executable, "-c", CHILD, str(dataset), out, conf,
                                 str(queries)], capture_output=True, text=True, cwd=ROOT)
    if result.returncode != 0:
        raise RuntimeError(result.stderr.strip().splitlines()[-1])
    return json.loads(result.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--dataset", type=Path, default=None)
    parser.add_argument("--size", default="small", help="synthetic size when no --dataset")
    parser.add_argument("--queries", type=int, default=40)
    parser.add_argument("--confs", nargs="*", default=["fast", "default"])
    parser.add_argument("--out", type=Path, default=Path("bench_localize.json"))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        dataset = args.dataset
        if dataset is None:
            import logging

            logging.disable(logging.INFO)
            from pipeline.synthetic import generate

            dataset = generate.main(Path(tmp) / args.size, size=args.size, seed=0)
        results = {conf: run_conf(dataset, conf, args.queries) for conf in args.confs}
    stages = ["features", "retrieval", "matching", "pnp"]
    print(f"{'conf':8s} {'index img/s':>11s} " + " ".join(f"{s + ' ms':>12s}" for s in stages)
          + f" {'total ms':>9s} {'peak MB':>8s}")
    for conf, r in results.items():
        cells = " ".join(f"{1000 * r['s_per_query'][s]:12.1f}" for s in stages)
        print(f"{conf:8s} {r['index_images_per_s']:11.1f} {cells} "
              f"{1000 * r['total_s_per_query']:9.1f} {r['peak_rss_mb']:8.0f}")
    args.out.write_text(json.dumps({"dataset": str(args.dataset or args.size),
                                    "results": results}, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
