"""`trustloc evaluate RUN --model MODEL.json --out EVAL`: the confidence model against the
inlier count on a run's held-out split (or all of it): PR-AUC and average precision on the
extended and best-candidate sets, AUC by threshold, the ablation, accuracy after reranking,
calibration and the gate. Writes EVAL/metrics.json and PNG plots."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from confidence import metrics as cm
from confidence.features import FEATURE_SETS
from confidence.gate import check_target_precision, gate_for_precision
from confidence.model import ConfidenceModel, load_gate_model, load_model
from confidence.table import (
    CandidateTable,
    extended,
    gamma_of,
    model_held_out,
    model_test_share,
    rerank,
)
from confidence.validation import finals
from core.errors import DataError
from core.jsonfile import write_json
from core.pose import threshold_key

from .run_folder import RUN_INFO
from .runs import (
    candidate_table,
    check_model_for_run,
    open_run,
    pv_scores,
    read_run_candidates,
)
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


@dataclass
class _Split:
    """What every section of the evaluation reads: the run's table with γ, split into the
    evaluated (test) and training queries; `test` is the evaluated part of the extended set,
    `best` its best candidate per query by inlier count (the paper's two sets)."""

    full: CandidateTable
    threshold: tuple[float, float]
    train_queries: set[str]
    test_queries: np.ndarray
    test_full: CandidateTable = field(init=False)
    test: CandidateTable = field(init=False)
    train: CandidateTable = field(init=False)
    labels: np.ndarray = field(init=False)
    best_rows: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        ext = extended(self.full)
        in_test = np.isin(ext.query, self.test_queries)
        self.test_full = self.full.subset(np.isin(self.full.query, self.test_queries))
        self.test, self.train = ext.subset(in_test), ext.subset(~in_test)
        self.labels = self.test.labels(*self.threshold)
        self.best_rows = rerank(self.test, self.test.features["inliers"])

    def scores(self) -> dict[str, np.ndarray]:
        return _scores(self.test)


def _split(full: CandidateTable, dataset, model: ConfidenceModel, split: str,
           threshold) -> _Split:
    """The model's own held-out queries (`test`: the same seed and share as its training),
    or every query (`all`)."""
    train_q: set[str] = set()
    if split == "test":
        names = dataset.query_names()
        train_q = set(names) - model_held_out(model, names)
    test_q = np.array(sorted(set(full.query) - train_q))
    if not len(test_q):
        raise DataError("the model holds out none of this run's queries (trained with "
                        f"--test-share {model_test_share(model)}): evaluate "
                        "it with --split all, or on another run")
    return _Split(full, threshold, train_q, test_q)


def _ranking(s: _Split) -> dict:
    """PR-AUC, average precision and ROC-AUC on the extended and best-candidate sets, and
    the best set's PR-AUC at the paper's thresholds."""
    scores, labels, rows = s.scores(), s.labels, s.best_rows
    best_scores = {k: v[rows] for k, v in scores.items()}
    best = s.test.subset(rows)
    section = {name: {"extended": _aucs(scores, labels, metric),
                      "best": _aucs(best_scores, labels[rows], metric)}
               for name, metric in (("auc", cm.pr_auc), ("average_precision",
                                                          cm.average_precision),
                                    ("roc_auc", cm.roc_auc))}
    section["auc_by_threshold"] = {threshold_key(t, r): _aucs(best_scores, best.labels(t, r),
                                                              cm.pr_auc)
                                   for t, r in AUC_THRESHOLDS}
    return section


def _ablation(s: _Split) -> dict:
    """PR-AUC of a model of each feature set without PV, trained on the training queries
    (None for a set the run does not define: localized before its features existed)."""
    return {name: cm.pr_auc(gamma_of(fit_on(s.train, feats, s.threshold), s.test), s.labels)
            if s.full.defines(feats) else None
            for name, feats in FEATURE_SETS.items() if "pv" not in feats}


def _accuracy_without_pv(s: _Split) -> dict:
    return accuracy_after_ranking(s.test_full, _scores(s.test_full),
                                  s.test_full.labels(*s.threshold), s.test_queries)


def _pv(s: _Split) -> tuple[dict, dict]:
    """The PV score as a fourth feature (PR-AUC of inliers, full, full+pv models) and the
    accuracy of PV's and γ+PV's choices."""
    models = {name: fit_on(s.train, name, s.threshold) for name in ("inliers", "full",
                                                                     "full+pv")}
    gammas = {name: gamma_of(m, s.test) for name, m in models.items()}
    feature = {"extended": {n: cm.pr_auc(g, s.labels) for n, g in gammas.items()},
               "best": {n: cm.pr_auc(g[s.best_rows], s.labels[s.best_rows])
                        for n, g in gammas.items()}}
    accuracy = accuracy_after_ranking(
        s.test_full, {"pv": s.test_full.features["pv"],
                      "confidence+pv": gamma_of(models["full+pv"], s.test_full)},
        s.test_full.labels(*s.threshold), s.test_queries)
    return feature, accuracy


def _accuracy_by_threshold(s: _Split) -> dict:
    return {f"{t}m_10deg": accuracy_after_ranking(s.test_full, _scores(s.test_full),
                                                  s.test_full.labels(t, 10.0), s.test_queries)
            for t in ACCURACY_THRESHOLDS}


def _sections(s: _Split, model: ConfidenceModel, split: str, target_precision: float,
              rel: dict) -> dict:
    result: dict = {"split": split, "threshold": threshold_key(*s.threshold),
                    "num_test_queries": int(len(s.test_queries)),
                    "num_test_candidates": int(len(s.test)), **_ranking(s)}
    if split == "test":
        result["ablation"] = _ablation(s)
    result["accuracy_test"] = {}
    if "pv" not in model.features_:
        result["accuracy_test"]["no_pv"] = _accuracy_without_pv(s)
    if "pv" in s.full.features and split == "test":
        result["pv_feature"], pv_accuracy = _pv(s)
        result["accuracy_test"]["pv"] = {k: pv_accuracy[k] for k in ("pv", "confidence+pv")}
        result["accuracy_test"].setdefault("oracle", pv_accuracy["oracle"])
    result["accuracy_by_threshold"] = _accuracy_by_threshold(s)
    result["calibration"] = {"ece": rel["ece"], "brier": rel["brier"]}
    result["gate"] = _gate(s.full, s.test_full, s.train_queries, s.threshold, target_precision)
    return result


def _cross_validation(full: CandidateTable, model, threshold, k: int) -> dict:
    """Grouped K-fold over the run's queries with the model's features and kind (each query
    tested once, by a model fitted without it), the inlier count beside it, with bootstrap
    intervals and paired differences; the gate's γ0 from each fold's training queries."""
    from confidence.compare import cross_validate, kind_of

    kind = kind_of(model)
    name = "+".join(model.features_)
    result = cross_validate(full, threshold, k, {name: (model.features_, kind)})
    result["model"] = {"features": list(model.features_), "kind": kind}
    return result


def main(run: str | Path, model_path: str | Path, out: str | Path, split: str = "test",
         threshold: tuple[float, float] | None = None, target_precision: float = 0.95,
         plots: bool = True, overwrite: bool = False, cv: int | None = None,
         gate_model: str | Path | None = None) -> dict:
    """Evaluate `model_path` on the run; writes OUT/metrics.json (and the figures). With
    `cv`, also a grouped `cv`-fold cross-validation of the model's configuration; with
    `gate_model`, also the gate held to that model's γ of the chosen candidates."""
    if split not in ("test", "all"):
        raise ValueError(f"--split must be 'test' or 'all', not {split!r}")
    check_target_precision(target_precision)
    run, out = Path(run), Path(out)
    check_output(out, run, overwrite)
    model = load_model(model_path)
    check_model_for_run(model_path, model, run)
    gater = None if gate_model is None else load_gate_model(gate_model, model_path, model)
    _warn_if_trained_elsewhere(model, run, split)
    dataset, _ = open_run(run)
    queries = dataset.query_names()
    candidates = read_run_candidates(run, queries)
    start = time.perf_counter()  # the confidence stage: features and γ of every candidate
    full = candidate_table(dataset, candidates, pv=pv_scores(run, queries))
    full.extra["gamma"] = gamma_of(model, full)
    if gater is not None:
        full.extra["gate_gamma"] = gamma_of(gater, full)
    confidence_s = (time.perf_counter() - start) / max(len(queries), 1)
    if full.t_err is None:
        raise DataError(f"{run}: the run's dataset has no ground truth to evaluate against")
    s = _split(full, dataset, model, split,
               tuple(threshold) if threshold is not None else model.threshold_)
    rel = cm.reliability(s.scores()["confidence"], s.labels)
    result = _sections(s, model, split, target_precision, rel)
    if gater is not None:
        result["gate_model"] = _gate(s.full, s.test_full, s.train_queries, s.threshold,
                                     target_precision, "gate_gamma")
    result["timing_s_per_query"] = {"confidence": confidence_s}
    if cv is not None:
        result["cross_validation"] = _cross_validation(full, model, s.threshold, cv)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "metrics.json", result)
    if plots:
        _figures(out, dataset, s, rel, result)
    return result


