"""The confidence model: γ = logsig(b + Σ wᵢ xᵢ) on standardised features (paper, Eq. 1), a
scikit-learn estimator, persisted as JSON."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from sklearn.base import BaseEstimator, ClassifierMixin
from sklearn.linear_model import LogisticRegression
from sklearn.preprocessing import StandardScaler
from sklearn.utils.multiclass import check_classification_targets
from sklearn.utils.validation import check_is_fitted, validate_data

from core.errors import DataError

from .features import resolve_features

SCHEMA_VERSION = 1
KIND = "trustloc.confidence.logistic"
# Logistic regression on standardised features with L2 regularisation never fits weights near
# this; beyond it γ is 0 or 1 for any input, i.e. the file was damaged or written by hand.
MAX_ABS_WEIGHT = 1e6


class ModelFileError(DataError):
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
            raw = np.asarray(curve.get("raw", gamma), np.float64)
        except (KeyError, TypeError, ValueError, AttributeError) as err:
            raise bad(f"malformed gate_curve: {err}") from None
        if gamma.ndim != 1 or gamma.shape != correct.shape:
            raise bad(f"gate_curve has {gamma.size} γ for {correct.size} correctness flags")
        if raw.shape != gamma.shape or not np.all(np.isfinite(raw)):
            raise bad(f"gate_curve raw must be {gamma.size} finite γ")
        if not (np.all(np.isfinite(gamma)) and np.all((gamma >= 0) & (gamma <= 1))):
            raise bad("gate_curve γ must lie in [0, 1]")
        if correct.size and correct.dtype != bool:
            raise bad("gate_curve correct must be true/false values")


def _zero_where_invalid(gamma: np.ndarray, valid: np.ndarray | None) -> np.ndarray:
    return gamma if valid is None else np.where(np.asarray(valid, dtype=bool), gamma, 0.0)


class TrainingRecord:
    """What every confidence model shares: γ from its `probability(X)` through an optional
    recalibration map, and what it keeps of its training (`training_`): counts, where it was
    trained, and the training queries' final γ and correctness that γ0 is chosen from."""

    def gamma(self, X, valid: np.ndarray | None = None) -> np.ndarray:  # noqa: N803
        """γ per row, in [0, 1]; rows with `valid` False get 0."""
        return _zero_where_invalid(self.recalibrate(self.probability(X)), valid)

    def raw_gamma(self, X, valid: np.ndarray | None = None) -> np.ndarray:  # noqa: N803
        """The model's probability before any recalibration map (what `set_recalibration`
        fits the map on); rows with `valid` False get 0."""
        return _zero_where_invalid(self.probability(X), valid)

    def predict_proba(self, X) -> np.ndarray:  # noqa: N803
        """N×2: [1 − γ, γ]."""
        gamma = self.gamma(X)
        return np.column_stack([1.0 - gamma, gamma])

    def describe_training(self, **info):
        """Record where the model was trained (run, split seed, ...), saved with it."""
        check_is_fitted(self)
        self.training_ = {**self.training_, **info}
        return self

    def set_gate_curve(self, gamma: np.ndarray, correct: np.ndarray,
                       raw: np.ndarray | None = None):
        """Remember the training queries' final γ and correctness, to pick γ0 later (and,
        once the model has a recalibration map, the same γ before it: `raw`)."""
        curve = {"gamma": np.asarray(gamma, float).tolist(),
                 "correct": np.asarray(correct, bool).tolist()}
        if raw is not None:
            curve["raw"] = np.asarray(raw, float).tolist()
        return self.describe_training(gate_curve=curve)

    def gate_for_precision(self, target: float) -> float:
        """The smallest γ0 whose accepted training queries reach `target` precision."""
        from .gate import gate_for_precision

        curve = self.training_.get("gate_curve") if hasattr(self, "training_") else None
        if not curve:
            raise ModelFileError("this model has no gate curve; train it with `trustloc train`, "
                                 "or give --gate")
        return gate_for_precision(np.array(curve["gamma"]), np.array(curve["correct"]), target)

    def set_recalibration(self, gamma: np.ndarray, correct: np.ndarray,
                          method: str = "sigmoid"):
        """Map γ to the rate of correct poses observed on labelled queries (their final
        poses' γ before any map, `raw_gamma`, and correctness; a map set before is
        replaced, not composed): Platt scaling (`sigmoid`, two parameters: enough
        with ~20 queries), `beta` calibration (Kull et al., AISTATS 2017: three, the
        logarithms of γ and of 1 − γ weighted apart, so the map can bend differently near 0
        and near 1; Platt's is the case of equal weights) or `isotonic` (a step function:
        needs ~100). γ0s chosen before are no longer valid: the gate curve is recalibrated
        with it."""
        gamma = np.asarray(gamma, np.float64)
        correct = np.asarray(correct, bool)
        curve = self.training_.get("gate_curve")
        if curve and getattr(self, "recalibration_", None) and "raw" not in curve:
            raise ValueError("this model's gate curve was kept only after its earlier "
                             "recalibration (an older trustloc): recalibrate the model it was "
                             "made from instead")
        if correct.all() or not correct.any():
            raise ValueError(f"recalibration needs right and wrong poses among the "
                             f"{len(correct)} labelled queries")
        if method == "sigmoid":
            from sklearn.linear_model import LogisticRegression

            fit = LogisticRegression(C=1e6, max_iter=1000).fit(logit(gamma)[:, None], correct)
            # a ≥ 0 keeps the ranking (a < 0 would say γ is backwards on these few queries;
            # then only the base rate is learnt)
            self.recalibration_ = {"method": "sigmoid", "a": max(float(fit.coef_[0, 0]), 0.0),
                                   "b": float(fit.intercept_[0])}
            if fit.coef_[0, 0] < 0:
                self.recalibration_["b"] = float(logit(np.array([correct.mean()]))[0])
        elif method == "beta":
            self.recalibration_ = _fit_beta(gamma, correct)
        elif method == "isotonic":
            from sklearn.isotonic import IsotonicRegression

            fit = IsotonicRegression(y_min=0.0, y_max=1.0, out_of_bounds="clip").fit(gamma,
                                                                                 correct)
            self.recalibration_ = {"method": "isotonic", "x": fit.X_thresholds_.tolist(),
                                   "y": fit.y_thresholds_.tolist()}
        else:
            raise ValueError(f"recalibration method must be one of "
                             f"{', '.join(RECALIBRATION_METHODS)}, not {method!r}")
        self.recalibration_["num_queries"] = int(len(correct))
        if curve:
            raw = np.array(curve.get("raw", curve["gamma"]))
            self.set_gate_curve(self.recalibrate(raw), curve["correct"], raw)
        return self

    def recalibrate(self, gamma: np.ndarray) -> np.ndarray:
        """γ through the recalibration map, if the model has one."""
        rec = getattr(self, "recalibration_", None)
        if not rec:
            return gamma
        if rec["method"] == "sigmoid":
            z = rec["a"] * logit(gamma) + rec["b"]
            return sigmoid(z)
        if rec["method"] == "beta":
            log_gamma, log_rest = _beta_inputs(gamma).T
            return sigmoid(rec["a"] * log_gamma - rec["b"] * log_rest + rec["c"])
        return np.interp(gamma, rec["x"], rec["y"])


