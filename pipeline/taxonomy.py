"""Why the most-inliers pose is wrong: a failure taxonomy of a run, and the inlier count's
own figures on it (no confidence model, no PV: what the synthetic building is calibrated on).

Every query whose most-inliers pose is wrong at the threshold falls into one class, checked in
this order:
- `unmapped`: the query stands where no database image sees (any pose is wrong);
- `few_inliers`: fewer than 15 inliers: a guess, not an alias, whatever its angle (a 5-inlier
  pose off by 90° is no twin);
- `other_floor_twin`: the pose is off by about a whole number of floors straight up or down
  (within 0.5 m, under 1 m sideways) with the rotation right (< 2°): the same view upstairs;
- `rotational_twin`: the rotation is off by 90° or 180° (within 5°): a room that looks alike
  turned;
- `other`.
Writes OUT/taxonomy.json and OUT/taxonomy_<class>.png mosaics (query | wrong database image |
right database image, a row per example).
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from confidence import metrics as cm
from confidence.table import CandidateTable, extended, rerank
from core.errors import DataError
from core.jsonfile import write_json
from core.pose import Pose, is_correct, pose_error
from localizer.candidate import Candidate, pick_by_inliers

from .runs import candidate_table, open_run, read_run_candidates

logger = logging.getLogger("pipeline")

CLASSES = ("unmapped", "few_inliers", "other_floor_twin", "rotational_twin", "other")
TWINS = ("other_floor_twin", "rotational_twin")
FLOOR_HEIGHT = 3.6  # the synthetic building's (pipeline.synthetic.building.FLOOR_HEIGHT)
MIN_INLIERS = 15
TILE = (320, 240)  # width, height of one image in a mosaic


@dataclass(frozen=True)
class Failure:
    """A query whose most-inliers pose is wrong, with the best right candidate if any."""

    query: str
    kind: str
    t_err_m: float
    r_err_deg: float
    inliers: int
    db_name: str
    right_inliers: int | None
    right_db_name: str | None


def classify(estimate: Pose, truth: Pose, inliers: int, unmapped: bool,
             floor_height: float = FLOOR_HEIGHT) -> str:
    """The class of one wrong pose (see the module's docstring)."""
    if unmapped:
        return "unmapped"
    if inliers < MIN_INLIERS:
        return "few_inliers"
    _, r_err = pose_error(estimate, truth)
    offset = estimate.center - truth.center
    floors = round(abs(offset[2]) / floor_height)
    if (floors >= 1 and abs(abs(offset[2]) - floors * floor_height) < 0.5
            and math.hypot(offset[0], offset[1]) < 1.0 and r_err < 2.0):
        return "other_floor_twin"
    if min(abs(r_err - 90.0), abs(r_err - 180.0)) <= 5.0:
        return "rotational_twin"
    return "other"


def failures(candidates: dict[str, list[Candidate]], truth: dict[str, Pose],
             unmapped: frozenset[str] | set[str], threshold: tuple[float, float] = (1.0, 10.0),
             floor_height: float = FLOOR_HEIGHT) -> list[Failure]:
    """Every query with a most-inliers pose that is wrong at `threshold`, classified."""
    out = []
    for query in sorted(candidates):
        chosen = pick_by_inliers(candidates[query])
        if chosen is None or is_correct(chosen.pose, truth[query], *threshold):
            continue
        right = [c for c in candidates[query]
                 if c.pose is not None and is_correct(c.pose, truth[query], *threshold)]
        best_right = max(right, key=lambda c: c.num_inliers, default=None)
        t_err, r_err = pose_error(chosen.pose, truth[query])
        out.append(Failure(
            query, classify(chosen.pose, truth[query], chosen.num_inliers, query in unmapped,
                            floor_height),
            float(t_err), float(r_err), int(chosen.num_inliers), chosen.db_name,
            None if best_right is None else int(best_right.num_inliers),
            None if best_right is None else best_right.db_name))
    return out


def inlier_baseline(table: CandidateTable, threshold: tuple[float, float]) -> dict:
    """The inlier count as the confidence: PR-AUC and AP on the extended and best-candidate
    sets, and the accuracy of the most-inliers pose beside the oracle's, over all queries."""
    ext = extended(table)
    labels = ext.labels(*threshold)
    score = ext.features["inliers"]
    best = rerank(ext, score)
    full_labels = table.labels(*threshold) & table.valid
    chosen = rerank(table, table.features["inliers"])
    num_queries = len(table.queries)
    return {
        "pr_auc": {"best": cm.pr_auc(score[best], labels[best]),
                   "extended": cm.pr_auc(score, labels)},
        "average_precision": {"best": cm.average_precision(score[best], labels[best]),
                              "extended": cm.average_precision(score, labels)},
        "accuracy": {"inliers": float(full_labels[chosen].sum() / num_queries),
                     "oracle": float(len(set(table.query[full_labels])) / num_queries)},
    }


def summarize(found: list[Failure], table: CandidateTable, unmapped, threshold) -> dict:
    """Counts by class, the twins' share of the mapped queries' failures, and how often a
    wrong pose has more inliers than the median right most-inliers pose."""
    mapped = [f for f in found if f.kind != "unmapped"]
    chosen = rerank(table, table.features["inliers"])
    right = chosen[(table.labels(*threshold) & table.valid)[chosen]]
    median_right = float(np.median(table.features["inliers"][right])) if len(right) else None
    many = [f for f in mapped if median_right is not None and f.inliers > median_right]
    counts = {k: sum(f.kind == k for f in found) for k in CLASSES}
    return {
        "threshold": list(threshold),
        "num_queries": len(table.queries),
        "num_unmapped_queries": len(set(unmapped) & set(table.query)),
        "num_wrong": len(found), "num_wrong_mapped": len(mapped),
        "counts": counts,
        "twin_share_of_mapped_wrong": (sum(counts[k] for k in TWINS) / len(mapped)
                                       if mapped else None),
        "median_inliers_right": median_right,
        "many_inliers_wrong_share": len(many) / len(mapped) if mapped else None,
        "baseline": inlier_baseline(table, threshold),
    }


def _tile(image: np.ndarray | None, label: str) -> np.ndarray:
    w, h = TILE
    if image is None:
        tile = np.full((h, w, 3), 60, np.uint8)
    else:
        tile = cv2.resize(np.ascontiguousarray(image[..., :3]), (w, h),
                          interpolation=cv2.INTER_AREA)
    cv2.putText(tile, label[:40], (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 0), 1)
    return tile


def mosaic(dataset, examples: list[Failure]) -> np.ndarray:
    """Rows of query | wrong database image | right database image (grey where none)."""
    rows = []
    for f in examples:
        right = dataset.database_image(f.right_db_name) if f.right_db_name else None
        rows.append(np.hstack([
            _tile(dataset.query_image(f.query), f"{f.query} ({f.kind})"),
            _tile(dataset.database_image(f.db_name),
                  f"wrong {f.inliers} inl, {f.t_err_m:.1f} m {f.r_err_deg:.0f} deg"),
            _tile(right, f"right {f.right_inliers} inl" if right is not None else "no right"),
        ]))
    return np.vstack(rows)


def main(run: str | Path, out: str | Path | None = None, dataset: str | Path | None = None,
         threshold: tuple[float, float] = (1.0, 10.0), examples: int = 4,
         floor_height: float = FLOOR_HEIGHT) -> dict:
    """The taxonomy of `run` (on its own dataset, or `dataset`, which must be the same
    inputs); writes OUT/taxonomy.json and the mosaics (OUT defaults to RUN/taxonomy)."""
    run = Path(run)
    out = Path(out) if out is not None else run / "taxonomy"
    data, _ = open_run(run, dataset)
    queries = data.query_names()
    candidates = read_run_candidates(run, queries)
    truth = {q: data.query_pose(q) for q in queries}
    if any(p is None for p in truth.values()):
        raise DataError(f"{run}: the run's dataset has no ground truth for every query")
    found = failures(candidates, truth, data.unmapped_queries, threshold, floor_height)
    table = candidate_table(data, candidates, candidate_set=False)  # it reads the inliers
    result = summarize(found, table, data.unmapped_queries, threshold)
    result["failures"] = [asdict(f) for f in found]
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "taxonomy.json", result)
    for kind in CLASSES:
        chosen = [f for f in found if f.kind == kind][:examples]
        if chosen:
            image = mosaic(data, chosen)
            cv2.imwrite(str(out / f"taxonomy_{kind}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    logger.info("failure taxonomy of %s: %s", run, result["counts"])
    return result


def report(t: dict) -> str:
    """The taxonomy as a Markdown section (for `benchmark`'s report)."""
    b = t["baseline"]
    share = t["twin_share_of_mapped_wrong"]
    many = t["many_inliers_wrong_share"]
    lines = ["## Why the most-inliers pose is wrong (failure taxonomy)", "",
             f"{t['num_wrong']} of {t['num_queries']} queries have a wrong most-inliers pose "
             f"at {t['threshold'][0]} m, {t['threshold'][1]}° ({t['num_wrong_mapped']} of "
             "them mapped).", "", "| class | queries |", "| --- | --- |"]
    lines += [f"| {k} | {v} |" for k, v in t["counts"].items()]
    lines += ["", f"Twins are {'—' if share is None else f'{100 * share:.0f}%'} of the mapped "
              f"queries' failures; {'—' if many is None else f'{100 * many:.0f}%'} of those "
              "have more inliers than the median right pose. The inlier count alone: "
              f"best-candidate PR-AUC {_pct(b['pr_auc']['best'])}, extended "
              f"{_pct(b['pr_auc']['extended'])}; most-inliers accuracy "
              f"{_pct(b['accuracy']['inliers'])}, oracle {_pct(b['accuracy']['oracle'])}.", ""]
    return "\n".join(lines)


def _pct(value) -> str:
    return "—" if value is None else f"{100 * value:.1f}%"
