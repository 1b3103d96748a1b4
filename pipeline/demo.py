"""`trustloc demo`: the built-in synthetic default building end to end — make the building,
localize every query with pose verification, train the confidence model on the training
split, evaluate it on the held-out split, and print the inlier count against γ, with and
without PV. The full report (report.md, metrics.json, figures) is written under OUT."""

from __future__ import annotations

import logging
import os
from pathlib import Path

from . import benchmark, localize
from .datasets import load_dataset
from .synthetic import generate

logger = logging.getLogger("pipeline")


def main(out: str | Path = "outputs/demo", size: str = "default", seed: int = 0,
         jobs: int | None = None) -> dict:
    """`jobs`: processes for the per-query localization and PV (default: every core this
    process may use); the results are the same for any number."""
    out = Path(out)
    jobs = jobs or len(os.sched_getaffinity(0))
    data_dir = out / f"synthetic_{size}_seed{seed}"
    if (data_dir / "dataset.json").is_file():
        logger.info("reusing the building already in %s", data_dir)
    else:
        generate.main(data_dir, size=size, seed=seed, overwrite=True, jobs=min(2, jobs))
    dataset = load_dataset(data_dir)
    m = benchmark.main(data_dir, out, pv=True, jobs=jobs)
    loc = m["localization"]

    def pct(v):
        return "   —  " if v is None else f"{100 * v:5.1f}%"

    print(f"\ntrustloc demo: synthetic {size} building (seed {seed}) in {data_dir}")
    print(f"  {len(dataset.database_names())} database images, {len(dataset.query_names())} "
          f"queries ({len(dataset.unmapped_queries)} in the unmapped wing); "
          f"{m['num_test_queries']} held out for testing")
    at_1m = {k: pct(v["1.0m_10deg"]) for k, v in loc["accuracy"].items()}
    print(f"  all queries, accuracy at 1 m, 10°: oracle {at_1m['oracle']}, most inliers "
          f"{at_1m['inliers']}, best PV {at_1m['pv']}")
    print(f"\n  {'held-out queries':28s} {'inlier count':>12s} {'γ':>8s}")
    print(f"  {'PR-AUC, extended set':28s} {pct(m['auc']['extended']['inliers']):>12s} "
          f"{pct(m['auc']['extended']['confidence']):>8s}")
    print(f"  {'PR-AUC, best candidates':28s} {pct(m['auc']['best']['inliers']):>12s} "
          f"{pct(m['auc']['best']['confidence']):>8s}")
    acc = m["accuracy_test"]
    print(f"  {'accuracy without PV':28s} {pct(acc['no_pv']['inliers']):>12s} "
          f"{pct(acc['no_pv']['confidence']):>8s}")
    print(f"  {'accuracy with PV (PV vs γ+PV)':28s} {pct(acc['pv']['pv']):>12s} "
          f"{pct(acc['pv']['confidence+pv']):>8s}")
    gate = m["gate"]
    print(f"  gate at precision {gate['target_precision']}: accepts "
          f"{pct(gate['accepted_fraction'])} of queries, {pct(gate['precision'])} of them "
          f"correct{benchmark.precision_counts(gate)}")
    total = sum(v for k, v in m["timing_s_per_query"].items() if k != "pv")
    print(f"  time per query: localization {1000 * total:.0f} ms, PV "
          f"{1000 * m['timing_s_per_query'].get('pv', 0):.0f} ms"
          + (f" (in each of {jobs} processes sharing the cores)" if jobs > 1 else ""))
    final = localize.main(data_dir, out / "run", pv=True, model=out / "model.json",
                          target_precision=benchmark.TARGET_PRECISION, jobs=jobs)
    print(f"  final gated poses (localize --model, every query): {out / 'run' / 'results.txt'}"
          f" (accepted), results_all.txt, queries.jsonl; accuracy of γ's choice "
          f"{pct(final['accuracy']['confidence']['1.0m_10deg'])}")
    print(f"\n  report: {out / 'report.md'}")
    print(f"  the held-out queries one by one: {m['site']}")
    return m
