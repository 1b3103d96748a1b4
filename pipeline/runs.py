"""Reading a localization run back: its dataset, its candidates as a confidence table."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

from confidence.features import query_features
from confidence.table import CandidateTable
from localizer.candidate import Candidate, read_candidates
from localizer.jsonfile import field, read_json_object
from localizer.localize import CANDIDATES, check_inputs
from localizer.pose import pose_error
from verification.verify import PV_FILE, read_scores

from .datasets import Dataset, DatasetError, open_dataset
from .localize import RUN_INFO


class RunError(DatasetError):
    """A run folder that is missing files or was made from another dataset."""


def open_run(run: str | Path) -> tuple[Dataset, dict]:
    run = Path(run)
    info_path = run / RUN_INFO
    if not info_path.is_file():
        raise RunError(f"{info_path}: missing; {run} is not a finished `trustloc localize` run")
    info = read_json_object(info_path, "a run's record", RunError)
    dataset_path = field(info, "dataset", str, info_path, RunError)
    fmt = field(info, "format", (str, type(None)), info_path, RunError, None)
    queries = field(info, "queries", (str, type(None)), info_path, RunError, None)
    field(info, "pv", bool, info_path, RunError, False)
    excluded = field(info, "exclude_database", list, info_path, RunError, [])
    dataset = open_dataset(dataset_path, fmt, queries or None, excluded)
    if not (run / CANDIDATES).is_file():
        raise RunError(f"{run / CANDIDATES}: missing; run `trustloc localize` first")
    check_inputs(dataset, run, dataset.query_names())
    return dataset, info


def read_run_candidates(run: str | Path, queries: list[str]) -> dict[str, list[Candidate]]:
    path = Path(run) / CANDIDATES
    if not path.is_file():
        raise RunError(f"{path}: missing; run `trustloc localize` first")
    with h5py.File(path, "r") as h5:
        missing = [q for q in queries if q not in h5]
        if missing:
            raise RunError(f"{path}: query {missing[0]} (and {len(missing) - 1} more) not "
                           "localized; rerun `trustloc localize` to finish the run")
        return {q: read_candidates(h5, q) for q in queries}


def pv_scores(run: str | Path, queries) -> dict[str, dict[int, float]] | None:
    """rank → PV score per query when the run was verified (RUN/pv.h5), else None."""
    path = Path(run) / PV_FILE
    found = read_scores(path, queries) if path.is_file() else None
    return found[0] if found else None


def run_table(run: str | Path) -> tuple[Dataset, CandidateTable]:
    """A run's dataset and its candidate table, with the PV feature when the run has it."""
    dataset, _ = open_run(run)
    queries = dataset.query_names()
    return dataset, candidate_table(dataset, read_run_candidates(run, queries),
                                    pv=pv_scores(run, queries))


def candidate_table(dataset: Dataset, candidates: dict[str, list[Candidate]],
                    pv: dict[str, dict[int, float]] | None = None) -> CandidateTable:
    """Features of every candidate and, where ground truth exists, its pose errors."""
    rows, feats = [], {"inliers": [], "query_coverage": [], "db_coverage": []}
    inliers_query = []
    t_err, r_err = [], []
    for query in tqdm(sorted(candidates), desc="confidence features", unit="query"):
        camera = dataset.query_camera(query)
        truth = dataset.query_pose(query)
        cands = candidates[query]
        if not cands:  # a failed query (its image could not be read): no rows
            continue
        db_cameras = [dataset.database_camera(c.db_name) for c in cands]
        f = query_features([c.inliers_query for c in cands], [c.inliers_db for c in cands],
                           (camera.width, camera.height),
                           [(d.width, d.height) for d in db_cameras])
        if pv is not None:
            f["pv"] = np.array([float(pv[query].get(c.rank, 0.0)) for c in cands])
            feats.setdefault("pv", [])
        for key in feats:
            feats[key].extend(f[key].tolist())
        for c in cands:
            rows.append((query, c.db_name, c.rank, c.num_correspondences, c.pose is not None))
            inliers_query.append(c.inliers_query)
            if truth is not None:
                t, r = pose_error(c.pose, truth)
                t_err.append(t)
                r_err.append(r)
    query, db_name, rank, corr, has_pose = (np.array(col) for col in zip(*rows, strict=True))
    has_truth = len(t_err) == len(rows)
    unmapped = np.array([q in dataset.unmapped_queries for q in query], dtype=bool)
    return CandidateTable(query.astype(str), db_name.astype(str), rank.astype(int),
                          corr.astype(int), has_pose.astype(bool),
                          {k: np.array(v, np.float64) for k, v in feats.items()},
                          np.array(t_err) if has_truth else None,
                          np.array(r_err) if has_truth else None,
                          {"unmapped": unmapped, "inliers_query": _objects(inliers_query)})


def _objects(arrays: list[np.ndarray]) -> np.ndarray:
    out = np.empty(len(arrays), dtype=object)
    out[:] = arrays
    return out
