"""Train confidence models of several feature sets and kinds on one table and compare them
with the inlier count on another (or on held-out folds of the same), with intervals.

A *ranker* is fitted as the paper fits γ: on the extended set (every candidate with ≥ 3
correspondences) of the training queries. A *gate model* is fitted on what the gate sees: each
training query's candidate chosen by the ranker — by default the ranker itself with its γ
Platt-recalibrated on those finals (`recalibrate`), or a model of the same features and kind
fitted anew on them (`refit`, the first gate model). γ0 for a target precision is chosen on
the training queries' finals; the test queries only measure.

Why `recalibrate` is the default: the refitted model sees only one candidate a query, a
tenth of the ranker's rows, and among them few of the degenerate poses (3–10 inliers spread
over metres) that the ranker has learnt to score low; a linear model fitted on so few
extrapolates on them (a 4-inlier pose at γ 0.999). On the development buildings (default
seeds 0 and 1, each trained on one and tested on the other) it accepted 5–10% of the unmapped
queries at target precision 0.9 where the refitted gate accepted 15%, at 1–4 points higher
precision and the same share of mapped queries within 1–5 points (docs/results.md).
"""

from __future__ import annotations

import copy
import logging
from dataclasses import dataclass

import numpy as np

from .boosted import BoostedConfidenceModel
from .features import resolve_features
from .model import ConfidenceModel
from .table import CandidateTable, extended, gamma_of, rerank
from .validation import bootstrap, finals, gate_metrics, out_of_fold

logger = logging.getLogger("confidence")

# name: (feature set, model kind)
CANDIDATE_MODELS: dict[str, tuple[str, str]] = {
    "full": ("full", "logistic"),  # the paper's
    "full+rival": ("full+rival", "logistic"),
    "full+agreement": ("full+agreement", "logistic"),
    "full+pnp": ("full+pnp", "logistic"),
    "all": ("all", "logistic"),
    "all/boosted": ("all", "boosted"),
    "all+covariance": ("all+covariance", "logistic"),
    "all+projection": ("all+projection", "logistic"),
    "all+projection/boosted": ("all+projection", "boosted"),
    "all+projection+plane": ("all+projection+plane", "logistic"),
}
# beside them in the benchmark scripts (not in every `benchmark` and test: a boosted model's
# grouped-fold calibration is the costliest fit of a comparison)
MONOTONE_MODELS: dict[str, tuple[str, str]] = {
    "all+projection+plane/monotone": ("all+projection+plane", "boosted-monotone"),
}


MODEL_KINDS = ("logistic", "boosted", "boosted-monotone")
GATE_METHODS = ("recalibrate", "refit")
RECALIBRATION_FOLDS = 5  # grouped folds of the out-of-fold γ a recalibrated gate is fitted on


def make_model(features: str | tuple[str, ...], kind: str, threshold: tuple[float, float],
               seed: int = 0):
    """An unfitted model of `kind`: the paper's logistic regression, or boosted trees (with
    `boosted-monotone`, kept monotone in the features of `features.MONOTONE`)."""
    if kind == "logistic":
        return ConfidenceModel(features, threshold=threshold, seed=seed)
    if kind in ("boosted", "boosted-monotone"):
        return BoostedConfidenceModel(features, threshold=threshold, seed=seed,
                                      monotone=kind == "boosted-monotone")
    raise ValueError(f"unknown model kind {kind!r}; choose one of {', '.join(MODEL_KINDS)}")


def kind_of(model) -> str:
    """The kind (`MODEL_KINDS`) of a fitted or loaded model."""
    if not isinstance(model, BoostedConfidenceModel):
        return "logistic"
    return "boosted-monotone" if model.monotone else "boosted"


def fit_model(model, table: CandidateTable, features: str | tuple[str, ...], threshold):
    """Fit `model` on the table's rows at `threshold`; a boosted model's calibration folds
    keep each query whole."""
    X = table.matrix(resolve_features(features))  # noqa: N806
    y = table.labels(*threshold)
    if isinstance(model, BoostedConfidenceModel):
        return model.fit(X, y, groups=table.query)
    return model.fit(X, y)


@dataclass
class Fitted:
    """A ranker and the gate model fitted on its choices, for one feature set and kind."""

    features: str
    kind: str
    ranker: object
    gate: object

    def rank_scores(self, table: CandidateTable) -> np.ndarray:
        return gamma_of(self.ranker, table)

    def gate_scores(self, table: CandidateTable) -> np.ndarray:
        return gamma_of(self.gate, table)


def chosen_rows(train: CandidateTable, ranker) -> np.ndarray:
    """The rows of each query's candidate with a pose chosen by the ranker."""
    rows = rerank(train, gamma_of(ranker, train))
    return rows[train.valid[rows]]


def chosen_candidates(train: CandidateTable, ranker) -> CandidateTable:
    """Each query's candidate with a pose chosen by the ranker: what the gate sees."""
    return train.subset(chosen_rows(train, ranker))


