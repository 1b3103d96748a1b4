"""Pose-verification speed and accuracy: render, descriptor and total time per candidate and
per query, and the accuracy at (1 m, 10°) of ranking a run's candidates by PV, at each
verification resolution (PV confs), beside the inlier count. Each conf is measured in a fresh
process; with `--baseline REV` also with the code of git revision REV (rows `conf@REV`, the
same run, queries and candidates), so a change is measured beside what it replaced. Prints a
table, writes JSON. Code with `DensePV.score_all` is timed through it (renders in one
thread, comparisons in a second, as `verify` scores a query), so its descriptor time is
not separate ("overlapped"); older code one candidate after the other.

    python scripts/bench_pv.py RUN [--queries 40] [--confs fast default] [--baseline REV]
        [--jobs 2 --jobs-queries 200]

With `--jobs N`, each conf is also run as `localize --pv --jobs N` runs it (`verify.main`, N
spawned processes sharing the cores, each opening the dense model once) on the first
`--jobs-queries` queries, beside one process through the same path, and the wall time per
query of both is reported (rows `conf×N` and `conf×1`; the model's opening included).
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

from bench_localize import export_revision, machine_speed, speed_line  # noqa: E402

# one conf, measured with the trustloc found at sys.argv[4]
CHILD = """
import json, sys, time
sys.path.insert(0, sys.argv[4])
from core.pose import is_correct
from pipeline.runs import open_run, read_run_candidates
from verification import densepv
from verification.model import load_mesh
from verification.render import Renderer

run, conf, limit = sys.argv[1], sys.argv[2], int(sys.argv[3])


class TimedRenderer:
    def __init__(self, renderer):
        self.renderer, self.seconds = renderer, 0.0

    def render(self, *args, **kwargs):
        start = time.perf_counter()
        out = self.renderer.render(*args, **kwargs)
        self.seconds += time.perf_counter() - start
        return out


dataset, _ = open_run(run)
names = [q for q in dataset.query_names() if dataset.query_pose(q) is not None][:limit]
candidates = read_run_candidates(run, names)
timed = TimedRenderer(Renderer(load_mesh(dataset.dense_model)))
pv = densepv.DensePV(**densepv.confs[conf])
overlap = hasattr(pv, "score_all")
count, total, correct, scores = 0, 0.0, 0, []
for q in names:
    image, camera, truth = dataset.query_image(q), dataset.query_camera(q), dataset.query_pose(q)
    posed = [c for c in candidates[q] if c.pose is not None]
    start = time.perf_counter()
    if overlap:  # renders and comparisons overlapped in two threads, as verify does
        results = pv.score_all(image, camera, [(c.pose, timed) for c in posed])
    else:  # code from before score_all: one candidate after the other
        described = pv.query_descriptors(image, camera)
        results = [pv.score(image, camera, c.pose, timed, described) for c in posed]
    total += time.perf_counter() - start
    scored = [(r.score, -c.rank, c) for r, c in zip(results, posed)]
    count += len(scored)
    scores += [s[0] for s in scored]
    best = max(scored, key=lambda s: s[:2])[2] if scored else None
    correct += best is not None and is_correct(best.pose, truth, 1.0, 10.0)
timed.renderer.close()
print(json.dumps({"width": densepv.confs[conf]["width"],
                  "render_ms": 1000 * timed.seconds / max(count, 1),
                  "descriptor_ms": None if overlap else
                  1000 * (total - timed.seconds) / max(count, 1), "overlap": overlap,
                  "total_ms": 1000 * total / max(count, 1), "scores": scores,
                  "ms_per_query": 1000 * total / max(len(names), 1),
                  "accuracy_1m_10deg": correct / len(names)}))
"""


# one conf through verify.main with sys.argv[4] processes: wall time per query
JOBS_CHILD = """
import json, sys, tempfile, time, logging
logging.disable(logging.INFO)
from pipeline.runs import open_run, read_run_candidates
from verification import verify

run, conf, limit, jobs = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
dataset, _ = open_run(run)
names = [q for q in dataset.query_names() if dataset.query_pose(q) is not None][:limit]
candidates = read_run_candidates(run, names)
with tempfile.TemporaryDirectory() as out:
    start = time.perf_counter()
    verify.main(dataset, candidates, out, conf=conf, jobs=jobs)
    wall = time.perf_counter() - start
print(json.dumps({"jobs": jobs, "queries": len(names), "wall_s": wall,
                  "ms_per_query": 1000 * wall / len(names)}))