RECALIBRATION_METHODS = ("sigmoid", "beta", "isotonic")


def _beta_inputs(gamma: np.ndarray) -> np.ndarray:
    """N×2: ln γ and ln(1 − γ), γ clipped as `logit` clips it."""
    p = np.clip(np.asarray(gamma, np.float64), 1e-6, 1 - 1e-6)
    return np.stack([np.log(p), np.log1p(-p)], axis=1)


def _fit_beta(gamma: np.ndarray, correct: np.ndarray) -> dict:
    """Beta calibration's map σ(a·ln γ − b·ln(1 − γ) + c) with a, b ≥ 0 (the map then
    keeps the ranking): a weight fitted below 0 is set to 0 and the other refitted, as Kull
    et al. do; both below 0 learns the base rate alone."""
    from sklearn.linear_model import LogisticRegression

    inputs = _beta_inputs(gamma) * [1.0, -1.0]  # columns weighted by a and by b
    kept = [0, 1]
    while kept:
        fit = LogisticRegression(C=1e6, max_iter=1000).fit(inputs[:, kept], correct)
        weights = fit.coef_[0]
        if (weights >= 0).all():
            break
        kept = [k for k, w in zip(kept, weights, strict=True) if w >= 0]
    out = {"method": "beta", "a": 0.0, "b": 0.0,
           "c": float(logit(np.array([correct.mean()]))[0])}
    if kept:
        out.update({"ab"[k]: float(w) for k, w in zip(kept, fit.coef_[0], strict=True)})
        out["c"] = float(fit.intercept_[0])
    return out


