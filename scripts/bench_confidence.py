"""Confidence speed: features (inlier count, query and database coverage) and γ for one
query's 10 candidates, beside the inlier count alone in the same run. Candidates are drawn
with realistic inlier counts (or read from a run). Prints a table and writes JSON.

    python scripts/bench_confidence.py [--run RUN] [--repeats 200]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from confidence.features import candidate_features, query_features  # noqa: E402
from confidence.model import ConfidenceModel  # noqa: E402


def synthetic_queries(num: int, seed: int = 0) -> list[list[tuple[np.ndarray, np.ndarray]]]:
    """Queries of 10 candidates with inlier counts spread like a real run's (0 to ~800)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(num):
        counts = np.minimum(rng.geometric(1 / 60, size=10) - 1, 800)
        out.append([(rng.uniform([0, 0], [640, 480], (n, 2)),
                     rng.uniform([0, 0], [640, 480], (n, 2))) for n in counts])
    return out


def run_queries(run: Path, limit: int) -> list[list[tuple[np.ndarray, np.ndarray]]]:
    import h5py

    from localizer.candidate import read_candidates

    with h5py.File(run / "candidates.h5", "r") as h5:
        names = sorted(h5)[:limit]
        return [[(c.inliers_query, c.inliers_db) for c in read_candidates(h5, q)]
                for q in names]


def time_per_query(queries, fn, repeats: int) -> float:
    start = time.perf_counter()
    for _ in range(repeats):
        for cands in queries:
            fn(cands)
    return (time.perf_counter() - start) / (repeats * len(queries))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--run", type=Path, default=None)
    parser.add_argument("--queries", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--out", type=Path, default=Path("bench_confidence.json"))
    args = parser.parse_args()
    queries = run_queries(args.run, args.queries) if args.run else synthetic_queries(
        args.queries)
    rng = np.random.default_rng(1)
    model = ConfidenceModel("full").fit(rng.random((200, 3)) * [300, 1, 1],
                                        rng.random(200) < 0.3)

    def inliers_only(cands):
        return np.array([len(q) for q, _ in cands], dtype=float)

    def gamma(features):
        x = np.column_stack([features["inliers"], features["query_coverage"],
                             features["db_coverage"]])
        return model.gamma(x, valid=x[:, 0] > 0)

    def per_query(cands):  # one vectorised coverage pass per image size
        return gamma(query_features([q for q, _ in cands], [d for _, d in cands], (640, 480),
                                    [(640, 480)] * len(cands)))

    def per_candidate(cands):  # the baseline: every coverage on its own
        rows = [candidate_features(q, d, (640, 480), (640, 480)) for q, d in cands]
        return gamma({k: np.array([r[k] for r in rows]) for k in rows[0]})

    timed = {"inliers": inliers_only, "features_and_gamma": per_query,
             "features_and_gamma_per_candidate": per_candidate}
    results = {"source": str(args.run) if args.run else "synthetic inlier counts",
               **{f"{k}_ms_per_query": 1000 * time_per_query(queries, fn, args.repeats)
                  for k, fn in timed.items()},
               "mean_inliers": float(np.mean([len(q) for c in queries for q, _ in c]))}
    labels = {"inliers": "inlier count", "features_and_gamma": "features + γ",
              "features_and_gamma_per_candidate": "  one candidate a call"}
    print(f"{'score':24s} {'ms per query (10 candidates)':>30s}")
    for key, label in labels.items():
        print(f"{label:24s} {results[f'{key}_ms_per_query']:30.4f}")
    print(f"(mean inliers per candidate: {results['mean_inliers']:.0f})")
    args.out.write_text(json.dumps(results, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
