"""Localizer speed: database indexing (images per second), per-stage time per query with 10
candidates, and peak memory, for each localizer conf side by side (the `fast` conf, 1k
keypoints, is the baseline). Each conf runs in its own process so peak memory is its own.
Prints a table and writes JSON.

    python scripts/bench_localize.py [--dataset DIR | --size small] [--queries 40]
        [--baseline REV] [--jobs 2]
    python scripts/bench_localize.py --scale 500 1000 2000 5000 [--confs default vlad64]

`--baseline REV` also runs each conf with the code of git revision REV (exported to a
temporary folder, the same dataset and queries, one after the other in this run), so a change
is measured beside what it replaced; the rows are named `conf@REV`. `--repeat R` runs each
(conf, code) R times, the baseline and the change alternately, and reports each figure's
median over the R runs (every run's total in the JSON): the machine's speed drifts by 10–20%
within minutes, as much as a change gains, and alternating spreads the drift over both.
`--jobs N` also times the same queries localized with `localize --jobs N` (N workers; from a
copy of the database stages) and prints the wall time a query of both (peak memory is the
serial run's).

`--scale` measures the retrieval index alone against the database size: a features store of
N images (1024 random unit RootSIFT-like descriptors each: the index's cost does not depend
on what the descriptors show) is indexed in a fresh process, and its peak memory and time are
reported beside the size of all the descriptors, which the index never holds at once.
"""

from __future__ import annotations

import argparse
import json
import statistics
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
assert localize.__file__.startswith(sys.argv[5]), (localize.__file__, sys.argv[5])
jobs = int(sys.argv[6])
import shutil
from pathlib import Path
t = time.perf_counter()
localize.main(dataset, out, conf=conf, queries=[])  # the database stages alone
index_s = time.perf_counter() - t
if jobs > 1:  # the same database stages, for the same queries with `jobs` workers
    shutil.copytree(out, out + "-jobs")
queries = dataset.query_names()[:n]
t = time.perf_counter()
localize.main(dataset, out, conf=conf, queries=queries)
wall = {1: (time.perf_counter() - t) / len(queries)}
peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # the serial run's
if jobs > 1:
    t = time.perf_counter()
    localize.main(dataset, out + "-jobs", conf=conf, queries=queries, jobs=jobs)
    wall[jobs] = (time.perf_counter() - t) / len(queries)
    shutil.rmtree(out + "-jobs")
import hashlib
from localizer.candidate import read_candidates
def digest(cands):  # what a change must leave as it was: each candidate's image, counts, pose
    h = hashlib.sha1()
    for c in cands:
        h.update(repr((c.db_name, c.rank, c.num_matches, c.num_correspondences, c.num_inliers,
                       None if c.pose is None else (c.pose.qvec.tobytes(), c.pose.t.tobytes()),
                       c.projection)).encode())
    return h.hexdigest()
with h5py.File(Path(out) / "candidates.h5") as h5:
    timings = [read_timings(h5, q) for q in queries]
    digests = [digest(read_candidates(h5, q)) for q in queries]
stages = {s: sum(t.get(s, 0.0) for t in timings) / len(timings)
          for s in sorted({s for t in timings for s in t})}
live = None
try:  # the same queries as frames in memory (pipeline.live; code before it has none)
    from pipeline.live import LiveLocalizer
    from localizer.candidate import write_query
except ImportError:
    LiveLocalizer = None
if LiveLocalizer is not None and jobs == 1:
    with LiveLocalizer(dataset, out, conf) as localizer:
        frames = [(dataset.query_image(q), dataset.query_camera(q)) for q in queries]
        t = time.perf_counter()
        results = [localizer.localize(image, camera, q)
                   for q, (image, camera) in zip(queries, frames)]
        live_s = (time.perf_counter() - t) / len(queries)
    with h5py.File("live.h5", "w", driver="core", backing_store=False) as h5:
        same = 0
        for q, r, d in zip(queries, results, digests):
            write_query(h5.create_group(q), r.candidates, {}, inputs="")
            same += digest(read_candidates(h5, q)) == d
    live = {"wall_s_per_query": live_s, "same_candidates": same,
            "s_per_query": {s: sum(r.timings.get(s, 0.0) for r in results) / len(results)
                            for s in stages}}
