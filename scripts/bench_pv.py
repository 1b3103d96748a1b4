"""Pose-verification speed and accuracy: render, descriptor and total time per candidate, and
the accuracy at (1 m, 10°) of ranking a run's candidates by PV, at each verification
resolution (PV confs), beside the inlier count in the same run; each conf twice, with the
query's dense descriptors computed per candidate (the old path) and once per query (the
current one). Prints a table, writes JSON.

    python scripts/bench_pv.py RUN [--queries 40]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.pose import is_correct  # noqa: E402
from localizer.candidate import pick_by_inliers  # noqa: E402
from pipeline.runs import open_run, read_run_candidates  # noqa: E402
from verification import densepv  # noqa: E402
from verification.model import load_mesh  # noqa: E402
from verification.render import Renderer  # noqa: E402


class TimedRenderer:
    """Wraps a renderer to add up the time spent rendering."""

    def __init__(self, renderer: Renderer) -> None:
        self.renderer, self.seconds = renderer, 0.0

    def render(self, *args, **kwargs):
        start = time.perf_counter()
        out = self.renderer.render(*args, **kwargs)
        self.seconds += time.perf_counter() - start
        return out


def _measure(dataset, names, candidates, renderer, conf: str, reuse: bool) -> dict:
    """PV of every posed candidate of `names`; with `reuse`, the query's dense descriptors
    are computed once per query (as `verify` does) instead of once per candidate (the path
    before they were shared; the scores are the same)."""
    timed = TimedRenderer(renderer)
    pv = densepv.DensePV(**densepv.confs[conf])
    count, total, correct = 0, 0.0, 0
    for q in names:
        image, camera, truth = (dataset.query_image(q), dataset.query_camera(q),
                                dataset.query_pose(q))
        start = time.perf_counter()
        described = pv.query_descriptors(image, camera) if reuse else None
        total += time.perf_counter() - start
        scored = []
        for c in candidates[q]:
            if c.pose is None:
                continue
            start = time.perf_counter()
            scored.append((pv.score(image, camera, c.pose, timed, described).score, -c.rank, c))
            total += time.perf_counter() - start
            count += 1
        best = max(scored, key=lambda s: s[:2])[2] if scored else None
        correct += best is not None and is_correct(best.pose, truth, 1.0, 10.0)
    return {"width": densepv.confs[conf]["width"],
            "render_ms": 1000 * timed.seconds / max(count, 1),
            "descriptor_ms": 1000 * (total - timed.seconds) / max(count, 1),
            "total_ms": 1000 * total / max(count, 1),
            "ms_per_query": 1000 * total / max(len(names), 1),
            "accuracy_1m_10deg": correct / len(names)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("run", type=Path)
    parser.add_argument("--queries", type=int, default=40)
    parser.add_argument("--confs", nargs="*", default=["fast", "default"])
    parser.add_argument("--out", type=Path, default=Path("bench_pv.json"))
    args = parser.parse_args()
    dataset, _ = open_run(args.run)
    names = [q for q in dataset.query_names() if dataset.query_pose(q) is not None]
    names = names[: args.queries]
    candidates = read_run_candidates(args.run, names)
    renderer = Renderer(load_mesh(dataset.dense_model))
    results = {}
    for conf in args.confs:
        for reuse in (False, True):
            key = f"{conf}, query once" if reuse else conf
            results[key] = _measure(dataset, names, candidates, renderer, conf, reuse)
    inliers = sum(is_correct(c.pose, dataset.query_pose(q), 1.0, 10.0)
                  for q in names if (c := pick_by_inliers(candidates[q]))) / len(names)
    renderer.close()
    print(f"{'PV conf':21s} {'width':>6s} {'render ms':>10s} {'descr. ms':>10s} "
          f"{'total ms':>9s} {'ms/query':>9s} {'acc @1m,10°':>12s}")
    for conf, r in results.items():
        print(f"{conf:21s} {r['width']:6d} {r['render_ms']:10.1f} {r['descriptor_ms']:10.1f} "
              f"{r['total_ms']:9.1f} {r['ms_per_query']:9.1f} "
              f"{100 * r['accuracy_1m_10deg']:11.1f}%")
    print(f"{'inliers':21s} {'':6s} {'':10s} {'':10s} {'':9s} {'':9s} {100 * inliers:11.1f}%")
    args.out.write_text(json.dumps({"run": str(args.run), "queries": len(names),
                                    "pv": results, "inliers_accuracy_1m_10deg": inliers},
                                   indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
