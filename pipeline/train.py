"""`trustloc train RUN --out MODEL.json`: fit the confidence model on a run's training split
of the extended dataset (paper, Section 5): the paper's logistic regression (MODEL.json), or
`--kind boosted`, gradient-boosted trees calibrated on grouped folds (MODEL.skops)."""

from __future__ import annotations

import logging
from pathlib import Path

from confidence.boosted import SUFFIX as BOOSTED_SUFFIX
from confidence.compare import MODEL_KINDS, fit_model, make_model
from confidence.model import ConfidenceModel
from confidence.table import extended, gamma_of, rerank, split_by_query
from core.errors import DataError

from .runs import run_table

logger = logging.getLogger("pipeline")


def load_extended(run: str | Path):
    dataset, table = run_table(run)
    if table.t_err is None:
        raise DataError(f"{run}: the run's dataset has no ground truth to train on")
    return dataset, extended(table)


def main(run: str | Path, out: str | Path, features: str = "full",
         threshold: tuple[float, float] = (1.0, 10.0), split_seed: int = 0,
         test_share: float = 0.25, kind: str = "logistic") -> ConfidenceModel:
    if kind not in MODEL_KINDS:
        raise ValueError(f"--kind must be one of {', '.join(MODEL_KINDS)}, not {kind!r}")
    suffix = BOOSTED_SUFFIX if kind == "boosted" else ".json"
    if Path(out).suffix != suffix:
        raise ValueError(f"--out {out}: a {kind} model is written as {suffix}")
    dataset, table = load_extended(run)
    train, _ = split_by_query(table, test_share, split_seed, queries=dataset.query_names())
    model = fit_on(table.subset(train), features, threshold, kind)
    _gate_curve(model, table.subset(train), threshold)
    model.describe_training(run=str(Path(run).resolve()), split_seed=split_seed,
                            test_share=test_share,
                            num_queries=int(len(table.subset(train).queries)))
    model.save(out)
    logger.info("trained %s on %d candidates of %d queries (%d correct); wrote %s",
                "+".join(model.features_), model.training_["num_candidates"],
                model.training_["num_queries"], model.training_["num_correct"], out)
    return model


def fit_on(table, features: str | tuple[str, ...], threshold,
           kind: str = "logistic") -> ConfidenceModel:
    labels = table.labels(*threshold)
    if labels.all() or not labels.any():
        raise DataError(f"all {len(labels)} training candidates are "
                        f"{'correct' if labels.any() else 'wrong'} at {threshold[0]} m, "
                        f"{threshold[1]}°: a confidence model needs both")
    return fit_model(make_model(features, kind, tuple(threshold)), table, features, threshold)


def _gate_curve(model: ConfidenceModel, train, threshold) -> None:
    """Each training query's reranked choice: its γ and whether it is correct."""
    gamma = gamma_of(model, train)
    rows = rerank(train, gamma)
    model.set_gate_curve(gamma[rows], train.labels(*threshold)[rows] & train.valid[rows])
