"""Grouped cross-validation, bootstrap intervals, the gate metrics, and both model kinds'
files."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from confidence import metrics as cm
from confidence.boosted import BoostedConfidenceModel
from confidence.compare import compare, cross_validate
from confidence.model import ConfidenceModel, ModelFileError, load_model
from confidence.table import CandidateTable
from confidence.validation import (
    _pr,
    _ranking,
    _resampled_ranking,
    _Rows,
    bootstrap,
    gate_metrics,
    out_of_fold,
    query_folds,
)

THRESHOLD = (1.0, 10.0)


def _table(num_queries: int = 60, per_query: int = 5, seed: int = 0) -> CandidateTable:
    """Candidates whose correctness depends on inliers and on a rival-like second feature,
    so that a model can do better than the inlier count but not perfectly."""
    rng = np.random.default_rng(seed)
    n = num_queries * per_query
    query = np.repeat([f"q{i:03d}" for i in range(num_queries)], per_query)
    inliers = rng.integers(5, 300, n).astype(float)
    other = rng.random(n)
    correct = rng.random(n) < 1 / (1 + np.exp(-(inliers - 150) / 40 + 3 * (other - 0.5)))
    t_err = np.where(correct, 0.2, 5.0)
    features = {"inliers": inliers, "query_coverage": rng.random(n), "db_coverage": other}
    unmapped = np.isin(query, [f"q{i:03d}" for i in range(5)])
    return CandidateTable(query, np.array([f"db{i}" for i in range(n)]),
                          np.tile(np.arange(per_query), num_queries), np.full(n, 20),
                          np.ones(n, bool), features, t_err, np.zeros(n),
                          {"unmapped": unmapped})


def test_grouped_cv_never_tests_a_query_with_a_model_that_saw_it():
    table = _table()
    seen: list[set] = []

    def fit(train):
        trained_on = set(train.query)
        seen.append(trained_on)

        def score(test):
            assert not trained_on & set(test.query)
            return test.features["inliers"]
        return score

    scores, folds = out_of_fold(table, fit, k=5, seed=1)
    assert len(seen) == 5 and np.all(np.isfinite(scores))
    tested = np.concatenate(folds)
    assert sorted(tested) == sorted(set(table.query))  # every query exactly once
    assert len(tested) == len(set(tested))
    for fold, trained_on in zip(folds, seen, strict=True):
        assert trained_on == set(table.query) - set(fold)
    with pytest.raises(ValueError, match="2 ≤ K"):
        query_folds(table.query, 1)


@st.composite
def _small_tables(draw):
    """Tables of a few queries with ties everywhere: inliers and scores from a few values,
    rows without a pose or below 3 correspondences, queries with no right candidate."""
    per_query = draw(st.lists(st.integers(1, 4), min_size=1, max_size=7))
    n = sum(per_query)
    values = st.lists(st.sampled_from([0.0, 5.0, 12.0, 40.0]), min_size=n, max_size=n)
    flags = st.lists(st.booleans(), min_size=n, max_size=n)
    query = np.repeat([f"q{i}" for i in range(len(per_query))], per_query)
    rank = np.concatenate([np.arange(k) for k in per_query])
    correct, posed, many = (np.array(draw(flags)) for _ in range(3))
    inliers = np.array(draw(values))
    table = CandidateTable(query, np.array([f"db{i}" for i in range(n)]), rank,
                           np.where(many, 20, 2), posed, {"inliers": inliers},
                           np.where(correct, 0.2, 5.0), np.zeros(n), {})
    score = np.array(draw(st.lists(st.sampled_from([0.1, 0.5, 0.9]), min_size=n, max_size=n)))
    draws = np.array(draw(st.lists(st.lists(st.integers(0, len(per_query) - 1),
                                            min_size=len(per_query), max_size=len(per_query)),
                                   min_size=1, max_size=5)))
    return table, {"inliers": inliers, "score": score}, draws


@settings(max_examples=200, deadline=None)
@given(case=_small_tables())
def test_resampled_ranking_is_the_ranking_of_each_resampled_table(case):
    """Every bootstrap sample's metrics at once equal the metrics of the sample's queries
    stacked one after the other (a query drawn twice as two), computed sample by sample."""
    table, scores, draws = case
    rows = _Rows.of(table, THRESHOLD)
    batched = _resampled_ranking(rows, scores, draws)
    groups = [np.nonzero(rows.qid == q)[0] for q in range(draws.shape[1])]
    for k, drawn in enumerate(draws):
        taken = np.concatenate([groups[q] for q in drawn])
        qid = np.concatenate([np.full(len(groups[q]), i) for i, q in enumerate(drawn)])
        expected = _ranking(rows.take(taken, qid), {s: v[taken] for s, v in scores.items()})
        for s, metrics in expected.items():
            for m, v in metrics.items():
                got = batched[s][m][k]
                assert (np.isnan(got) if v is None else got == pytest.approx(v, abs=1e-12)), \
                    (s, m, k)


def test_bootstrap_interval_of_a_known_difference_covers_it():
    table = _table(num_queries=200)
    labels = table.labels(*THRESHOLD)
    oracle = labels.astype(float) + table.features["inliers"] / 1000  # always picks right
    same = bootstrap(table, {"inliers": table.features["inliers"],
                             "copy": table.features["inliers"].copy()}, THRESHOLD,
                     num_samples=200)
    assert same["copy"]["accuracy"]["difference_interval"] == [0.0, 0.0]
    result = bootstrap(table, {"inliers": table.features["inliers"], "oracle": oracle},
                       THRESHOLD, num_samples=300)
    acc = result["oracle"]["accuracy"]
    queries = np.unique(table.query)
    any_right = np.mean([labels[table.query == q].any() for q in queries])
    assert acc["value"] == pytest.approx(any_right)
    known = acc["value"] - result["inliers"]["accuracy"]["value"]
    lo, hi = acc["difference_interval"]
    assert lo <= known <= hi and lo > 0  # the difference, and it is no noise
    lo, hi = acc["interval"]
    assert lo <= acc["value"] <= hi < 1.0 + 1e-12


@given(st.lists(st.tuples(st.integers(0, 6), st.booleans()), min_size=1, max_size=40))
def test_numpy_pr_auc_and_ap_are_scikit_learns(pairs):
    score = np.array([p[0] for p in pairs], float)
    labels = np.array([p[1] for p in pairs])
    got = _pr(score, labels)
    if not labels.any():
        assert got == (None, None)
        return
    assert got[0] == pytest.approx(cm.pr_auc(score, labels), abs=1e-12)
    assert got[1] == pytest.approx(cm.average_precision(score, labels), abs=1e-12)


def test_gate_metrics_choose_the_threshold_on_training_and_measure_on_test():
    train = (np.array([0.9, 0.8, 0.7, 0.6, 0.5]), np.array([True, True, True, False, True]))
    test = (np.array([0.95, 0.75, 0.72, 0.4]), np.array([True, False, True, True]),
            np.array([False, False, True, False]))
    g = gate_metrics(train, test, targets=(1.0, 0.75))
    assert g["1.0"]["threshold"] == 0.7  # the lowest γ0 whose training finals are all right
    assert g["1.0"]["accepted_mapped"] == pytest.approx(2 / 3)
    assert g["1.0"]["precision"] == pytest.approx(2 / 3)
    assert g["1.0"]["accepted_unmapped"] == 1.0
    assert g["0.75"]["threshold"] == 0.5


def test_compare_and_cross_validate_report_every_model():
    train, test = _table(seed=0), _table(seed=1)
    models = {"full": ("full", "logistic"), "full/boosted": ("full", "boosted")}
    result = compare(train, test, THRESHOLD, models, num_samples=50)
    assert set(result["ranking"]) == {"inliers", "full", "full/boosted"}
    assert set(result["gate"]["full"]) == {"0.8", "0.9", "0.95"}
    cv = cross_validate(train, THRESHOLD, 4, {"full": ("full", "logistic")}, num_samples=50)
    assert cv["k"] == 4 and set(cv["gate"]) == {"inliers", "full"}
    # the logistic model uses the second feature: it beats the inlier count out of fold
    assert cv["ranking"]["full"]["pr_auc_extended"]["value"] > \
        cv["ranking"]["inliers"]["pr_auc_extended"]["value"]


@pytest.mark.parametrize("kind", ["logistic", "boosted"])
def test_recalibrated_gate_is_the_ranker_platt_scaled_on_out_of_fold_finals(kind, tmp_path):
    """The default gate model keeps the ranker's order, its map and gate curve come from the
    training finals scored by rankers that never saw their query (a brute-force reference
    refits them), it survives a round trip, and a later recalibration replaces its map."""
    from confidence.compare import fit_gate_model, fit_model, make_model
    from confidence.model import logit, sigmoid
    from confidence.table import extended, gamma_of, rerank

    train, test = _table(seed=0), _table(seed=1)
    ranker = fit_model(make_model("full", kind, THRESHOLD), extended(train), "full", THRESHOLD)
    gate = fit_gate_model(ranker, train, kind, THRESHOLD)
    assert gate.training_["gate_method"] == "recalibrate"
    assert gate.recalibration_["method"] == "sigmoid" and gate.recalibration_["a"] > 0

    reference = np.full(len(train), np.nan)
    for part in query_folds(train.query, 5, 0):
        held = np.isin(train.query, part)
        fold = fit_model(make_model("full", kind, THRESHOLD), extended(train.subset(~held)),
                         "full", THRESHOLD)
        reference[held] = gamma_of(fold, train.subset(held))
    rows = rerank(train, gamma_of(ranker, train))
    rows = rows[train.valid[rows]]
    curve = gate.training_["gate_curve"]
    np.testing.assert_allclose(curve["raw"], reference[rows])
    assert not np.allclose(curve["raw"], gamma_of(ranker, train)[rows])  # not in-sample
    np.testing.assert_allclose(curve["gamma"], gate.recalibrate(np.array(curve["raw"])))
    assert curve["correct"] == train.labels(*THRESHOLD)[rows].tolist()

    before, after = gamma_of(ranker, test), gamma_of(gate, test)
    order = np.argsort(before, kind="stable")
    assert np.all(np.diff(after[order]) >= 0) and not np.allclose(before, after)
    path = tmp_path / ("gate.skops" if kind == "boosted" else "gate.json")
    gate.save(path)
    np.testing.assert_array_equal(gamma_of(load_model(path), test), after)

    raw = gamma_of(gate, test, recalibrated=False)
    np.testing.assert_array_equal(raw, before)
    curve_raw = curve["raw"]
    gate.set_recalibration(raw[test.valid], test.labels(*THRESHOLD)[test.valid])
    rec = gate.recalibration_
    np.testing.assert_allclose(gamma_of(gate, test),
                               np.where(test.valid, sigmoid(rec["a"] * logit(raw) + rec["b"]),
                                        0.0))  # replaced, not composed with the first map
    curve = gate.training_["gate_curve"]
    assert curve["raw"] == curve_raw
    np.testing.assert_allclose(curve["gamma"], gate.recalibrate(np.array(curve_raw)))

    refit = fit_gate_model(ranker, train, kind, THRESHOLD, method="refit")
    assert refit.training_["gate_method"] == "refit"
    assert not getattr(refit, "recalibration_", None)
    with pytest.raises(ValueError, match="gate method"):
        fit_gate_model(ranker, train, kind, THRESHOLD, method="platt")


def test_compare_reports_a_control_gate_beside_the_default():
    train, test = _table(seed=0), _table(seed=1)
    models = {"full": ("full", "logistic")}
    both = compare(train, test, THRESHOLD, models, num_samples=20,
                   gate_methods=("recalibrate", "refit"))
    alone = compare(train, test, THRESHOLD, models, num_samples=20, gate_methods=("refit",))
    assert set(both["gate"]) == {"inliers", "full", "full [refit gate]"}
    assert both["gate"]["full [refit gate]"] == alone["gate"]["full"]
    assert both["gate"]["full"] != alone["gate"]["full"]
    cv = cross_validate(train, THRESHOLD, 4, models, num_samples=20,
                        gate_methods=("recalibrate", "refit"))
    cv_alone = cross_validate(train, THRESHOLD, 4, models, num_samples=20,
                              gate_methods=("refit",))
    assert cv["gate"]["full [refit gate]"] == cv_alone["gate"]["full"]


@pytest.mark.parametrize("kind", ["logistic", "boosted", "boosted-monotone"])
def test_save_load_round_trip_gives_identical_gamma(kind, tmp_path):
    table = _table()
    X, y = table.matrix(("inliers", "query_coverage", "db_coverage")), table.labels()  # noqa: N806
    if kind == "logistic":
        model, path = ConfidenceModel("full").fit(X, y), tmp_path / "m.json"
    else:
        model = BoostedConfidenceModel("full", max_iter=30, monotone=kind != "boosted").fit(
            X, y, groups=table.query)
        path = tmp_path / "m.skops"
    model.set_gate_curve(np.array([0.2, 0.9]), np.array([False, True]))
    model.save(path)
    loaded = load_model(path)
    assert type(loaded) is type(model)
    assert getattr(loaded, "monotone", False) == (kind == "boosted-monotone")
    np.testing.assert_array_equal(loaded.gamma(X), model.gamma(X))
    assert loaded.gate_for_precision(1.0) == 0.9
    with pytest.raises(ModelFileError, match="uses features"):
        load_model(path, features=("inliers",))


def _banded(seed: int, n: int = 800):
    """Candidates right only in a band of inliers (50–150) without a strong rival: a
    relation no sensible confidence should learn to be non-monotone in."""
    rng = np.random.default_rng(seed)
    X = np.column_stack([rng.uniform(0, 300, n), rng.uniform(0, 3, n), rng.uniform(0, 10, n)])  # noqa: N806
    y = (X[:, 0] > 50) & (X[:, 0] < 150) & (X[:, 1] < 1.0)
    return X, y ^ (rng.random(n) < 0.05)


@settings(max_examples=8, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_a_monotone_boosted_model_keeps_gamma_monotone_where_the_plain_one_does_not(seed):
    """`monotone`: on data right only in a band of inliers, γ still never falls as inliers
    grow nor rises as the far rival grows (each swept with the other features fixed), while
    the unconstrained trees follow the band down."""
    X, y = _banded(seed)  # noqa: N806
    names = ("inliers", "rival_ratio", "depth_range")
    monotone = BoostedConfidenceModel(names, max_iter=40, monotone=True).fit(X, y)
    plain = BoostedConfidenceModel(names, max_iter=40).fit(X, y)
    rng = np.random.default_rng(seed + 1)
    grid = np.linspace(0, 300, 61)
    drops = []
    for base in X[rng.choice(len(X), 5, replace=False)]:
        sweep = np.repeat(base[None], len(grid), axis=0)
        sweep[:, 0] = grid
        assert np.all(np.diff(monotone.gamma(sweep)) >= -1e-12)
        drops.append(np.diff(plain.gamma(sweep)).min())
        sweep = np.repeat(base[None], 31, axis=0)
        sweep[:, 1] = np.linspace(0, 3, 31)
        assert np.all(np.diff(monotone.gamma(sweep)) <= 1e-12)
    assert min(drops) < -0.05  # the constraint is what keeps it monotone
    assert monotone.training_["monotone"] and not plain.training_["monotone"]


def test_a_model_file_of_another_kind_or_schema_is_refused(tmp_path):
    import skops.io
    from sklearn.linear_model import LogisticRegression

    table = _table()
    X, y = table.matrix(("inliers",)), table.labels()  # noqa: N806
    foreign = tmp_path / "foreign.skops"
    skops.io.dump(LogisticRegression().fit(X, y), foreign)
    with pytest.raises(ModelFileError, match="not a trustloc.confidence.boosted"):
        load_model(foreign)
    old = tmp_path / "old.skops"
    model = BoostedConfidenceModel("inliers", max_iter=20).fit(X, y)
    model.save(old)
    model.schema_version_ = 99
    skops.io.dump(model, old)
    with pytest.raises(ModelFileError, match="schema version 99"):
        load_model(old)
    json_model = tmp_path / "m.json"
    json_model.write_text(json.dumps({"schema_version": 1, "kind": "trustloc.other"}))
    with pytest.raises(ModelFileError):
        load_model(json_model)
    with pytest.raises(ModelFileError, match="cannot read"):
        load_model(tmp_path / "missing.skops")


def test_recalibration_fixes_a_miscalibrated_gamma_and_keeps_its_ranking():
    rng = np.random.default_rng(3)
    table = _table()
    model = ConfidenceModel("inliers").fit(table.matrix(("inliers",)), table.labels())

    def draw(n):  # overconfident: γ = 0.8 is right 43% of the time (a Platt-shaped error)
        gamma = rng.uniform(0.05, 0.95, n)
        truth = 1 / (1 + np.exp(-(0.6 * np.log(gamma / (1 - gamma)) - 1.0)))
        return gamma, rng.random(n) < truth

    g_fit, y_fit = draw(60)
    g_test, y_test = draw(4000)
    assert cm.reliability(g_test, y_test)["ece"] > 0.12
    model.set_recalibration(g_fit, y_fit, "sigmoid")
    after = model.recalibrate(g_test)
    assert cm.reliability(after, y_test)["ece"] < 0.06
    assert np.all(np.diff(after[np.argsort(g_test)]) >= 0)  # the ranking is kept
    g_big, y_big = draw(400)
    model.set_recalibration(g_big, y_big, "isotonic")
    assert cm.reliability(model.recalibrate(g_test), y_test)["ece"] < 0.06
    with pytest.raises(ValueError, match="right and wrong"):
        model.set_recalibration(g_fit, np.ones(60, bool))


def test_beta_recalibration_bends_apart_near_0_and_1_and_survives_a_round_trip(tmp_path):
    rng = np.random.default_rng(4)
    table = _table()
    model = ConfidenceModel("inliers").fit(table.matrix(("inliers",)), table.labels())

    def draw(n):  # right with σ(2 ln γ − 0.3 ln(1 − γ) + 0.5): no Platt map is this
        gamma = rng.uniform(0.02, 0.98, n)
        truth = 1 / (1 + np.exp(-(2.0 * np.log(gamma) - 0.3 * np.log1p(-gamma) + 0.5)))
        return gamma, rng.random(n) < truth

    g_fit, y_fit = draw(3000)
    g_test, y_test = draw(20000)
    model.set_recalibration(g_fit, y_fit, "sigmoid")
    platt = cm.reliability(model.recalibrate(g_test), y_test)["ece"]
    model.set_recalibration(g_fit, y_fit, "beta")
    rec = model.recalibration_
    assert abs(rec["a"] - 2.0) < 0.3 and abs(rec["b"] - 0.3) < 0.3 and abs(rec["c"] - 0.5) < 0.3
    after = model.recalibrate(g_test)
    assert cm.reliability(after, y_test)["ece"] < min(0.02, platt / 2)
    assert np.all(np.diff(after[np.argsort(g_test)]) >= 0)
    model.save(tmp_path / "beta.json")
    np.testing.assert_array_equal(load_model(tmp_path / "beta.json").recalibrate(g_test), after)
    # γ backwards on the labelled queries: neither weight may turn the ranking, the base rate
    model.set_recalibration(g_fit, ~y_fit, "beta")
    assert model.recalibration_["a"] == model.recalibration_["b"] == 0.0
    np.testing.assert_allclose(model.recalibrate(g_test), (~y_fit).mean())


def test_calibrate_cli_writes_a_model_that_ranks_the_same(tiny_run, tiny_model, tmp_path):
    from pipeline.cli import main
    from pipeline.runs import run_table

    out = tmp_path / "recalibrated.json"
    assert main(["-q", "calibrate", str(tiny_run), "--model", str(tiny_model), "--out",
                 str(out), "--queries", "10"]) == 0
    data = json.loads(out.read_text())
    assert data["recalibration"]["method"] == "sigmoid"
    assert data["training"]["recalibration"]["on"] == "candidates"
    assert data["training"]["recalibration"]["num_queries"] == 10
    assert data["training"]["recalibration"]["num_measured"] > 0
    _, table = run_table(tiny_run)
    X = table.matrix(tuple(data["features"]))  # noqa: N806
    before, after = load_model(tiny_model).gamma(X), load_model(out).gamma(X)
    order = np.argsort(before, kind="stable")
    assert np.all(np.diff(after[order]) >= -1e-12)
    # fitted on the final poses alone: another map, the same ranking
    finals_only = tmp_path / "finals.json"
    assert main(["-q", "calibrate", str(tiny_run), "--model", str(tiny_model), "--out",
                 str(finals_only), "--queries", "10", "--on", "finals"]) == 0
    other = json.loads(finals_only.read_text())
    assert other["training"]["recalibration"]["on"] == "finals"
    assert other["recalibration"] != data["recalibration"]
    again = load_model(finals_only).gamma(X)
    assert np.all(np.diff(again[order]) >= -1e-12)
    assert main(["-q", "calibrate", str(tiny_run), "--model", str(tiny_model), "--out",
                 str(tmp_path / "x.json"), "--queries", "3"]) == 2
    # a recalibrated model recalibrated again: the new map replaces the first, and the ECE
    # it reports after is the written model's own on the queries it did not label
    from confidence.table import gamma_of
    from confidence.validation import finals

    twice = tmp_path / "twice.json"
    assert main(["-q", "calibrate", str(tiny_run), "--model", str(out), "--out", str(twice),
                 "--queries", "10", "--seed", "1"]) == 0
    report = json.loads(twice.read_text())["training"]["recalibration"]
    query, gamma, correct, _ = finals(table, gamma_of(load_model(twice), table),
                                      load_model(twice).threshold_)
    labelled = np.random.default_rng(1).choice(np.unique(query), 10, replace=False)
    unlabelled = ~np.isin(query, labelled)
    assert report["ece_after"] == pytest.approx(
        cm.reliability(gamma[unlabelled], correct[unlabelled])["ece"])


def test_evaluate_cv_tests_every_query_once_with_intervals(tiny_run, tiny_model, tmp_path):
    from pipeline.cli import main

    out = tmp_path / "eval"
    assert main(["-q", "evaluate", str(tiny_run), "--model", str(tiny_model), "--out",
                 str(out), "--cv", "4"]) == 0
    cv = json.loads((out / "metrics.json").read_text())["cross_validation"]
    assert cv["k"] == 4 and cv["num_queries"] == 16
    assert cv["model"] == {"features": ["inliers", "query_coverage", "db_coverage"],
                           "kind": "logistic"}
    row = cv["ranking"]["inliers+query_coverage+db_coverage"]["pr_auc_best"]
    lo, hi = row["interval"]
    assert lo <= row["value"] <= hi
    assert set(cv["gate"]["inliers"]) == {"0.8", "0.9", "0.95"}
    assert main(["-q", "evaluate", str(tiny_run), "--model", str(tiny_model), "--out",
                 str(tmp_path / "bad"), "--cv", "1"]) == 2


def test_train_boosted_through_the_cli_and_use_it(tiny_run, tmp_path):
    from pipeline.cli import main

    model = tmp_path / "boosted.skops"
    assert main(["-q", "train", str(tiny_run), "--out", str(model), "--kind", "boosted",
                 "--features", "all"]) == 0
    loaded = load_model(model)
    assert isinstance(loaded, BoostedConfidenceModel) and loaded.features_[-1] == \
        "retrieval_score"
    assert loaded.training_["run"] and loaded.training_["gate_curve"]["gamma"]
    assert main(["-q", "train", str(tiny_run), "--out", str(tmp_path / "b.json"), "--kind",
                 "boosted"]) == 2
    out = tmp_path / "eval"
    assert main(["-q", "evaluate", str(tiny_run), "--model", str(model), "--out",
                 str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["auc"]["best"]["confidence"] is not None
    assert "all" in metrics["ablation"] and "full+rival" in metrics["ablation"]


def test_gate_model_through_train_localize_and_evaluate(tiny_building, tiny_run, tmp_path,
                                                         capsys):
    """`train --gate-out` fits a gate model on the training queries' chosen candidates,
    bound to its ranker; `localize --gate-model` accepts each final pose on that model's γ
    of the ranker's choice against the gate model's own γ0; a gate model of another ranker
    is refused in one line; `evaluate --gate-model` reports its gate."""
    import shutil

    from confidence.compare import chosen_candidates
    from confidence.model import file_digest
    from confidence.table import gamma_of, held_out_queries
    from pipeline.cli import main
    from pipeline.runs import run_table

    ranker, gate = tmp_path / "m.json", tmp_path / "g.json"
    assert main(["-q", "train", str(tiny_run), "--out", str(ranker), "--gate-out", str(gate),
                 "--features", "full+rival"]) == 0
    ranker_model, gate_model = load_model(ranker), load_model(gate)
    assert gate_model.training_["ranker_sha256"] == file_digest(ranker)
    dataset, table = run_table(tiny_run)
    names = dataset.query_names()
    train_queries = set(names) - held_out_queries(names, 0.25, 0)
    train = table.subset(np.isin(table.query, sorted(train_queries)))
    chosen = chosen_candidates(train, ranker_model)
    assert gate_model.training_["num_candidates"] == len(chosen) == len(set(chosen.query))

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    assert main(["-q", "localize", str(tiny_building), "--out", str(run), "--model",
                 str(ranker), "--gate-model", str(gate), "--target-precision", "0.9"]) == 0
    rank_gamma, gate_gamma = gamma_of(ranker_model, table), gamma_of(gate_model, table)
    gamma0 = gate_model.gate_for_precision(0.9)
    rows = {(str(q), int(r)): i
            for i, (q, r) in enumerate(zip(table.query, table.rank, strict=True))}
    records = [json.loads(line) for line in (run / "queries.jsonl").read_text().splitlines()]
    assert len(records) == len(names)
    for record in records:
        assert record["gamma0"] == pytest.approx(gamma0)
        if record["chosen_rank"] is None:
            assert not record["accepted"]
            continue
        row = rows[(record["query"], record["chosen_rank"])]
        assert record["rank_gamma"] == pytest.approx(rank_gamma[row])
        assert record["gamma"] == pytest.approx(gate_gamma[row])
        assert record["accepted"] == (gate_gamma[row] >= gamma0)

    other = tmp_path / "other.json"
    data = json.loads(ranker.read_text())
    data["training"]["note"] = "retrained"
    other.write_text(json.dumps(data))
    capsys.readouterr()
    assert main(["-q", "localize", str(tiny_building), "--out", str(run), "--model",
                 str(other), "--gate-model", str(gate)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "fitted on the choices of another model" in err[0]
    assert main(["-q", "localize", str(tiny_building), "--out", str(run), "--model",
                 str(ranker), "--gate-model", str(ranker)]) == 1
    assert "not a gate model" in capsys.readouterr().err

    out = tmp_path / "eval"
    assert main(["-q", "evaluate", str(tiny_run), "--model", str(ranker), "--gate-model",
                 str(gate), "--out", str(out)]) == 0
    report = json.loads((out / "metrics.json").read_text())["gate_model"]
    assert report["target_precision"] == 0.95 and report["chosen_on"] == "train"
