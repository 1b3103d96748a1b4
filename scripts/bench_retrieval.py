"""Retrieval variants against the `default` localizer conf on one building: retrieval recall,
the oracle (any of the 10 candidates right) and the most-inliers choice at 1 m, 10°, and the
time of retrieval and rerank per query. Each variant is `default` with a few values changed
and runs through the real stages in one run folder (features are shared, every other stage is
named by its conf); the queries a variant gains and loses against `default` are counted pair
by pair. Prints a table and writes JSON.

    python scripts/bench_retrieval.py DATASET --out OUT [--variants NAME ...] [--jobs 2]
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import h5py

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from core.pose import is_correct  # noqa: E402
from localizer import localize  # noqa: E402
from localizer.candidate import read_candidates, read_timings  # noqa: E402
from pipeline.datasets import load_dataset  # noqa: E402
from pipeline.metrics import localization_metrics  # noqa: E402

VARIANTS = {
    "default": {},
    "vlad128": {"retrieval": "vlad128"},
    "vlad256": {"retrieval": "vlad256"},
    "vlad64-ma3": {"retrieval": "vlad64-ma3"},
    "shortlist200": {"shortlist": 200},
    "rerank384": {"rerank_keypoints": 384},
    "rerank1024": {"rerank_keypoints": 1024},
    "vlad256+shortlist200": {"retrieval": "vlad256", "shortlist": 200},
    # DenseVLAD-like: VLAD (and the rerank) on dense RootSIFT on a grid, the pose stage on SIFT
    "dense-vlad64": {"retrieval_features": "dense"},
    "dense-vlad256": {"retrieval_features": "dense", "retrieval": "vlad256"},
    # PCA-whitened VLAD: a better first ranking, so a shorter shortlist to rerank
    "w400": {"retrieval": "vlad256-w400"},
    "w400+shortlist50": {"retrieval": "vlad256-w400", "shortlist": 50},
    "w400+shortlist30": {"retrieval": "vlad256-w400", "shortlist": 30},
    "w400-no-rerank": {"retrieval": "vlad256-w400", "shortlist": None, "rerank_keypoints": None},
}
THRESHOLD = (1.0, 10.0)
KEY = "1.0m_10deg"


def run_variant(dataset, run: Path, overrides: dict, jobs: int) -> tuple[dict, dict]:
    """The variant's metrics, and per query whether any candidate is right."""
    path = localize.main(dataset, run, conf={**localize.confs["default"], **overrides},
                         jobs=jobs)
    names = dataset.query_names()
    with h5py.File(path, "r") as h5:
        candidates = {q: read_candidates(h5, q) for q in names}
        timings = {q: read_timings(h5, q) for q in names}
    truth = {q: p for q in names if (p := dataset.query_pose(q)) is not None}
    metrics = localization_metrics(candidates, truth, dataset.database_pose, timings)
    oracle = {q: any(is_correct(c.pose, truth[q], *THRESHOLD) for c in candidates[q])
              for q in truth}
    return metrics, oracle


def summary(metrics: dict, oracle: dict, baseline: dict | None) -> dict:
    t = metrics["timing_s_per_query"]
    row = {"recall": metrics["retrieval_recall"],
           "oracle": metrics["accuracy"]["oracle"][KEY],
           "inliers": metrics["accuracy"]["inliers"][KEY],
           "retrieval_ms": 1000 * (t.get("retrieval", 0.0) + t.get("rerank", 0.0)),
           "total_ms": 1000 * sum(t.values())}
    if baseline is not None:
        row["oracle_gained"] = sum(oracle[q] and not baseline[q] for q in oracle)
        row["oracle_lost"] = sum(baseline[q] and not oracle[q] for q in oracle)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--jobs", type=int, default=1)
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    dataset = load_dataset(args.dataset)
    names = ["default"] + [v for v in args.variants if v != "default"]
    rows, baseline = {}, None
    for name in names:
        metrics, oracle = run_variant(dataset, args.out / "run", VARIANTS[name], args.jobs)
        baseline = baseline or oracle
        rows[name] = summary(metrics, oracle, None if name == "default" else baseline)
        print(f"{name}: {json.dumps(rows[name])}", flush=True)
    print(f"\n{'variant':14s} {'recall@1/5/10':>18s} {'oracle':>7s} {'+/- queries':>11s} "
          f"{'inliers':>7s} {'retrieval ms':>12s} {'total ms':>8s}")
    for name, r in rows.items():
        recall = "/".join(f"{100 * r['recall'][k]:.1f}" for k in ("1", "5", "10"))
        change = (f"+{r['oracle_gained']}/-{r['oracle_lost']}" if "oracle_gained" in r
                  else "")
        print(f"{name:14s} {recall:>18s} {100 * r['oracle']:6.1f}% {change:>11s} "
              f"{100 * r['inliers']:6.1f}% {r['retrieval_ms']:12.0f} {r['total_ms']:8.0f}")
    result = {"dataset": str(args.dataset), "queries": len(baseline or {}),
              "threshold": list(THRESHOLD), "jobs": args.jobs,
              "variants": {n: VARIANTS[n] for n in names}, "results": rows}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(result, indent=1), encoding="utf-8")
    print(f"wrote {args.out / 'results.json'}")


if __name__ == "__main__":
    main()
