"""Two (or more) localizer confs on one dataset, as the paper's Fig. 3 looks at them: oracle,
most-inliers and PV accuracy, and what the wrong most-inliers poses look like — their inlier
counts against the right ones' (a histogram) and their inliers' coverage of the query.

    python scripts/compare_localizers.py DATASET --run default=RUN_A --run inloc=RUN_B
        [--out DIR] [--threshold 1.0 10]

Each RUN is a folder holding a conf's `candidates.h5` and `metrics.json` (a `trustloc
localize` run, or a copy of its files). Prints a table, writes DIR/compare.json and
DIR/inliers_<name>.png.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _summary(dataset, run: Path, threshold) -> tuple[dict, dict]:
    import h5py

    from confidence.table import best_per_query, build_table
    from core.pose import threshold_key
    from localizer.candidate import read_candidates

    with h5py.File(run / "candidates.h5", "r") as h5:
        candidates = {q: read_candidates(h5, q) for q in dataset.query_names() if q in h5}
    truth = {q: dataset.query_pose(q) for q in candidates}
    table = build_table(candidates, dataset.query_camera,
                        lambda n: (dataset.database_camera(n).width,
                                   dataset.database_camera(n).height),
                        truth=truth, unmapped=dataset.unmapped_queries)
    inliers = table.features["inliers"]
    best = best_per_query(table, inliers)
    right = table.labels(*threshold)[best]
    mapped = ~table.extra["unmapped"][best]
    metrics = json.loads((run / "metrics.json").read_text())
    key = threshold_key(*threshold)
    acc = metrics["accuracy"]
    wrong = best[~right & mapped]
    median_right = float(np.median(inliers[best[right]])) if right.any() else 0.0
    out = {
        "queries": len(best), "mapped": int(mapped.sum()),
        "oracle": acc["oracle"].get(key), "most_inliers": acc["inliers"].get(key),
        "pv": acc.get("pv", {}).get(key),
        "retrieval_recall@10": metrics["retrieval_recall"]["10"],
        "median_inliers_right": median_right,
        "median_inliers_wrong": float(np.median(inliers[wrong])) if len(wrong) else 0.0,
        "wrong_over_median_right": float(np.mean(inliers[wrong] > median_right))
        if len(wrong) else 0.0,
        "wrong_with_100_inliers": int(np.sum(inliers[wrong] >= 100)),
        "query_coverage_right": float(np.median(table.features["query_coverage"][best[right]]))
        if right.any() else 0.0,
        "query_coverage_wrong": float(np.median(table.features["query_coverage"][wrong]))
        if len(wrong) else 0.0,
        "time_s_per_query": metrics.get("timing_s_per_query", {}),
    }
    return out, {"right": inliers[best[right]], "wrong": inliers[wrong]}


def _histogram(path: Path, name: str, counts: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    top = max(max((c.max() for c in counts.values() if len(c)), default=1), 1)
    bins = np.linspace(0, top + 1, 40)
    for label, values in counts.items():
        ax.hist(values, bins, alpha=0.6, label=f"{label} ({len(values)})",
                histtype="stepfilled")
    ax.set(title=f"{name}: inliers of the most-inliers pose (mapped queries)",
           xlabel="inliers", ylabel="queries")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--run", action="append", required=True, metavar="NAME=RUN")
    parser.add_argument("--out", type=Path, default=Path("outputs/compare_localizers"))
    parser.add_argument("--threshold", type=float, nargs=2, default=(1.0, 10.0))
    args = parser.parse_args(argv)
    from pipeline.datasets import load_dataset

    dataset = load_dataset(args.dataset)
    args.out.mkdir(parents=True, exist_ok=True)
    results = {}
    for spec in args.run:
        name, _, folder = spec.partition("=")
        results[name], counts = _summary(dataset, Path(folder), tuple(args.threshold))
        _histogram(args.out / f"inliers_{name}.png", name, counts)
    (args.out / "compare.json").write_text(json.dumps(results, indent=1))
    rows = [k for k in next(iter(results.values())) if k != "time_s_per_query"]
    print("| | " + " | ".join(results) + " |")
    print("| --- |" + " --- |" * len(results))
    for row in rows:
        cells = [results[n][row] for n in results]
        print(f"| {row} | " + " | ".join("—" if c is None else f"{c:.3g}" for c in cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
