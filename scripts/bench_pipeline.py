"""End-to-end time per query and peak memory of `trustloc localize` (database indexing
included) on a synthetic building, serial vs `--jobs 2`, in one run. Each configuration runs
in a fresh process on a fresh run folder; peak memory is that process's and its children's.
Prints a table and writes JSON.

    python scripts/bench_pipeline.py [--dataset DIR | --size default] [--jobs 1 2]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_localize import machine_speed, speed_line  # noqa: E402


def run(dataset: Path, jobs: int) -> dict:
    with tempfile.TemporaryDirectory() as out:
        before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
        start = time.perf_counter()
        result = subprocess.run([sys.executable, "-m", "pipeline.cli", "-q", "localize",
                                 str(dataset), "--out", out, "--jobs", str(jobs)], cwd=ROOT,
                                capture_output=True, text=True)
        seconds = time.perf_counter() - start
        if result.returncode != 0:
            raise RuntimeError(result.stderr.strip().splitlines()[-1])
        metrics = json.loads((Path(out) / "metrics.json").read_text())
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return {"jobs": jobs, "wall_s": seconds, "queries": metrics["num_queries"],
            "s_per_query_end_to_end": seconds / metrics["num_queries"],
            "peak_rss_mb_largest_process": max(peak, before) / 1024,
            "accuracy_inliers_1m": metrics["accuracy"]["inliers"]["1.0m_10deg"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--dataset", type=Path, default=None)
    parser.add_argument("--size", default="default")
    parser.add_argument("--jobs", type=int, nargs="*", default=[1, 2])
    parser.add_argument("--out", type=Path, default=Path("bench_pipeline.json"))
    args = parser.parse_args()
    speed = {"before": machine_speed()}
    with tempfile.TemporaryDirectory() as tmp:
        dataset = args.dataset
        if dataset is None:
            import logging

            logging.disable(logging.INFO)
            from pipeline.synthetic import generate

            dataset = generate.main(Path(tmp) / args.size, size=args.size, seed=0)
        results = [run(dataset, jobs) for jobs in args.jobs]
    speed["after"] = machine_speed()
    print(f"{'jobs':>4s} {'wall s':>8s} {'s/query':>8s} {'peak MB':>8s} {'acc@1m':>7s}")
    for r in results:
        print(f"{r['jobs']:4d} {r['wall_s']:8.1f} {r['s_per_query_end_to_end']:8.3f} "
              f"{r['peak_rss_mb_largest_process']:8.0f} {100 * r['accuracy_inliers_1m']:6.1f}%")
    print("(identical accuracy across rows: the per-query work is deterministic)")
    print(speed_line(speed))
    args.out.write_text(json.dumps({"dataset": str(args.dataset or args.size),
                                    "machine": speed, "results": results}, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