def fit_gate_model(ranker, train: CandidateTable, kind: str, threshold: tuple[float, float],
                   seed: int = 0, method: str = "recalibrate"):
    """The gate model of the training queries' chosen candidates (`method`: the ranker
    Platt-recalibrated on them, or a model of its features and `kind` fitted on them), its
    gate curve set from them; None when those are all right or all wrong."""
    if method not in GATE_METHODS:
        raise ValueError(f"gate method must be one of {', '.join(GATE_METHODS)}, not "
                         f"{method!r}")
    rows = chosen_rows(train, ranker)
    chosen = train.subset(rows)
    labels = chosen.labels(*threshold)
    if labels.all() or not labels.any():
        return None
    if method == "refit":
        gate = fit_model(make_model(ranker.features_, kind, threshold, seed), chosen,
                         ranker.features_, threshold)
        gate.describe_training(gate_method=method)
        return gate.set_gate_curve(gamma_of(gate, chosen), labels)
    raw = _out_of_fold(ranker, train, kind, threshold, seed)[rows]
    gate = copy.deepcopy(ranker)
    gate.training_ = {"num_candidates": int(len(labels)), "num_correct": int(labels.sum()),
                      "gate_method": method, "recalibration_folds": RECALIBRATION_FOLDS}
    gate.set_gate_curve(raw, labels)
    return gate.set_recalibration(raw, labels, "sigmoid")


def _out_of_fold(ranker, train: CandidateTable, kind: str, threshold: tuple[float, float],
                 seed: int) -> np.ndarray:
    """γ (before any recalibration) of every training candidate from a ranker of `ranker`'s
    features and kind fitted without its query: the ranker's γ on its own training queries
    is overconfident (boosted trees' all but 1), so neither the gate's map nor γ0 may be
    fitted on it."""
    def fit(part: CandidateTable):
        fold_ranker = fit_model(make_model(ranker.features_, kind, threshold, seed),
                                extended(part), ranker.features_, threshold)
        return lambda table: gamma_of(fold_ranker, table, recalibrated=False)

    return out_of_fold(train, fit, min(RECALIBRATION_FOLDS, len(train.queries)), seed)[0]


def fit_pair(train: CandidateTable, features: str, kind: str,
             threshold: tuple[float, float], seed: int = 0,
             gate_method: str = "recalibrate") -> Fitted:
    """The ranker on the training queries' extended set, the gate model on their finals
    (the ranker itself where those finals are all right or all wrong)."""
    ranker = fit_model(make_model(features, kind, threshold, seed), extended(train), features,
                       threshold)
    gate = fit_gate_model(ranker, train, kind, threshold, seed, gate_method)
    return Fitted(features, kind, ranker, ranker if gate is None else gate)


