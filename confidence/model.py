"""The confidence model: γ = logsig(b + Σ wᵢ xᵢ) on standardised features (paper, Eq. 1),
in scikit-learn style, persisted as JSON."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from sklearn.linear_model import LogisticRegression
from sklearn.preprocessing import StandardScaler

from .features import resolve_features

SCHEMA_VERSION = 1
KIND = "trustloc.confidence.logistic"
# Logistic regression on standardised features with L2 regularisation never fits weights near
# this; beyond it γ is 0 or 1 for any input, i.e. the file was damaged or written by hand.
MAX_ABS_WEIGHT = 1e6


class ModelFileError(ValueError):
    """A model file that cannot be used; the message names the file."""


def _validate(path: Path, data: dict, model: ConfidenceModel) -> None:
    """Every number a loaded model computes with must be usable: a damaged file is refused
    here, naming it, instead of giving γ = NaN or accepting everything."""
    def bad(what: str) -> ModelFileError:
        return ModelFileError(f"{path}: {what}")

    if data.get("kind") != KIND:
        raise bad(f"kind {data.get('kind')!r}, expected {KIND!r}")
    for name, values in (("scaler mean", model.mean_), ("scaler scale", model.scale_),
                         ("weights", model.coef_), ("bias", np.array([model.intercept_]))):
        if not np.all(np.isfinite(values)):
            raise bad(f"{name} must be finite, got {values.tolist()}")
    if not np.all(model.scale_ > 0):
        raise bad(f"scaler scale must be positive, got {model.scale_.tolist()}")
    if np.max(np.abs(np.append(model.coef_, model.intercept_))) > MAX_ABS_WEIGHT:
        raise bad(f"weights or bias beyond ±{MAX_ABS_WEIGHT:g}: not a fitted model")
    if not (np.isfinite(model.C) and model.C > 0):
        raise bad(f"C must be a positive number, got {model.C!r}")
    if not all(np.isfinite(t) and t > 0 for t in model.threshold_):
        raise bad(f"training_threshold must be positive, got {list(model.threshold_)}")
    if not isinstance(model.training_, dict):
        raise bad("training must be an object")
    curve = model.training_.get("gate_curve")
    if curve is not None:
        try:
            gamma = np.asarray(curve["gamma"], np.float64)
            correct = np.asarray(curve["correct"])
        except (KeyError, TypeError, ValueError) as err:
            raise bad(f"malformed gate_curve: {err}") from None
        if gamma.ndim != 1 or gamma.shape != correct.shape:
            raise bad(f"gate_curve has {gamma.size} γ for {correct.size} correctness flags")
        if not (np.all(np.isfinite(gamma)) and np.all((gamma >= 0) & (gamma <= 1))):
            raise bad("gate_curve γ must lie in [0, 1]")
        if correct.size and correct.dtype != bool:
            raise bad("gate_curve correct must be true/false values")


class ConfidenceModel:
    """Standardisation + logistic regression over named candidate features.

    `fit(X, y)` and `predict_proba(X)` take an N×F matrix whose columns are `features`, in
    order. Rows without a pose or with no inliers get γ = 0 (pass `valid`).
    """

    def __init__(self, features: str | tuple[str, ...] = "full", C: float = 1.0,  # noqa: N803
                 seed: int = 0) -> None:
        self.features = resolve_features(features)
        self.C = C
        self.seed = seed
        self.mean_: np.ndarray | None = None
        self.scale_: np.ndarray | None = None
        self.coef_: np.ndarray | None = None
        self.intercept_: float | None = None
        self.threshold_: tuple[float, float] | None = None
        self.training_: dict = {}

    def _check(self, X) -> np.ndarray:  # noqa: N803
        X = np.asarray(X, dtype=np.float64)  # noqa: N806
        if X.ndim != 2 or X.shape[1] != len(self.features):
            raise ValueError(f"expected an N×{len(self.features)} matrix of "
                             f"{', '.join(self.features)}, got shape {X.shape}")
        if not np.all(np.isfinite(X)):
            raise ValueError("features contain NaN or inf")
        return X

    def fit(self, X, y, threshold: tuple[float, float] = (1.0, 10.0)) -> ConfidenceModel:  # noqa: N803
        X, y = self._check(X), np.asarray(y, dtype=bool)  # noqa: N806
        if len(np.unique(y)) < 2:
            raise ValueError("training needs both correct and incorrect candidates")
        scaler = StandardScaler().fit(X)
        logistic = LogisticRegression(C=self.C, random_state=self.seed, max_iter=1000)
        logistic.fit(scaler.transform(X), y)
        self.mean_ = scaler.mean_.copy()
        self.scale_ = scaler.scale_.copy()
        self.coef_ = logistic.coef_[0].copy()
        self.intercept_ = float(logistic.intercept_[0])
        self.threshold_ = (float(threshold[0]), float(threshold[1]))
        self.training_ = {"num_candidates": int(len(y)), "num_correct": int(y.sum()),
                          "feature_mean": self.mean_.tolist(),
                          "feature_std": self.scale_.tolist()}
        return self

    def set_gate_curve(self, gamma: np.ndarray, correct: np.ndarray) -> ConfidenceModel:
        """Remember the training queries' final γ and correctness, to pick γ0 later."""
        self.training_["gate_curve"] = {"gamma": np.asarray(gamma, float).tolist(),
                                        "correct": np.asarray(correct, bool).tolist()}
        return self

    def gate_for_precision(self, target: float) -> float:
        """The smallest γ0 whose accepted training queries reach `target` precision."""
        from .metrics import threshold_for_precision

        curve = self.training_.get("gate_curve")
        if not curve:
            raise ValueError("this model has no gate curve; train it with `trustloc train`, "
                             "or give --gate")
        return threshold_for_precision(np.array(curve["gamma"]), np.array(curve["correct"]),
                                       target)

    def decision_function(self, X) -> np.ndarray:  # noqa: N803
        if self.coef_ is None:
            raise ValueError("the model is not fitted")
        X = self._check(X)  # noqa: N806
        return ((X - self.mean_) / self.scale_) @ self.coef_ + self.intercept_

    def predict_proba(self, X, valid: np.ndarray | None = None) -> np.ndarray:  # noqa: N803
        """γ per row, in [0, 1]; rows with `valid` False get 0."""
        z = self.decision_function(X)
        gamma = np.exp(-np.logaddexp(0.0, -z))  # logsig, stable for large |z|
        if valid is not None:
            gamma = np.where(np.asarray(valid, dtype=bool), gamma, 0.0)
        return gamma

    def to_dict(self) -> dict:
        if self.coef_ is None:
            raise ValueError("the model is not fitted")
        return {"schema_version": SCHEMA_VERSION, "kind": KIND,
                "features": list(self.features), "C": self.C,
                "scaler": {"mean": self.mean_.tolist(), "scale": self.scale_.tolist()},
                "weights": self.coef_.tolist(), "bias": self.intercept_,
                "training_threshold": {"t_m": self.threshold_[0], "R_deg": self.threshold_[1]},
                "training": self.training_}

    def save(self, path: str | Path) -> None:
        from localizer.jsonfile import write_json

        write_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | Path, features: tuple[str, ...] | None = None) -> ConfidenceModel:
        """Load a model; with `features`, refuse one whose features differ."""
        path = Path(path)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise ModelFileError(f"{path}: cannot read the model: {err}") from None
        if not isinstance(data, dict) or data.get("schema_version") != SCHEMA_VERSION:
            version = data.get("schema_version") if isinstance(data, dict) else None
            raise ModelFileError(f"{path}: schema version {version!r}, expected "
                                 f"{SCHEMA_VERSION}")
        try:
            model = cls(tuple(data["features"]), float(data.get("C", 1.0)))
            n = len(model.features)
            model.mean_ = np.asarray(data["scaler"]["mean"], np.float64)
            model.scale_ = np.asarray(data["scaler"]["scale"], np.float64)
            model.coef_ = np.asarray(data["weights"], np.float64)
            model.intercept_ = float(data["bias"])
            thr = data["training_threshold"]
            model.threshold_ = (float(thr["t_m"]), float(thr["R_deg"]))
            model.training_ = data.get("training", {})
        except (KeyError, TypeError, ValueError) as err:
            raise ModelFileError(f"{path}: malformed model: {err}") from None
        if not (model.mean_.shape == model.scale_.shape == model.coef_.shape == (n,)):
            raise ModelFileError(f"{path}: scaler and weights do not match {n} features")
        _validate(path, data, model)
        if features is not None and tuple(features) != model.features:
            raise ModelFileError(f"{path}: the model uses features {list(model.features)}, "
                                 f"not {list(features)}")
        return model