def sigmoid(z: np.ndarray) -> np.ndarray:
    """1 / (1 + e^−z), stable for |z| ≫ 1; the inverse of `logit`."""
    return np.exp(-np.logaddexp(0.0, -z))


def logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(np.asarray(p, np.float64), 1e-6, 1 - 1e-6)
    return np.log(p / (1 - p))


class ConfidenceModel(TrainingRecord, ClassifierMixin, BaseEstimator):
    """Standardisation + logistic regression over named candidate features; a scikit-learn
    binary classifier (clone, get_params, GridSearchCV, CalibratedClassifierCV, GroupKFold).

    Parameters
    ----------
    features : a feature-set name (`confidence.features.FEATURE_SETS`), a list of feature
        names, or None (any N×F matrix; its columns are named x0, x1, ...). The columns of
        every X are these features, in order.
    C : inverse L2 regularisation strength of the logistic regression.
    seed : the solver's random_state.
    threshold : (metres, degrees) at which the training labels call a pose correct; kept with
        the model so an evaluation uses the same definition.

    Fitted attributes: `features_`, `n_features_in_`, `classes_`, `mean_`, `scale_`, `coef_`,
    `intercept_`, `threshold_`, `training_` (counts and feature statistics; `trustloc train`
    adds the run and split through `describe_training`, and the gate curve).

    `predict_proba` is N×2 ([1 − γ, γ]); `gamma(X, valid)` is γ alone, 0 where `valid` is
    False (a candidate without a pose or inliers).
    """

    def __init__(self, features: str | tuple[str, ...] | None = None, C: float = 1.0,  # noqa: N803
                 seed: int = 0, threshold: tuple[float, float] = (1.0, 10.0)) -> None:
        self.features = features
        self.C = C
        self.seed = seed
        self.threshold = threshold

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.classifier_tags.multi_class = False  # correct or not
        return tags

    def _names(self, num_columns: int) -> tuple[str, ...]:
        if self.features is None:
            return tuple(f"x{i}" for i in range(num_columns))
        return resolve_features(self.features)

    def fit(self, X, y) -> ConfidenceModel:  # noqa: N803
        X, y = validate_data(self, X, y, dtype=np.float64)  # noqa: N806
        check_classification_targets(y)
        names = self._names(X.shape[1])
        if len(names) != X.shape[1]:
            raise ValueError(f"expected an N×{len(names)} matrix of {', '.join(names)}, got "
                             f"shape {X.shape}")
        classes = np.unique(y)
        if len(classes) < 2:
            raise ValueError("training needs both correct and incorrect candidates; got one "
                             "class")
        if len(classes) > 2:
            raise ValueError(f"Only binary classification is supported (correct or not); got "
                             f"{len(classes)} classes")
        if not (np.isfinite(self.C) and self.C > 0):
            raise ValueError(f"C must be a positive number, got {self.C!r}")
        positive = y == classes[1]
        scaler = StandardScaler().fit(X)
        logistic = LogisticRegression(C=self.C, random_state=self.seed, max_iter=1000)
        logistic.fit(scaler.transform(X), positive)
        self.features_ = names
        self.classes_ = classes
        self.mean_ = scaler.mean_.copy()
        self.scale_ = scaler.scale_.copy()
        self.coef_ = logistic.coef_[0].copy()
        self.intercept_ = float(logistic.intercept_[0])
        self.threshold_ = (float(self.threshold[0]), float(self.threshold[1]))
        self.training_ = {"num_candidates": int(len(y)), "num_correct": int(positive.sum()),
                          "feature_mean": self.mean_.tolist(),
                          "feature_std": self.scale_.tolist()}
        return self

    def decision_function(self, X) -> np.ndarray:  # noqa: N803
        check_is_fitted(self)
        X = validate_data(self, X, reset=False, dtype=np.float64)  # noqa: N806
        return ((X - self.mean_) / self.scale_) @ self.coef_ + self.intercept_

    def probability(self, X) -> np.ndarray:  # noqa: N803
        z = self.decision_function(X)
        return sigmoid(z)

    def predict(self, X) -> np.ndarray:  # noqa: N803
        positive = self.decision_function(X) >= 0  # checks it is fitted first
        return self.classes_[positive.astype(int)]

    def to_dict(self) -> dict:
        check_is_fitted(self)
        return {"schema_version": SCHEMA_VERSION, "kind": KIND,
                "features": list(self.features_), "C": float(self.C), "seed": int(self.seed),
                "scaler": {"mean": self.mean_.tolist(), "scale": self.scale_.tolist()},
                "weights": self.coef_.tolist(), "bias": self.intercept_,
                "training_threshold": {"t_m": self.threshold_[0], "R_deg": self.threshold_[1]},
                "training": self.training_,
                **({"recalibration": self.recalibration_}
                   if getattr(self, "recalibration_", None) else {})}

    def save(self, path: str | Path) -> None:
        from core.jsonfile import write_json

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
            thr = data["training_threshold"]
            names = resolve_features(tuple(data["features"]))
            model = cls(names, float(data.get("C", 1.0)), int(data.get("seed", 0)),
                        (float(thr["t_m"]), float(thr["R_deg"])))
            model.features_ = names
            model.n_features_in_ = len(names)
            model.classes_ = np.array([False, True])
            model.mean_ = np.asarray(data["scaler"]["mean"], np.float64)
            model.scale_ = np.asarray(data["scaler"]["scale"], np.float64)
            model.coef_ = np.asarray(data["weights"], np.float64)
            model.intercept_ = float(data["bias"])
            model.threshold_ = model.threshold
            model.training_ = data.get("training", {})
            if data.get("recalibration"):
                model.recalibration_ = _recalibration(data["recalibration"])
        except (KeyError, TypeError, ValueError) as err:
            raise ModelFileError(f"{path}: malformed model: {err}") from None
        n = len(names)
        if not (model.mean_.shape == model.scale_.shape == model.coef_.shape == (n,)):
            raise ModelFileError(f"{path}: scaler and weights do not match {n} features")
        _validate(path, data, model)
        if features is not None and tuple(features) != model.features_:
            raise ModelFileError(f"{path}: the model uses features {list(model.features_)}, "
                                 f"not {list(features)}")
        return model