def final_with_gate(table: CandidateTable, fitted: Fitted | None,
                    threshold: tuple[float, float]
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Finals chosen by the ranker (or by inliers), gated by the gate model's γ on them:
    (query, γ, correct, unmapped) a query, as `validation.finals`."""
    if fitted is None:
        return finals(table, table.features["inliers"], threshold)
    return finals(table, fitted.rank_scores(table), threshold, fitted.gate_scores(table))


def gate_training_curve(train: CandidateTable, fitted: Fitted | None,
                        threshold: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """(γ, correct) of the training finals that γ0 is chosen on: the gate model's own gate
    curve where it has one (what `localize --gate-model` chooses γ0 from; out-of-fold γ for a
    recalibrated gate), else the finals' γ."""
    curve = fitted.gate.training_.get("gate_curve") if fitted is not None else None
    if curve:
        return np.asarray(curve["gamma"], np.float64), np.asarray(curve["correct"], bool)
    _, score, correct, _ = final_with_gate(train, fitted, threshold)
    return score, correct


def usable(models: dict[str, tuple[str, str]], *tables: CandidateTable
           ) -> dict[str, tuple[str, str]]:
    """The models whose features every table defines; the others are left out, said once."""
    kept = {name: spec for name, spec in models.items()
            if all(t.defines(resolve_features(spec[0])) for t in tables)}
    if len(kept) < len(models):
        logger.warning("left out %s: features undefined on these runs (localized before "
                       "they existed)", ", ".join(sorted(set(models) - set(kept))))
    return kept


def with_gate(fitted: Fitted, train: CandidateTable, threshold: tuple[float, float],
              method: str, seed: int = 0) -> Fitted:
    """The same ranker with a gate model fitted by `method` (a control beside the default)."""
    gate = fit_gate_model(fitted.ranker, train, fitted.kind, threshold, seed, method)
    return Fitted(fitted.features, fitted.kind, fitted.ranker,
                  fitted.ranker if gate is None else gate)


def control_name(name: str, method: str) -> str:
    """The gate table's row of model `name` gated by a control `method`."""
    return f"{name} [{method} gate]"


def compare(train: CandidateTable, test: CandidateTable, threshold: tuple[float, float],
            models: dict[str, tuple[str, str]] | None = None, num_samples: int = 1000,
            seed: int = 0, gate_methods: tuple[str, ...] = ("recalibrate",)) -> dict:
    """Fit every model on `train`, measure it and the inlier count on `test`: the ranking
    metrics with bootstrap intervals and paired differences to the inlier count, and the
    gate at the target precisions (γ0 from `train`'s finals) with the gate model of
    `gate_methods[0]` (each further method's rows are named by `control_name`)."""
    models = usable(CANDIDATE_MODELS if models is None else models, train, test)
    primary, *controls = gate_methods
    fitted = {name: fit_pair(train, feats, kind, threshold, seed, primary)
              for name, (feats, kind) in models.items()}
    scores = {"inliers": test.features["inliers"]}
    scores.update({name: f.rank_scores(test) for name, f in fitted.items()})
    ranking = bootstrap(test, scores, threshold, num_samples=num_samples, seed=seed)
    gated = [("inliers", None), *fitted.items()]
    gated += [(control_name(name, method), with_gate(f, train, threshold, method, seed))
              for method in controls for name, f in fitted.items()]
    gates = {}
    for name, f in gated:
        _, s_test, y_test, unmapped = final_with_gate(test, f, threshold)
        gates[name] = gate_metrics(gate_training_curve(train, f, threshold),
                                   (s_test, y_test, unmapped))
    return {"ranking": ranking, "gate": gates,
            "num_train_queries": int(len(train.queries)),
            "num_test_queries": int(len(test.queries))}


def cross_validate(table: CandidateTable, threshold: tuple[float, float], k: int = 5,
                   models: dict[str, tuple[str, str]] | None = None, num_samples: int = 1000,
                   seed: int = 0, gate_methods: tuple[str, ...] = ("recalibrate",)) -> dict:
    """Grouped K-fold over the queries of one table: every query's γ comes from the model of
    the fold that held it out; then the same metrics as `compare` on the pooled scores
    (the gate: γ0 chosen on each fold's training queries; `gate_methods` as in
    `compare`)."""
    primary, *controls = gate_methods
    models = usable(CANDIDATE_MODELS if models is None else models, table)
    scores = {"inliers": table.features["inliers"]}
    gate_scores = {}
    for name, (feats, kind) in models.items():
        fold_models: list[Fitted] = []

        def fit_rank(train, feats=feats, kind=kind, fold_models=fold_models):
            fold_models.append(fit_pair(train, feats, kind, threshold, seed, primary))
            return fold_models[-1].rank_scores

        scores[name], folds = out_of_fold(table, fit_rank, k, seed)
        gate_scores[name] = (fold_models, folds)
    ranking = bootstrap(table, scores, threshold, num_samples=num_samples, seed=seed)
    gates = {"inliers": _cv_gate(table, None, None, threshold, k, seed)}
    for name, (fold_models, folds) in gate_scores.items():
        gates[name] = _cv_gate(table, fold_models, folds, threshold, k, seed)
    for method in controls:
        for name, (fold_models, folds) in gate_scores.items():
            controlled = [with_gate(f, table.subset(~np.isin(table.query, part)), threshold,
                                    method, seed) for f, part in zip(fold_models, folds,
                                                                     strict=True)]
            gates[control_name(name, method)] = _cv_gate(table, controlled, folds, threshold,
                                                         k, seed)
    return {"ranking": ranking, "gate": gates, "k": k, "num_queries": int(len(table.queries))}


def _cv_gate(table, fold_models, folds, threshold, k, seed) -> dict:
    """Gate metrics pooled over folds: each fold's γ0 from its own training queries."""
    from .validation import query_folds

    folds = folds if folds is not None else query_folds(table.query, k, seed)
    pooled = {}
    for i, test_queries in enumerate(folds):
        in_test = np.isin(table.query, test_queries)
        fitted = fold_models[i] if fold_models is not None else None
        train_curve = gate_training_curve(table.subset(~in_test), fitted, threshold)
        test_f = final_with_gate(table.subset(in_test), fitted, threshold)
        for target, m in gate_metrics(train_curve, test_f[1:]).items():
            pooled.setdefault(target, []).append((m, test_f))
    out = {}
    for target, parts in pooled.items():
        accepted = np.concatenate([f[1] >= (m["threshold"] if m["threshold"] is not None
                                            else np.inf) for m, f in parts])
        correct = np.concatenate([f[2] for _, f in parts])
        unmapped = np.concatenate([f[3] for _, f in parts])
        mapped = ~unmapped
        out[target] = {
            "accepted_mapped": float(accepted[mapped].mean()) if mapped.any() else None,
            "accepted": float(accepted.mean()),
            "precision": float(correct[accepted].mean()) if accepted.any() else None,
            "accepted_unmapped": float(accepted[unmapped].mean()) if unmapped.any() else None,
        }
    return out
