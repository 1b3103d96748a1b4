"""A non-linear confidence model beside the paper's logistic one: gradient-boosted trees
(scikit-learn's HistGradientBoostingClassifier) whose probabilities are calibrated on
out-of-fold predictions over grouped folds of the training queries, so that γ is a
probability and not a tree score. Saved in skops' secure format: loading checks every type
in the file against a fixed list and never unpickles arbitrary objects.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from sklearn.base import BaseEstimator, ClassifierMixin
from sklearn.ensemble import HistGradientBoostingClassifier
from sklearn.isotonic import IsotonicRegression
from sklearn.linear_model import LogisticRegression
from sklearn.model_selection import GroupKFold, StratifiedKFold
from sklearn.utils.multiclass import check_classification_targets
from sklearn.utils.validation import check_is_fitted, validate_data

from .features import MONOTONE, resolve_features
from .model import ModelFileError, TrainingRecord, logit

KIND = "trustloc.confidence.boosted"
SCHEMA_VERSION = 1
SUFFIX = ".skops"
CALIBRATIONS = ("isotonic", "sigmoid")


class BoostedConfidenceModel(TrainingRecord, ClassifierMixin, BaseEstimator):
    """Boosted trees over named candidate features, calibrated on grouped folds.

    Parameters
    ----------
    features : a feature-set name, a list of feature names, or None (columns x0, x1, ...).
    max_iter, learning_rate, max_leaf_nodes, min_samples_leaf, l2_regularization : those of
        `HistGradientBoostingClassifier` (small trees and many samples per leaf: a few
        thousand candidates of a few hundred queries is little data).
    calibration : "isotonic" or "sigmoid" (Platt), fitted on out-of-fold probabilities.
    cv : number of folds for the calibration; folds group candidates by `groups` (the query)
        when `fit` is given them, else stratified folds.
    seed : random_state of the trees and of the folds.
    threshold : (metres, degrees) of the training labels, kept with the model.
    monotone : keep γ monotone in each feature of `features.MONOTONE` (its trees' monotonic
        constraints; the isotonic or sigmoid calibration keeps the order): without it the
        trees learn the training building's accidents, and on seven unseen buildings its
        gate at 0.9 accepted 27% of the unmapped queries at 84% precision; with it 7% at 91%
        (docs/results.md).
    """

    kind = KIND
    monotone = False  # models saved before the parameter existed were fitted without it

    def __init__(self, features: str | tuple[str, ...] | None = None, max_iter: int = 150,
                 learning_rate: float = 0.05, max_leaf_nodes: int = 15,
                 min_samples_leaf: int = 20, l2_regularization: float = 1.0,
                 calibration: str = "isotonic", cv: int = 5, seed: int = 0,
                 threshold: tuple[float, float] = (1.0, 10.0), monotone: bool = False) -> None:
        self.features = features
        self.max_iter = max_iter
        self.learning_rate = learning_rate
        self.max_leaf_nodes = max_leaf_nodes
        self.min_samples_leaf = min_samples_leaf
        self.l2_regularization = l2_regularization
        self.calibration = calibration
        self.cv = cv
        self.seed = seed
        self.threshold = threshold
        self.monotone = monotone

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.classifier_tags.multi_class = False
        return tags

    def _booster(self, names: tuple[str, ...]) -> HistGradientBoostingClassifier:
        constraints = [MONOTONE.get(n, 0) for n in names] if self.monotone else None
        return HistGradientBoostingClassifier(
            max_iter=self.max_iter, learning_rate=self.learning_rate,
            max_leaf_nodes=self.max_leaf_nodes, min_samples_leaf=self.min_samples_leaf,
            l2_regularization=self.l2_regularization, early_stopping=False,
            random_state=self.seed, monotonic_cst=constraints)

    def _folds(self, X, y, groups):  # noqa: N803
        if groups is not None:
            groups = np.asarray(groups)
            k = min(self.cv, len(np.unique(groups)))
            return GroupKFold(n_splits=k).split(X, y, groups)
        k = min(self.cv, int(np.bincount(y).min()))
        return StratifiedKFold(n_splits=k, shuffle=True, random_state=self.seed).split(X, y)

    def fit(self, X, y, groups=None) -> BoostedConfidenceModel:  # noqa: N803
        """Fit the trees on all of X; the calibration on out-of-fold probabilities of folds
        that keep each group (query) whole."""
        X, y = validate_data(self, X, y, dtype=np.float64)  # noqa: N806
        check_classification_targets(y)
        if self.calibration not in CALIBRATIONS:
            raise ValueError(f"calibration must be one of {CALIBRATIONS}, got "
                             f"{self.calibration!r}")
        classes = np.unique(y)
        if len(classes) != 2:
            raise ValueError(f"Only binary classification is supported (correct or not); got "
                             f"{len(classes)} class(es)")
        if not (isinstance(self.cv, int | np.integer) and self.cv >= 2):
            raise ValueError(f"cv must be an integer of at least 2, got {self.cv!r}")
        names = (tuple(f"x{i}" for i in range(X.shape[1])) if self.features is None
                 else resolve_features(self.features))
        if len(names) != X.shape[1]:
            raise ValueError(f"expected an N×{len(names)} matrix of {', '.join(names)}, got "
                             f"shape {X.shape}")
        positive = (y == classes[1]).astype(int)
        out_of_fold = np.empty(len(y))
        for train, test in self._folds(X, positive, groups):
            booster = self._booster(names).fit(X[train], positive[train])
            out_of_fold[test] = booster.predict_proba(X[test])[:, 1]
        self.calibrator_ = self._calibrator(out_of_fold, positive)
        self.booster_ = self._booster(names).fit(X, positive)
        self.features_ = names
        self.classes_ = classes
        self.threshold_ = (float(self.threshold[0]), float(self.threshold[1]))
        self.training_ = {"num_candidates": int(len(y)), "num_correct": int(positive.sum()),
                          "calibration": self.calibration, "monotone": bool(self.monotone)}
        return self

    def _calibrator(self, scores: np.ndarray, positive: np.ndarray):
        if self.calibration == "isotonic":
            return IsotonicRegression(y_min=0.0, y_max=1.0, out_of_bounds="clip").fit(
                scores, positive)
        return LogisticRegression(C=1e6, max_iter=1000).fit(logit(scores)[:, None], positive)

    def _calibrated(self, raw: np.ndarray) -> np.ndarray:
        if isinstance(self.calibrator_, IsotonicRegression):
            return np.clip(self.calibrator_.predict(raw), 0.0, 1.0)
        return self.calibrator_.predict_proba(logit(raw)[:, None])[:, 1]

    def probability(self, X) -> np.ndarray:  # noqa: N803
        """The trees' probability through the grouped-fold calibration."""
        check_is_fitted(self)
        X = validate_data(self, X, reset=False, dtype=np.float64)  # noqa: N806
        return self._calibrated(self.booster_.predict_proba(X)[:, 1])

    def predict(self, X) -> np.ndarray:  # noqa: N803
        return self.classes_[(self.gamma(X) >= 0.5).astype(int)]

    def save(self, path: str | Path) -> None:
        import skops.io

        from core.atomic import atomic_path

        check_is_fitted(self)
        path = Path(path)
        if path.suffix != SUFFIX:
            raise ValueError(f"{path}: a boosted model is saved as {SUFFIX}")
        self.schema_version_ = SCHEMA_VERSION
        with atomic_path(path) as tmp:
            skops.io.dump(self, tmp)

    @classmethod
    def load(cls, path: str | Path,
             features: tuple[str, ...] | None = None) -> BoostedConfidenceModel:
        """Load a model saved by `save`; refuse a file holding any type outside the model's
        own, another kind or schema, or (with `features`) other features."""
        import zipfile

        import skops.io

        path = Path(path)
        try:
            untrusted = skops.io.get_untrusted_types(file=path)
            unknown = [t for t in untrusted if not _trusted(t)]
            if unknown:
                raise ModelFileError(f"{path}: holds types a confidence model does not use "
                                     f"({', '.join(unknown[:3])}); refusing to load it")
            model = skops.io.load(path, trusted=untrusted)
        except ModelFileError:
            raise
        except (OSError, zipfile.BadZipFile, ValueError, KeyError, TypeError) as err:
            raise ModelFileError(f"{path}: cannot read the boosted model: {err}") from None
        if not isinstance(model, cls):
            raise ModelFileError(f"{path}: holds a {type(model).__name__}, not a {KIND} model")
        version = getattr(model, "schema_version_", None)
        if version != SCHEMA_VERSION:
            raise ModelFileError(f"{path}: schema version {version!r}, expected "
                                 f"{SCHEMA_VERSION}")
        check_is_fitted(model)
        if features is not None and tuple(features) != model.features_:
            raise ModelFileError(f"{path}: the model uses features {list(model.features_)}, "
                                 f"not {list(features)}")
        return model


TRUSTED_PREFIXES = ("sklearn.", "numpy.", "confidence.boosted.BoostedConfidenceModel",
                    "builtins.")


def _trusted(type_name: str) -> bool:
    return type_name.startswith(TRUSTED_PREFIXES)

