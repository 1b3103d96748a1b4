"""`trustloc evaluate RUN --model MODEL.json --out EVAL`: the confidence model against the
inlier count on a run's held-out split (or all of it): PR-AUC and average precision on the
extended and best-candidate sets, AUC by threshold, the ablation, accuracy after reranking,
calibration and the gate. Writes EVAL/metrics.json and PNG plots."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from confidence import metrics as cm
from confidence.features import FEATURE_SETS
from confidence.gate import check_target_precision, gate_for_precision
from confidence.model import ConfidenceModel
from confidence.table import CandidateTable, extended, gamma_of, rerank, test_queries
from localizer.errors import DataError
from localizer.jsonfile import write_json
from localizer.pose import threshold_key

from .localize import RUN_INFO
from .runs import candidate_table, open_run, pv_scores, read_run_candidates
from .train import fit_on

logger = logging.getLogger("pipeline")

AUC_THRESHOLDS = ((1.5, 10.0), (1.0, 10.0), (0.5, 10.0), (0.25, 10.0))
ACCURACY_THRESHOLDS = (0.1, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0)  # the paper's Fig. 7, at 10°


def _scores(table: CandidateTable) -> dict[str, np.ndarray]:
    """The two rankings compared: the inlier count and the evaluated model's γ, which is
    computed once on the whole run and carried by every subset in `extra["gamma"]`."""
    return {"inliers": table.features["inliers"], "confidence": table.extra["gamma"]}


def _aucs(scores: dict[str, np.ndarray], labels: np.ndarray, metric) -> dict:
    return {name: metric(s, labels) for name, s in scores.items()}


def accuracy_after_ranking(table, scores: dict, labels, queries) -> dict:
    out = {}
    for name, score in scores.items():
        rows = rerank(table, score)
        rows = rows[table.valid[rows]]
        out[name] = float(labels[rows].sum() / len(queries)) if len(queries) else None
    correct_queries = set(table.query[labels & table.valid])
    out["oracle"] = float(len(correct_queries) / len(queries)) if len(queries) else None
    return out


def check_output(out: Path, run: Path, overwrite: bool) -> None:
    """An evaluation goes into its own folder: not the run (whose metrics.json it would
    replace), nor a folder holding files it does not write, unless `overwrite`."""
    if overwrite or not out.exists():
        return
    if out.resolve() == run.resolve() or (out / RUN_INFO).exists():
        raise FileExistsError(f"{out}: is a localization run; its metrics.json would be "
                              "replaced; give evaluate its own --out (or --overwrite)")
    foreign = sorted(p.name for p in out.iterdir()
                     if p.name != "metrics.json" and p.suffix != ".png")
    if foreign:
        raise FileExistsError(f"{out}: holds files evaluate does not write ({foreign[0]}"
                              + (f" and {len(foreign) - 1} more" if len(foreign) > 1 else "")
                              + "); choose an empty --out, or --overwrite")


def _warn_if_trained_elsewhere(model: ConfidenceModel, run: Path, split: str) -> None:
    trained_on = model.training_.get("run")
    if split == "test" and trained_on and Path(trained_on) != run.resolve():
        logger.warning("the model was trained on %s, not on %s: its test split here is only a "
                       "share of this run's queries; --split all evaluates on every one",
                       trained_on, run)


def main(run: str | Path, model_path: str | Path, out: str | Path, split: str = "test",
         threshold: tuple[float, float] | None = None, target_precision: float = 0.95,
         plots: bool = True, overwrite: bool = False) -> dict:
    if split not in ("test", "all"):
        raise ValueError(f"--split must be 'test' or 'all', not {split!r}")
    check_target_precision(target_precision)
    run, out = Path(run), Path(out)
    check_output(out, run, overwrite)
    model = ConfidenceModel.load(model_path)
    _warn_if_trained_elsewhere(model, run, split)
    dataset, _ = open_run(run)
    queries = dataset.query_names()
    candidates = read_run_candidates(run, queries)
    start = time.perf_counter()  # the confidence stage: features and γ of every candidate
    full = candidate_table(dataset, candidates, pv=pv_scores(run, queries))
    full.extra["gamma"] = gamma_of(model, full)
    confidence_s = (time.perf_counter() - start) / max(len(queries), 1)
    if full.t_err is None:
        raise DataError(f"{run}: the run's dataset has no ground truth to evaluate against")
    threshold = tuple(threshold) if threshold is not None else model.threshold_
    seed = int(model.training_.get("split_seed", 0))
    share = float(model.training_.get("test_share", 0.25))
    ext = extended(full)
    if split == "test":
        held_out = test_queries(dataset.query_names(), share, seed)
        train_q = set(dataset.query_names()) - held_out
    else:
        train_q = set()
    test_q = np.array(sorted(set(full.query) - train_q))
    in_test = np.isin(full.query, test_q)
    test_full = full.subset(in_test)
    test = ext.subset(np.isin(ext.query, test_q))
    labels = test.labels(*threshold)
    scores = _scores(test)

    best_rows = rerank(test, test.features["inliers"])
    best = test.subset(best_rows)
    best_scores = {k: v[best_rows] for k, v in scores.items()}
    best_labels = labels[best_rows]
    result: dict = {
        "split": split, "threshold": threshold_key(*threshold),
        "num_test_queries": int(len(test_q)), "num_test_candidates": int(len(test)),
        "auc": {"extended": _aucs(scores, labels, cm.pr_auc),
                "best": _aucs(best_scores, best_labels, cm.pr_auc)},
        "average_precision": {"extended": _aucs(scores, labels, cm.average_precision),
                              "best": _aucs(best_scores, best_labels, cm.average_precision)},
        "roc_auc": {"extended": _aucs(scores, labels, cm.roc_auc),
                    "best": _aucs(best_scores, best_labels, cm.roc_auc)},
        "auc_by_threshold": {
            threshold_key(t, r): _aucs(best_scores, best.labels(t, r), cm.pr_auc)
            for t, r in AUC_THRESHOLDS},
    }
    train = ext.subset(~np.isin(ext.query, test_q))
    if split == "test":
        result["ablation"] = {
            name: cm.pr_auc(gamma_of(fit_on(train, feats, threshold), test), labels)
            for name, feats in FEATURE_SETS.items() if "pv" not in feats}
    full_labels = test_full.labels(*threshold)
    result["accuracy_test"] = {}
    if "pv" not in model.features_:
        result["accuracy_test"]["no_pv"] = accuracy_after_ranking(
            test_full, _scores(test_full), full_labels, test_q)
    if "pv" in full.features and split == "test":
        models = {name: fit_on(train, name, threshold)
                  for name in ("inliers", "full", "full+pv")}
        gammas = {name: gamma_of(m, test) for name, m in models.items()}
        result["pv_feature"] = {
            "extended": {n: cm.pr_auc(g, labels) for n, g in gammas.items()},
            "best": {n: cm.pr_auc(g[best_rows], best_labels) for n, g in gammas.items()}}
        pv_acc = accuracy_after_ranking(
            test_full, {"pv": test_full.features["pv"],
                        "confidence+pv": gamma_of(models["full+pv"], test_full)},
            full_labels, test_q)
        result["accuracy_test"]["pv"] = {k: pv_acc[k] for k in ("pv", "confidence+pv")}
        result["accuracy_test"].setdefault("oracle", pv_acc["oracle"])
    result["accuracy_by_threshold"] = {
        f"{t}m_10deg": accuracy_after_ranking(
            test_full, _scores(test_full), test_full.labels(t, 10.0), test_q)
        for t in ACCURACY_THRESHOLDS}
    rel = cm.reliability(scores["confidence"], labels)
    result["calibration"] = {"ece": rel["ece"], "brier": rel["brier"]}
    result["gate"] = _gate(full, test_full, train_q, threshold, target_precision)
    result["timing_s_per_query"] = {"confidence": confidence_s}
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "metrics.json", result)
    if plots:
        from . import plots as plot_mod

        plot_mod.confidence_report(out, dataset, test, scores, labels, best_rows, rel)
        plot_mod.accuracy_figure(out / "accuracy_vs_threshold.png",
                                 result["accuracy_by_threshold"])
        if "pv_feature" in result:
            plot_mod.pv_feature_figure(out / "pv_feature.png", result["pv_feature"])
        gamma, correct, _ = _finals(test_full, threshold)
        plot_mod.risk_coverage_figure(out / "risk_coverage.png", gamma, correct)
    return result


def _finals(table: CandidateTable, threshold) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each query's reranked choice: its γ, whether it is correct, whether it is unmapped."""
    gamma = table.extra["gamma"]
    rows = rerank(table, gamma)
    correct = table.labels(*threshold)[rows] & table.valid[rows]
    return gamma[rows], correct, table.extra["unmapped"][rows]


def _gate(full, test_full, train_q, threshold, target) -> dict:
    """γ0 for a target precision of the final (reranked) poses, chosen on the training
    queries when there are any (else on the evaluated ones, and said so)."""
    source = full.subset(np.isin(full.query, list(train_q))) if train_q else test_full
    g_train, y_train, _ = _finals(source, threshold)
    gamma0 = gate_for_precision(g_train, y_train, target)
    g, y, unmapped = _finals(test_full, threshold)
    report = cm.gate_report(g, y, gamma0, unmapped)
    report["target_precision"] = target
    report["chosen_on"] = "train" if train_q else "evaluated queries"
    return report
