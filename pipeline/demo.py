"""`trustloc demo`: the built-in synthetic default building, end to end as far as the
pipeline exists: make the building, localize every query (top-10 candidates, InLoc's
most-inliers choice) and print the accuracy. The confidence and pose-verification stages are
not built yet, and the demo says so rather than pretending."""

from __future__ import annotations

import logging
from pathlib import Path

from . import localize
from .datasets import load_dataset
from .synthetic import generate

logger = logging.getLogger("pipeline")


def main(out: str | Path = "outputs/demo", size: str = "default", seed: int = 0) -> dict:
    out = Path(out)
    data_dir = out / f"synthetic_{size}_seed{seed}"
    if (data_dir / "dataset.json").is_file():
        logger.info("reusing the building already in %s", data_dir)
    else:
        generate.main(data_dir, size=size, seed=seed, overwrite=True)
    dataset = load_dataset(data_dir)
    run = out / "run"
    metrics = localize.main(data_dir, run)
    print(f"trustloc demo: synthetic {size} building (seed {seed}) in {data_dir}")
    print(f"  {len(dataset.database_names())} database images, {len(dataset.query_names())} "
          f"queries, {len(dataset.unmapped_queries)} of them in the unmapped wing")
    print("  retrieval recall@1/5/10: " + " / ".join(
        f"{100 * metrics['retrieval_recall'][k]:.0f}%" for k in ("1", "5", "10")))
    print(f"  {'accuracy (10°)':16s} {'0.25 m':>7s} {'0.5 m':>7s} {'1.0 m':>7s} {'1.5 m':>7s}")
    for ranking in ("oracle", "inliers"):
        row = metrics["accuracy"][ranking]
        print(f"  {ranking:16s} " + " ".join(f"{100 * v:6.1f}%" for v in row.values()))
    total = sum(metrics["timing_s_per_query"].values())
    print(f"  time per query: {1000 * total:.0f} ms")
    print(f"  candidates, results_inliers.txt and metrics.json are in {run}")
    print("  (confidence and pose verification are not implemented yet)")
    return metrics
