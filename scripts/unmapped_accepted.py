"""Which unmapped queries does the gate accept, and what do they see? A confidence model of
one feature set (the ranker and its default gate model, `confidence.compare.fit_pair`) is
trained on one run; on each test run the final poses of unmapped queries (a synthetic
building's wing, which no database image shows) whose gate γ reaches γ0 for the target
precision (chosen on the training run's finals, as `bench_confidence_quality.py` does) are
listed with their features, and drawn beside the database image they were localized against.

    python scripts/unmapped_accepted.py --train RUN --test RUN [RUN ...]
        [--features all+projection+plane] [--target 0.9] [--out outputs/unmapped_accepted]

Writes OUT/accepted.json and OUT/accepted.jpg (a row per accepted query: the query, left; the
database image, right); prints one line per accepted query.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

THRESHOLD = (1.0, 10.0)
TILE = (320, 240)
SHOWN = ("inliers", "query_coverage", "db_coverage", "rival_ratio", "agree_count",
         "support_share")


def accepted_unmapped(fitted, gamma0: float, test) -> list[dict]:
    """The unmapped queries of `test` whose final pose the gate accepts at `gamma0`."""
    from confidence.compare import final_with_gate
    from confidence.table import rerank

    queries, gamma, _, unmapped = final_with_gate(test, fitted, THRESHOLD)
    rows = rerank(test, fitted.rank_scores(test))
    return [{"query": str(queries[i]), "db_name": str(test.db_name[rows[i]]),
             "gamma": float(gamma[i]),
             **{k: float(test.features[k][rows[i]]) for k in SHOWN if k in test.features}}
            for i in np.flatnonzero(unmapped & (gamma >= gamma0))]


def pair_image(dataset, found: dict) -> np.ndarray:
    query = dataset.query_image(found["query"])
    database = dataset.database_image(found["db_name"])
    return np.hstack([cv2.resize(np.asarray(im), TILE) for im in (query, database)])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--train", type=Path, required=True)
    parser.add_argument("--test", type=Path, nargs="+", required=True)
    parser.add_argument("--features", default="all+projection+plane")
    parser.add_argument("--target", type=float, default=0.9)
    parser.add_argument("--out", type=Path, default=Path("outputs/unmapped_accepted"))
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    from confidence.compare import fit_pair, gate_training_curve
    from confidence.gate import gate_for_precision
    from pipeline.runs import run_table

    train = run_table(args.train)[1]
    fitted = fit_pair(train, args.features, "logistic", THRESHOLD)
    gamma0 = gate_for_precision(*gate_training_curve(train, fitted, THRESHOLD), args.target)
    found, tiles = {}, []
    for run in args.test:
        dataset, test = run_table(run)
        found[str(run)] = accepted = accepted_unmapped(fitted, gamma0, test)
        num_unmapped = len(dataset.unmapped_queries)
        print(f"{run}: {len(accepted)} of {num_unmapped} unmapped queries accepted at "
              f"γ0 {gamma0:.3f}")
        for a in accepted:
            print("  " + ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}"
                                   for k, v in a.items()))
            tiles.append(pair_image(dataset, a))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "accepted.json").write_text(json.dumps(
        {"train": str(args.train), "features": args.features, "target": args.target,
         "gamma0": gamma0, "accepted": found}, indent=1))
    if tiles:
        image = cv2.cvtColor(np.vstack(tiles), cv2.COLOR_RGB2BGR)
        cv2.imwrite(str(args.out / "accepted.jpg"), image, [cv2.IMWRITE_JPEG_QUALITY, 80])
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
