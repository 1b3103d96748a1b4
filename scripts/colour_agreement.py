"""The colour check (`verification.colour`, `--pv-conf colour`) of every candidate of a
localized run, against the inlier count ("Colour agreement" in docs/results.md): the database
image's RGB-D, sampled every STEP px, projected into the query at each candidate's pose; its
score is the share of the samples in view whose chroma agrees with the query pixel's.

    python scripts/colour_agreement.py DATASET RUN [--step 8] [--max-t 1.0] [--out FILE.json]

Prints, for the most-inliers candidate of each query, the score's median for right, wrong
mapped and unmapped queries and its ROC AUC against the inlier count's; the same AUCs over
every candidate; the accuracy of choosing each query's candidate by it, by the inlier count
and by PV (where RUN has PV scores).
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
MAX_R_DEG = 10.0


def score_run(dataset, run: Path, step: int, max_t: float) -> list[dict]:
    import h5py

    from core.pose import pose_error
    from localizer.candidate import read_candidates
    from verification.colour import confs, make_check

    check, samples = make_check(dataset, **{**confs["colour"], "step": step})
    pv = {}
    if (run / "queries.jsonl").is_file():
        for row in map(json.loads, (run / "queries.jsonl").open()):
            pv[row["query"]] = {c["rank"]: c.get("pv") for c in row["candidates"]}
    unmapped, rows = set(dataset.unmapped_queries), []
    with h5py.File(run / "candidates.h5", "r") as h5:
        for query in dataset.query_names():
            posed = [c for c in read_candidates(h5, query) if c.pose is not None]
            if not posed:
                continue
            camera, truth = dataset.query_camera(query), dataset.query_pose(query)
            image = dataset.query_image(query)
            for c in posed:
                start = time.perf_counter()
                score = check.score(image, camera, c.pose, samples.renderer_for(c.db_name)).score
                t_err, r_err = pose_error(c.pose, truth)
                rows.append({"query": query, "rank": c.rank, "inliers": c.num_inliers,
                             "colour": score, "seconds": time.perf_counter() - start,
                             "pv": pv.get(query, {}).get(c.rank), "unmapped": query in unmapped,
                             "right": bool(t_err <= max_t and r_err <= MAX_R_DEG)})
    return rows


def report(rows: list[dict], num_queries: int) -> dict:
    from sklearn.metrics import roc_auc_score

    by_query: dict[str, list[dict]] = {}
    for row in rows:
        by_query.setdefault(row["query"], []).append(row)

    def accuracy(key) -> float:
        return sum(max(rs, key=key)["right"] for rs in by_query.values()) / num_queries

    finals = [max(rs, key=lambda r: (r["inliers"], -r["rank"])) for rs in by_query.values()]
    right = np.array([f["right"] for f in finals])
    out = {"candidates": len(rows),
           "ms_a_candidate": 1000 * float(np.mean([r["seconds"] for r in rows])),
           "finals_auc": {k: float(roc_auc_score(right, [f[k] for f in finals]))
                          for k in ("colour", "inliers")},
           "every_candidate_auc": {k: float(roc_auc_score([r["right"] for r in rows],
                                                          [r[k] for r in rows]))
                                   for k in ("colour", "inliers")},
           "finals_median_colour": {}, "accuracy": {
               "inliers": accuracy(lambda r: (r["inliers"], -r["rank"])),
               "colour": accuracy(lambda r: (r["colour"], r["inliers"])),
               "oracle": sum(any(r["right"] for r in rs) for rs in by_query.values())
               / num_queries}}
    if any(r["pv"] is not None for r in rows):
        out["accuracy"]["pv"] = accuracy(lambda r: (r["pv"] if r["pv"] is not None else -1e9,
                                                    -r["rank"]))
    for name, keep in (("right", lambda f: f["right"]),
                       ("wrong mapped", lambda f: not f["right"] and not f["unmapped"]),
                       ("unmapped", lambda f: f["unmapped"])):
        values = [f["colour"] for f in finals if keep(f)]
        out["finals_median_colour"][name] = float(np.median(values)) if values else None
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("dataset", type=Path)
    parser.add_argument("run", type=Path)
    parser.add_argument("--step", type=int, default=8, help="database pixels between samples")
    parser.add_argument("--max-t", type=float, default=1.0, help="right within this many m")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    import logging

    logging.disable(logging.INFO)
    from pipeline.datasets import load_dataset

    dataset = load_dataset(args.dataset)
    result = report(score_run(dataset, args.run, args.step, args.max_t),
                    len(dataset.query_names()))
    print(f"{result['candidates']} candidates, {result['ms_a_candidate']:.1f} ms each")
    print("most-inliers finals: ROC AUC colour {colour:.3f}, inliers {inliers:.3f}".format(
        **result["finals_auc"]))
    print("every candidate: ROC AUC colour {colour:.3f}, inliers {inliers:.3f}".format(
        **result["every_candidate_auc"]))
    print("median colour agreement: " + ", ".join(
        f"{k} {v:.3f}" for k, v in result["finals_median_colour"].items() if v is not None))
    print(f"accuracy (right within {args.max_t} m, {MAX_R_DEG:g}°): " + ", ".join(
        f"{k} {100 * v:.1f}%" for k, v in result["accuracy"].items()))
    if args.out:
        args.out.write_text(json.dumps(result, indent=1))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