print(json.dumps({"database_images": len(dataset.database_names()),
                  "index_images_per_s": len(dataset.database_names()) / index_s,
                  "queries": len(queries), "s_per_query": stages,
                  "total_s_per_query": sum(stages.values()), "wall_s_per_query": wall,
                  "peak_rss_mb": peak_mb, "candidates": digests, "live": live}))
"""


SCALE_CHILD = """
import json, resource, sys, time
from pathlib import Path
from localizer import localize, pairs_from_retrieval

class Names:  # build_index needs only the database's names
    def __init__(self, names):
        self._names = names
    def database_names(self):
        return self._names

out, n, conf = Path(sys.argv[1]), int(sys.argv[2]), localize.confs[sys.argv[3]]
start = time.perf_counter()
pairs_from_retrieval.build_index(Names([f"img{i:05d}" for i in range(n)]), out, conf)
print(json.dumps({"seconds": time.perf_counter() - start,
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def make_store(folder: Path, n: int, per_image: int = 1024, seed: int = 0) -> None:
    import numpy as np

    from core.store import ShardedH5, write_shard

    rng = np.random.default_rng(seed)
    with ShardedH5(folder) as store:
        start = len(store)
    for first in range(start, n, 64):
        items = {}
        for i in range(first, min(first + 64, n)):
            desc = np.abs(rng.normal(size=(per_image, 128))).astype(np.float32)
            desc /= np.linalg.norm(desc, axis=1, keepdims=True)

            def fill(group, desc=desc):
                group.create_dataset("descriptors", data=desc.astype(np.float16))
            items[f"img{i:05d}"] = fill
        write_shard(folder, items)


def scale(sizes: list[int], confs: list[str]) -> dict:
    """Per localizer conf (its retrieval index), per database size: time and peak memory."""
    from localizer import localize, stages

    results = {conf: {} for conf in confs}
    with tempfile.TemporaryDirectory() as tmp:
        for n in sorted(sizes):
            make_store(Path(tmp) / "features-sift-database", n)
            for conf in confs:
                stages.index_file(Path(tmp), localize.confs[conf]).unlink(missing_ok=True)
                child = subprocess.run([sys.executable, "-c", SCALE_CHILD, tmp, str(n), conf],
                                       capture_output=True, text=True, cwd=ROOT)
                if child.returncode != 0:
                    raise RuntimeError(child.stderr.strip().splitlines()[-1])
                r = json.loads(child.stdout.strip().splitlines()[-1])
                r["all_descriptors_mb"] = n * 1024 * 128 * 4 / 2**20
                results[conf][n] = r
    print(f"{'conf':>10s} {'images':>7s} {'index s':>8s} {'peak MB':>8s} "
          f"{'all descriptors MB':>19s}")
    for conf, by_size in results.items():
        for n, r in by_size.items():
            print(f"{conf:>10s} {n:7d} {r['seconds']:8.1f} {r['peak_rss_mb']:8.0f} "
                  f"{r['all_descriptors_mb']:19.0f}")
    return results


def run_conf(dataset: Path, conf: str, queries: int, code: Path = ROOT, jobs: int = 1) -> dict:
    """One conf localized in a fresh process that imports trustloc from `code` (and with
    `jobs` > 1 the same queries again with that many workers, from a copy of the database
    stages)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = str(Path(tmp) / "run")
        result = subprocess.run([sys.executable, "-c", CHILD, str(dataset), out, conf,
                                 str(queries), str(code), str(jobs)], capture_output=True,
                                text=True, cwd=code)
    if result.returncode != 0:
        raise RuntimeError(result.stderr.strip().splitlines()[-1])
    return json.loads(result.stdout.strip().splitlines()[-1])


def medians(runs: list[dict]) -> dict:
    """One (conf, code)'s runs as one row: each time the median over the runs, the peak
    memory the largest, the candidates the first run's (and whether every run gave them)."""
    def median(values):
        return float(statistics.median(values))

    stages = sorted({s for r in runs for s in r["s_per_query"]})
    lives = [r["live"] for r in runs if r.get("live")]
    live = lives and {"wall_s_per_query": median([v["wall_s_per_query"] for v in lives]),
                      "s_per_query": {s: median([v["s_per_query"][s] for v in lives])
                                      for s in lives[0]["s_per_query"]},
                      "same_candidates": min(v["same_candidates"] for v in lives),
                      "runs_wall_s_per_query": [v["wall_s_per_query"] for v in lives]}
    return {**runs[0], "live": live or None,
            "index_images_per_s": median([r["index_images_per_s"] for r in runs]),
            "s_per_query": {s: median([r["s_per_query"].get(s, 0.0) for r in runs])
                            for s in stages},
            "total_s_per_query": median([r["total_s_per_query"] for r in runs]),
            "wall_s_per_query": {j: median([r["wall_s_per_query"][j] for r in runs])
                                 for j in runs[0]["wall_s_per_query"]},
            "peak_rss_mb": max(r["peak_rss_mb"] for r in runs),
            "runs_total_s_per_query": [r["total_s_per_query"] for r in runs],
            "same_candidates_every_run": all(r["candidates"] == runs[0]["candidates"]
                                             for r in runs)}


SPEED_CHILD = """
import os, sys, time
if sys.argv[1] != "all":
    os.environ["OPENBLAS_NUM_THREADS"] = sys.argv[1]
import numpy as np
a = np.random.default_rng(0).random((2000, 2000), dtype=np.float32)
times = []
for _ in range(4):
    start = time.perf_counter()
    a @ a
    times.append(time.perf_counter() - start)
print(2 * 2000 ** 3 / min(times[1:]) / 1e9)
"""


def machine_speed() -> dict[str, float]:
    """GFLOP/s of a 2,000² float32 matrix product (numpy's OpenBLAS) on one core and on every
    core, each in a fresh process: this machine's speed drifts 1.5–2× between hours, so an
    absolute target (0.2 s a query) is met or missed with it, and a figure from another hour
    is compared through this."""
    def gflops(threads: str) -> float:
        result = subprocess.run([sys.executable, "-c", SPEED_CHILD, threads], check=True,
                                capture_output=True, text=True)
        return round(float(result.stdout.strip()), 1)

    return {"one_core_gflops": gflops("1"), "all_cores_gflops": gflops("all")}


def speed_line(speed: dict[str, dict[str, float]]) -> str:
    """The machine's speed `before` and `after` a benchmark (each `machine_speed()`)."""
    def line(s: dict[str, float]) -> str:
        return (f"{s['one_core_gflops']:.0f} GFLOP/s on one core, "
                f"{s['all_cores_gflops']:.0f} on all")

    return (f"machine before: {line(speed['before'])}; after: {line(speed['after'])} "
            "(a 2,000² float32 product)")


def export_revision(rev: str, folder: Path) -> Path:
    """The tracked files of git revision `rev`, written under `folder`."""
    folder.mkdir(parents=True, exist_ok=True)
    archive = subprocess.run(["git", "archive", rev], cwd=ROOT, capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", str(folder)], input=archive.stdout, check=True)
    return folder.resolve()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--dataset", type=Path, default=None)
    parser.add_argument("--size", default="small", help="synthetic size when no --dataset")
    parser.add_argument("--queries", type=int, default=40)
    parser.add_argument("--confs", nargs="*", default=None,
                        help="localizer confs (fast vlad default; with --scale: default "
                             "vlad64, each on the `sift` features)")
    parser.add_argument("--baseline", default=None, metavar="REV",
                        help="also run every conf with the code of this git revision")
    parser.add_argument("--out", type=Path, default=Path("bench_localize.json"))
    parser.add_argument("--scale", type=int, nargs="*", default=None,
                        help="database sizes for the index memory benchmark")
    parser.add_argument("--jobs", type=int, default=1,
                        help="also localize the queries in this many processes (wall time)")
    parser.add_argument("--repeat", type=int, default=1,
                        help="runs of each conf and code, alternating; medians reported")
    args = parser.parse_args()
    if args.scale:
        args.out.write_text(json.dumps({"scale": scale(args.scale, args.confs or
                                                       ["default", "vlad64"])}, indent=1))
        print(f"wrote {args.out}")
        return
    args.confs = args.confs or ["fast", "vlad", "default"]
    speed = {"before": machine_speed()}
    with tempfile.TemporaryDirectory() as tmp:
        dataset = args.dataset and args.dataset.resolve()  # the children run elsewhere
        if dataset is None:
            import logging

            logging.disable(logging.INFO)
            from pipeline.synthetic import generate

            dataset = generate.main(Path(tmp) / args.size, size=args.size, seed=0)
        codes = {"": ROOT}
        if args.baseline:
            codes = {f"@{args.baseline}": export_revision(args.baseline, Path(tmp) / "base"),
                     **codes}
        results = {}
        for conf in args.confs:
            runs = {suffix: [] for suffix in codes}
            for _ in range(args.repeat):
                for suffix, code in codes.items():
                    runs[suffix].append(run_conf(dataset, conf, args.queries, code, args.jobs))
            results.update({conf + suffix: medians(r) for suffix, r in runs.items()})
    speed["after"] = machine_speed()
    stages = ["features", "retrieval", "rerank", "matching", "pnp", "projection"]
    print(f"{'conf':16s} {'index img/s':>11s} " + " ".join(f"{s + ' ms':>12s}" for s in stages)
          + f" {'total ms':>9s} {'peak MB':>8s}")
    for conf, r in results.items():
        cells = " ".join(f"{1000 * r['s_per_query'].get(s, 0.0):12.1f}" for s in stages)
        print(f"{conf:16s} {r['index_images_per_s']:11.1f} {cells} "
              f"{1000 * r['total_s_per_query']:9.1f} {r['peak_rss_mb']:8.0f}")
    for conf in args.confs if args.baseline else []:
        new, old = results[conf]["candidates"], results[f"{conf}@{args.baseline}"]["candidates"]
        same = sum(a == b for a, b in zip(new, old, strict=True))
        print(f"{conf} against {conf}@{args.baseline}: candidates identical for {same} of "
              f"{len(new)} queries")
    for conf, r in results.items() if args.repeat > 1 else ():
        totals = ", ".join(f"{1000 * s:.0f}" for s in r["runs_total_s_per_query"])
        print(f"{conf}: total ms of each run {totals}; the same candidates in every run: "
              f"{r['same_candidates_every_run']}")
    for conf, r in results.items():
        if r.get("live"):
            steps = ", ".join(f"{s} {1000 * v:.1f}" for s, v in r["live"]["s_per_query"].items())
            print(f"{conf}: in memory (pipeline.live), {1000 * r['live']['wall_s_per_query']:.0f}"
                  f" ms a query ({steps}); candidates the stages' for "
                  f"{r['live']['same_candidates']} of {r['queries']} queries")
    for conf, r in results.items():
        walls = ", ".join(f"{1000 * s:.0f} ms with --jobs {j}"
                          for j, s in r.get("wall_s_per_query", {}).items())
        print(f"{conf}: wall time a query, {walls}")
    print(speed_line(speed))
    args.out.write_text(json.dumps({"dataset": str(args.dataset or args.size),
                                    "baseline": args.baseline, "repeat": args.repeat,
                                    "machine": speed, "results": results}, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