def _figures(out: Path, dataset, s: _Split, rel: dict, result: dict) -> None:
    from . import plots as plot_mod

    plot_mod.confidence_report(out, dataset, s.test, s.scores(), s.labels, s.best_rows, rel)
    plot_mod.accuracy_figure(out / "accuracy_vs_threshold.png",
                             result["accuracy_by_threshold"])
    if "pv_feature" in result:
        plot_mod.pv_feature_figure(out / "pv_feature.png", result["pv_feature"])
    gamma, correct, _ = _finals(s.test_full, s.threshold)
    plot_mod.risk_coverage_figure(out / "risk_coverage.png", gamma, correct)


def _finals(table: CandidateTable, threshold,
            value: str = "gamma") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each query's reranked choice: its γ (or the gate model's, `value="gate_gamma"`),
    whether it is correct, whether it is unmapped."""
    _, gamma, correct, unmapped = finals(table, table.extra["gamma"], threshold,
                                         table.extra[value])
    return gamma, correct, unmapped


def _gate(full, test_full, train_q, threshold, target, value: str = "gamma") -> dict:
    """γ0 for a target precision of the final (reranked) poses, chosen on the training
    queries when there are any (else on the evaluated ones, and said so)."""
    source = full.subset(np.isin(full.query, list(train_q))) if train_q else test_full
    g_train, y_train, _ = _finals(source, threshold, value)
    gamma0 = gate_for_precision(g_train, y_train, target)
    g, y, unmapped = _finals(test_full, threshold, value)
    report = cm.gate_report(g, y, gamma0, unmapped)
    report["target_precision"] = target
    report["chosen_on"] = "train" if train_q else "evaluated queries"
    return report