def _recalibration(data: dict) -> dict:
    """A recalibration map as read from a model file, checked."""
    if data["method"] == "sigmoid":
        out = {"method": "sigmoid", "a": float(data["a"]), "b": float(data["b"])}
        if not (np.isfinite(out["a"]) and np.isfinite(out["b"])):
            raise ValueError("recalibration parameters must be finite")
    elif data["method"] == "beta":
        out = {"method": "beta", **{k: float(data[k]) for k in "abc"}}
        if not all(np.isfinite(out[k]) for k in "abc") or out["a"] < 0 or out["b"] < 0:
            raise ValueError("beta recalibration needs finite parameters, a and b ≥ 0")
    elif data["method"] == "isotonic":
        x, y = np.asarray(data["x"], np.float64), np.asarray(data["y"], np.float64)
        if x.ndim != 1 or x.shape != y.shape or not len(x) or np.any(np.diff(x) < 0) \
                or np.any((y < 0) | (y > 1)):
            raise ValueError("isotonic recalibration needs increasing x and y in [0, 1]")
        out = {"method": "isotonic", "x": x.tolist(), "y": y.tolist()}
    else:
        raise ValueError(f"unknown recalibration method {data['method']!r}")
    out["num_queries"] = int(data.get("num_queries", 0))
    return out


def file_digest(path: str | Path) -> str:
    """SHA-256 of a model file: what binds a gate model to the ranker whose choices it was
    fitted on."""
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def load_gate_model(path: str | Path, ranker_path: str | Path, ranker):
    """A gate model (`trustloc train --gate-out`) checked to belong to the ranker in
    `ranker_path`: fitted on that very model's choices, with its features."""
    gate = load_model(path, ranker.features_)
    digest = gate.training_.get("ranker_sha256")
    if digest is None:
        raise ModelFileError(f"{path}: not a gate model (write one with `trustloc train "
                             "--gate-out`)")
    if digest != file_digest(ranker_path):
        raise ModelFileError(f"{path}: fitted on the choices of another model than "
                             f"{ranker_path} (retrained or recalibrated since?); train both "
                             "again with `trustloc train --out M --gate-out G`")
    return gate


def load_model(path: str | Path, features: tuple[str, ...] | None = None):
    """A confidence model of either kind from its file: the paper's logistic model (JSON) or
    the boosted one (skops, `confidence.boosted`), told apart by the file's content."""
    path = Path(path)
    try:
        with path.open("rb") as handle:
            head = handle.read(2)
    except OSError as err:
        raise ModelFileError(f"{path}: cannot read the model: {err}") from None
    if head == b"PK":  # a zip archive: skops' format
        from .boosted import BoostedConfidenceModel

        return BoostedConfidenceModel.load(path, features)
    return ConfidenceModel.load(path, features)