"""


def same_scores(new: list[float], old: list[float]) -> str:
    """Whether a change left the PV scores as they were, in words."""
    if len(new) != len(old):
        return f"{len(new)} scores against {len(old)}: not the same candidates"
    differ = [abs(a - b) for a, b in zip(new, old, strict=True) if a != b]
    if not differ:
        return f"all {len(new)} scores identical"
    return f"{len(differ)} of {len(new)} scores differ, by at most {max(differ):.3g}"


def _child(script: str, args: list, cwd: Path) -> dict:
    """The JSON line a child script prints, run in a fresh process in `cwd`."""
    result = subprocess.run([sys.executable, "-c", script, *map(str, args)],
                            capture_output=True, text=True, cwd=cwd)
    if result.returncode != 0:
        raise RuntimeError(result.stderr.strip().splitlines()[-1])
    return json.loads([line for line in result.stdout.splitlines() if line.startswith("{")][-1])


def measure_jobs(run: Path, conf: str, queries: int, jobs: int) -> dict:
    return _child(JOBS_CHILD, [run.resolve(), conf, queries, jobs], ROOT)


def measure(run: Path, conf: str, queries: int, code: Path = ROOT) -> dict:
    return _child(CHILD, [run.resolve(), conf, queries, code], code)


def inlier_accuracy(run: Path, queries: int) -> tuple[float, int]:
    """The most-inliers choice's accuracy at (1 m, 10°) on the queries measured, and their
    number."""
    from core.pose import is_correct
    from localizer.candidate import pick_by_inliers
    from pipeline.runs import open_run, read_run_candidates

    dataset, _ = open_run(run)
    names = [q for q in dataset.query_names() if dataset.query_pose(q) is not None][:queries]
    candidates = read_run_candidates(run, names)
    return sum(is_correct(c.pose, dataset.query_pose(q), 1.0, 10.0)
               for q in names if (c := pick_by_inliers(candidates[q]))) / len(names), len(names)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("run", type=Path)
    parser.add_argument("--queries", type=int, default=40)
    parser.add_argument("--confs", nargs="*", default=["fast", "default"])
    parser.add_argument("--baseline", default=None, metavar="REV",
                        help="also measure every conf with the code of this git revision")
    parser.add_argument("--out", type=Path, default=Path("bench_pv.json"))
    parser.add_argument("--jobs", type=int, default=None,
                        help="also time localize's PV path with this many processes")
    parser.add_argument("--jobs-queries", type=int, default=200)
    args = parser.parse_args()
    results, through_jobs = {}, {}
    speed = {"before": machine_speed()}
    with tempfile.TemporaryDirectory() as tmp:
        baseline = export_revision(args.baseline, Path(tmp)) if args.baseline else None
        for conf in args.confs:
            if baseline is not None:
                results[f"{conf}@{args.baseline}"] = measure(args.run, conf, args.queries,
                                                             baseline)
            results[conf] = measure(args.run, conf, args.queries)
    inliers, count = inlier_accuracy(args.run, args.queries)
    print(f"{'PV conf':21s} {'width':>6s} {'render ms':>10s} {'descr. ms':>10s} "
          f"{'total ms':>9s} {'ms/query':>9s} {'acc @1m,10°':>12s}")
    for conf, r in results.items():
        described = ("overlapped" if r.get("overlap") else f"{r['descriptor_ms']:.1f}")
        print(f"{conf:21s} {r['width']:6d} {r['render_ms']:10.1f} {described:>10s} "
              f"{r['total_ms']:9.1f} {r['ms_per_query']:9.1f} "
              f"{100 * r['accuracy_1m_10deg']:11.1f}%")
    print(f"{'inliers':21s} {'':6s} {'':10s} {'':10s} {'':9s} {'':9s} {100 * inliers:11.1f}%")
    for conf in args.confs if args.baseline else []:
        print(f"{conf} against {conf}@{args.baseline}: "
              + same_scores(results[conf]["scores"], results[f"{conf}@{args.baseline}"]["scores"]))
    for conf in args.confs if args.jobs else []:
        for jobs in (1, args.jobs):
            row = through_jobs[f"{conf}x{jobs}"] = measure_jobs(args.run, conf,
                                                                args.jobs_queries, jobs)
            print(f"{conf}×{jobs} (localize's path, {row['queries']} queries): "
                  f"{row['ms_per_query']:.1f} ms a query of wall time, opening included")
    speed["after"] = machine_speed()
    print(speed_line(speed))
    args.out.write_text(json.dumps({"run": str(args.run), "queries": count,
                                    "baseline": args.baseline, "machine": speed, "pv": results,
                                    "inliers_accuracy_1m_10deg": inliers,
                                    "through_jobs": through_jobs}, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
