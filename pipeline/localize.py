"""`trustloc localize DATASET --out RUN`: the top-k candidates of every query, InLoc's
inlier-count choice, and (with ground truth) RUN/metrics.json."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import h5py

from localizer import localize as localizer_stage
from localizer.candidate import read_candidates, read_timings
from localizer.pose import atomic_write_text, write_poses
from verification import verify

from .datasets import load_dataset
from .evaluate import localization_metrics, pick_by_inliers, pick_by_score

logger = logging.getLogger("pipeline")

RUN_INFO = "run.json"


def main(dataset: str | Path, out: str | Path, top_k: int = 10, conf: str = "default",
         format: str | None = None, pv: bool = False,  # noqa: A002
         pv_conf: str = "default") -> dict:
    """Localize all queries of `dataset` into `out` (and verify every candidate with `pv`);
    returns the metrics (empty without ground truth)."""
    if conf not in localizer_stage.confs:
        raise ValueError(f"unknown localizer conf {conf!r}; choose one of "
                         f"{', '.join(localizer_stage.confs)}")
    data = load_dataset(dataset, format)
    if pv:
        verify.check_dense_model(data)  # fail before any work
    out = Path(out)
    path = localizer_stage.main(data, out, conf=conf, top_k=top_k)
    run_info = {"dataset": str(Path(dataset).resolve()), "format": format, "conf": conf,
                "top_k": top_k, "pv": pv}
    atomic_write_text(out / RUN_INFO, json.dumps(run_info, indent=1))
    with h5py.File(path, "r") as h5:
        names = data.query_names()
        candidates = {q: read_candidates(h5, q) for q in names}
        timings = {q: read_timings(h5, q) for q in names}
    chosen = {q: c.pose for q in names if (c := pick_by_inliers(candidates[q]))}
    write_poses(out / "results_inliers.txt", chosen)
    by_pv = None
    if pv:
        pv_path = verify.main(data, candidates, out, conf=pv_conf)
        by_pv = {}
        for q in names:
            scores = verify.read_scores(pv_path, q)
            timings[q]["pv"] = read_pv_time(pv_path, q)
            if (c := pick_by_score(candidates[q], scores)) is not None:
                by_pv[q] = c.pose
        write_poses(out / "results_pv.txt", by_pv)
    truth = {q: p for q in names if (p := data.query_pose(q)) is not None}
    if not truth:
        logger.info("no ground truth: wrote candidates and results only")
        return {}
    metrics = localization_metrics({q: candidates[q] for q in truth}, truth,
                                   data.database_pose, timings, by_pv)
    atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=1))
    acc = metrics["accuracy"]
    logger.info("accuracy at 1 m, 10°: oracle %.1f%%, most inliers %.1f%%",
                100 * acc["oracle"]["1.0m_10deg"], 100 * acc["inliers"]["1.0m_10deg"])
    return metrics


def read_pv_time(path: Path, query: str) -> float:
    with h5py.File(path, "r") as h5:
        return float(h5[query].attrs["time_pv"])
