"""`trustloc train RUN --out MODEL.json`: fit the confidence model on a run's training split
of the extended dataset (paper, Section 5): the paper's logistic regression (MODEL.json), or
`--kind boosted`, gradient-boosted trees calibrated on grouped folds (MODEL.skops)."""

from __future__ import annotations

import logging
from pathlib import Path

from confidence.boosted import SUFFIX as BOOSTED_SUFFIX
from confidence.compare import GATE_METHODS, MODEL_KINDS, fit_gate_model, fit_model, make_model
from confidence.model import ConfidenceModel, file_digest
from confidence.table import TEST_SHARE, extended, gamma_of, rerank, split_by_query
from core.errors import DataError

from .runs import recorded_pv_conf, run_table

logger = logging.getLogger("pipeline")


def load_extended(run: str | Path):
    dataset, table = run_table(run)
    if table.t_err is None:
        raise DataError(f"{run}: the run's dataset has no ground truth to train on")
    return dataset, extended(table)


def main(run: str | Path, out: str | Path, features: str = "full",
         threshold: tuple[float, float] = (1.0, 10.0), split_seed: int = 0,
         test_share: float = TEST_SHARE, kind: str = "logistic",
         gate_out: str | Path | None = None,
         gate_method: str = "recalibrate") -> ConfidenceModel:
    """Fit the ranker (OUT); with `gate_out`, also a gate model fitted on each training
    query's candidate chosen by the ranker (what the gate sees; `gate_method` as in
    `confidence.compare.fit_gate_model`), bound to OUT."""
    if kind not in MODEL_KINDS:
        raise ValueError(f"--kind must be one of {', '.join(MODEL_KINDS)}, not {kind!r}")
    if not 0 <= test_share < 1:
        raise ValueError(f"--test-share must be in [0, 1), not {test_share}")
    if gate_method not in GATE_METHODS:
        raise ValueError(f"--gate-method must be one of {', '.join(GATE_METHODS)}, not "
                         f"{gate_method!r}")
    suffix = ".json" if kind == "logistic" else BOOSTED_SUFFIX
    for option, path in (("--out", out), ("--gate-out", gate_out)):
        if path is not None and Path(path).suffix != suffix:
            raise ValueError(f"{option} {path}: a {kind} model is written as {suffix}")
    if gate_out is not None and Path(gate_out).resolve() == Path(out).resolve():
        raise ValueError("--gate-out must be another file than --out")
    dataset, table = load_extended(run)
    rows, _ = split_by_query(table, test_share, split_seed, queries=dataset.query_names())
    train = table.subset(rows)
    where = {"run": str(Path(run).resolve()), "split_seed": split_seed,
             "test_share": test_share, "num_queries": int(len(train.queries))}
    model = fit_on(train, features, threshold, kind)
    if "pv" in model.features_:  # which verifier's scores its PV feature learnt
        where["pv_conf"] = recorded_pv_conf(run)
    _gate_curve(model, train, threshold)
    model.describe_training(**where)
    gate = None
    if gate_out is not None:  # fitted before anything is written: a failure leaves no file
        gate = fit_gate_model(model, train, kind, threshold, method=gate_method)
        if gate is None:
            raise DataError(f"{run}: the ranker's choices on the training queries are all "
                            "right or all wrong; a gate model needs both")
    model.save(out)
    logger.info("trained %s on %d candidates of %d queries (%d correct); wrote %s",
                "+".join(model.features_), model.training_["num_candidates"],
                model.training_["num_queries"], model.training_["num_correct"], out)
    if gate is not None:
        gate.describe_training(**where, ranker=str(Path(out).resolve()),
                               ranker_sha256=file_digest(out))
        gate.save(gate_out)
        logger.info("gate model fitted on the %d training queries' chosen candidates (%d "
                    "right); wrote %s", gate.training_["num_candidates"],
                    gate.training_["num_correct"], gate_out)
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
