"""Colour agreement at a candidate pose, measured on a localized run (a one-off measurement of
a cue trustloc does not use yet; the README's "Colour agreement"). SIFT, RootSIFT and DensePV
see no colour. The database image's RGB-D, sampled every STEP px, is projected into the query
at each candidate's pose; its score is the share of the samples landing in the image whose
chroma (r, g over r + g + b) is within 0.03 of the query pixel's.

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
MAX_CHROMA_GAP = 0.03
MIN_SAMPLES = 20
MAX_R_DEG = 10.0


def chroma(rgb: np.ndarray) -> np.ndarray:
    rgb = rgb.astype(np.float32) + 1.0
    return rgb[..., :2] / rgb.sum(-1, keepdims=True)


class DatabaseSamples:
    """Each database image's 3D points and chroma every `step` px (those with depth)."""

    def __init__(self, dataset, step: int) -> None:
        self.dataset, self.step, self._cache = dataset, step, {}

    def __getitem__(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        if name not in self._cache:
            xyz = self.dataset.database_xyz(name)[::self.step, ::self.step].reshape(-1, 3)
            rgb = self.dataset.database_image(name)[::self.step, ::self.step].reshape(-1, 3)
            has_3d = np.isfinite(xyz).all(axis=1)
            self._cache[name] = (xyz[has_3d].astype(np.float64), chroma(rgb[has_3d]))
        return self._cache[name]


def agreement(candidate, query_chroma: np.ndarray, camera, samples: DatabaseSamples) -> float:
    xyz, db_chroma = samples[candidate.db_name]
    in_camera = candidate.pose.transform(xyz)
    front = in_camera[:, 2] > 0.1
    pixels = camera.project(in_camera[front])
    inside = ((pixels[:, 0] >= 0) & (pixels[:, 1] >= 0) & (pixels[:, 0] < camera.width - 1)
              & (pixels[:, 1] < camera.height - 1))
    if inside.sum() < MIN_SAMPLES:
        return 0.0
    ij = np.rint(pixels[inside]).astype(int)
    gap = np.abs(query_chroma[ij[:, 1], ij[:, 0]] - db_chroma[front][inside]).sum(axis=1)
    return float(np.mean(gap < MAX_CHROMA_GAP))


def score_run(dataset, run: Path, step: int, max_t: float) -> list[dict]:
    import h5py

    from core.pose import pose_error
    from localizer.candidate import read_candidates

    pv = {}
    if (run / "queries.jsonl").is_file():
        for row in map(json.loads, (run / "queries.jsonl").open()):
            pv[row["query"]] = {c["rank"]: c.get("pv") for c in row["candidates"]}
    samples, unmapped, rows = DatabaseSamples(dataset, step), set(dataset.unmapped_queries), []
    with h5py.File(run / "candidates.h5", "r") as h5:
        for query in dataset.query_names():
            posed = [c for c in read_candidates(h5, query) if c.pose is not None]
            if not posed:
                continue
            camera, truth = dataset.query_camera(query), dataset.query_pose(query)
            query_chroma = chroma(dataset.query_image(query))
            for c in posed:
                start = time.perf_counter()
                score = agreement(c, query_chroma, camera, samples)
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
