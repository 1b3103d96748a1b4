"""`trustloc calibrate RUN --model M --out M2`: recalibrate a confidence model on labelled
queries of the dataset it will be used on.

The inlier count of a right pose depends on resolution, texture and the feature conf, so a
model trained on synthetic buildings ranks real frames well but says the wrong
probabilities. Recalibration keeps the ranking and maps γ to the rate of right final poses
observed on `--queries N` labelled queries of RUN (drawn with `--seed`; default all):
Platt scaling (`sigmoid`, two parameters, enough with ~20 queries) or `isotonic` (~100).
A labelled query's ground truth labels every one of its candidates, not only its final
pose: `--on candidates` (the default) fits the map on all of them (about ten labels a query,
most of the wrong ones among them), `--on finals` on the final poses alone. On real 7-Scenes
frames with 20 labelled queries the first halves the distance to a calibrated γ (docs/results.md).
The rest of the run's queries measure it, on their final poses (what the gate sees): M2
records the expected calibration error before and after on them. M2 is M with the map (and
its gate curve mapped too).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from confidence import metrics as cm
from confidence.model import load_model
from confidence.table import CandidateTable, gamma_of
from confidence.validation import finals
from core.errors import DataError

from .runs import check_model_for_run, run_table

logger = logging.getLogger("pipeline")

MIN_QUERIES = 10
FIT_ON = ("candidates", "finals")


def main(run: str | Path, model_path: str | Path, out: str | Path, method: str = "sigmoid",
         queries: int | None = None, seed: int = 0, on: str = "candidates"):
    """Recalibrate the model at `model_path` on `queries` labelled queries of `run` (fitted
    on every posed candidate of theirs, or `on="finals"` on their final poses); write it to
    `out` (same kind and suffix); returns the recalibrated model."""
    if on not in FIT_ON:
        raise ValueError(f"--on must be one of {', '.join(FIT_ON)}, got {on!r}")
    if Path(out).suffix != Path(model_path).suffix:
        raise ValueError(f"--out {out}: the recalibrated model keeps the model's file type "
                         f"({Path(model_path).suffix})")
    model = load_model(model_path)
    check_model_for_run(model_path, model, run)
    _, table = run_table(run)
    if table.t_err is None:
        raise DataError(f"{run}: the run's dataset has no ground truth to calibrate on")
    raw = gamma_of(model, table, recalibrated=False)  # what a map is fitted on: it replaces
    every = np.where(table.valid, model.recalibrate(raw), 0.0)
    # each query's final pose: its γ now, and before any map (what the new map is applied to)
    query, gamma, correct, _ = finals(table, every, model.threshold_)
    raw_final = finals(table, every, model.threshold_, raw)[1]
    names = np.unique(query)
    count = len(names) if queries is None else queries
    if not MIN_QUERIES <= count <= len(names):
        raise ValueError(f"--queries must be between {MIN_QUERIES} and the run's "
                         f"{len(names)} queries, got {count}")
    labelled = np.random.default_rng(seed).choice(names, count, replace=False)
    chosen = np.isin(query, labelled)
    before = gamma[~chosen]
    fit_recalibration(model, table, raw, labelled, model.threshold_, method, on)
    after = model.recalibrate(raw_final[~chosen])
    report = {"run": str(Path(run).resolve()), "method": method, "on": on,
              "num_queries": int(count), "seed": seed, "num_measured": int((~chosen).sum())}
    if (~chosen).any():
        report["ece_before"] = cm.reliability(before, correct[~chosen])["ece"]
        report["ece_after"] = cm.reliability(after, correct[~chosen])["ece"]
    model.describe_training(recalibration=report)
    model.save(out)
    logger.info("recalibrated %s on %d queries of %s (%s); ECE on the other %d: %s → %s; "
                "wrote %s", model_path, count, run, method, report["num_measured"],
                _fmt(report.get("ece_before")), _fmt(report.get("ece_after")), out)
    return model


def fit_recalibration(model, table: CandidateTable, gamma: np.ndarray, labelled,
                      threshold: tuple[float, float], method: str = "sigmoid",
                      on: str = "candidates") -> None:
    """Set `model`'s recalibration from the `labelled` queries' ground truth at `threshold`:
    every posed candidate of theirs (`on="candidates"`) or their final poses (`"finals"`);
    `gamma` is the model's γ of every candidate of `table` before any recalibration map
    (`gamma_of(..., recalibrated=False)`; the new map replaces the model's)."""
    if on == "finals":
        query, final_gamma, correct, _ = finals(table, gamma, threshold)
        chosen = np.isin(query, labelled)
        model.set_recalibration(final_gamma[chosen], correct[chosen], method)
    else:
        rows = table.valid & np.isin(table.query, labelled)
        model.set_recalibration(gamma[rows], table.labels(*threshold)[rows], method)


def _fmt(value) -> str:
    return "—" if value is None else f"{value:.3f}"
