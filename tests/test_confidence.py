"""The confidence module: coverage against brute force, the model, splits, metrics, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from confidence import metrics as cm
from confidence.coverage import coverage_map, coverage_score, coverage_scores, rectangle_sides
from confidence.model import ConfidenceModel, ModelFileError
from confidence.table import CandidateTable, best_per_query, extended, split_by_query
from pipeline.cli import main as cli


def brute_force_coverage(points, width, height, fraction):
    side_w, side_h = rectangle_sides(width, height, fraction)
    pix = np.floor(np.asarray(points, float)).astype(int).reshape(-1, 2)
    pix = pix[(pix[:, 0] >= 0) & (pix[:, 0] < width) & (pix[:, 1] >= 0) & (pix[:, 1] < height)]
    covered = np.zeros((height, width), bool)
    for r in range(height):
        for c in range(width):
            for pc, pr in pix:
                if c - (side_w - 1) // 2 <= pc <= c + side_w // 2 and (
                        r - (side_h - 1) // 2 <= pr <= r + side_h // 2):
                    covered[r, c] = True
                    break
    return covered


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 40), st.integers(1, 30), st.floats(0.01, 1.0),
       st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.floats(0, 1, exclude_max=True)),
                max_size=12))
def test_coverage_matches_brute_force(width, height, fraction, unit_points):
    points = np.array([(x * width, y * height) for x, y in unit_points]).reshape(-1, 2)
    expected = brute_force_coverage(points, width, height, fraction)
    np.testing.assert_array_equal(coverage_map(points, width, height, fraction), expected)
    assert coverage_score(points, width, height, fraction) == pytest.approx(expected.mean())


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 400))
def test_compressed_score_equals_full_map(seed, n):
    rng = np.random.default_rng(seed)
    points = rng.uniform([0, 0], [640, 480], size=(n, 2))
    assert coverage_score(points, 640, 480) == pytest.approx(
        coverage_map(points, 640, 480).mean(), abs=1e-12)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 140), st.integers(1, 60), st.floats(0.01, 1.0),
       st.lists(st.lists(st.tuples(st.floats(-0.1, 1.1), st.floats(-0.1, 1.1)), max_size=8),
                max_size=5))
def test_batched_scores_equal_each_set_brute_force(width, height, fraction, sets):
    """One pass over several inlier sets (words of 64 columns, runs crossing words, images
    wider than one word) equals the brute-force coverage of each set."""
    point_sets = [np.array([(x * width, y * height) for x, y in s]).reshape(-1, 2)
                  for s in sets]
    expected = [brute_force_coverage(p, width, height, fraction).mean() for p in point_sets]
    np.testing.assert_allclose(coverage_scores(point_sets, width, height, fraction), expected,
                               atol=1e-12)


def test_one_inlier_covers_the_rectangle_and_is_clipped_at_borders():
    width, height = 640, 480
    side_w, side_h = rectangle_sides(width, height)
    assert (side_w, side_h) == (43, 32)  # 42.67 -> 43, 32 -> 32
    assert coverage_score(np.array([[320.3, 240.7]]), width, height) == pytest.approx(
        side_w * side_h / (width * height))
    # in the top-left pixel: only the quarter of the rectangle inside the image remains
    corner = coverage_map(np.array([[0.5, 0.5]]), width, height)
    assert corner.sum() == ((side_w - 1) // 2 + 1) * ((side_h - 1) // 2 + 1)  # 22 x 16
    assert corner[0, 0] and not corner[side_h, side_w]
    assert coverage_score(np.zeros((0, 2)), width, height) == 0.0
    assert coverage_score(np.array([[-5.0, 10.0], [np.nan, 1.0]]), width, height) == 0.0


def _toy(n_queries=40, per_query=5, seed=0, separable=True):
    rng = np.random.default_rng(seed)
    query = np.repeat([f"q{i:03d}" for i in range(n_queries)], per_query)
    n = len(query)
    good = rng.random(n) < 0.3
    inliers = np.where(good, rng.uniform(50, 100, n), rng.uniform(0, 40, n))
    if not separable:
        inliers = rng.uniform(0, 100, n)
    cov = np.where(good, rng.uniform(0.3, 0.6, n), rng.uniform(0.0, 0.25, n))
    table = CandidateTable(query, np.array([f"db{i}" for i in range(n)]),
                           np.tile(np.arange(per_query), n_queries),
                           np.full(n, 10), np.ones(n, bool),
                           {"inliers": inliers, "query_coverage": cov, "db_coverage": cov * 0.9},
                           np.where(good, 0.1, 5.0), np.where(good, 1.0, 20.0))
    return table, good


def test_model_uses_coverage_where_the_inlier_count_cannot_tell():
    """Inlier counts drawn alike for right and wrong candidates, coverage apart: the full
    model ranks perfectly, the inlier count alone near chance (a model ignoring a feature,
    or one that only counts inliers, fails this)."""
    table, good = _toy(separable=False)
    model = ConfidenceModel("full").fit(table.matrix(("inliers", "query_coverage",
                                                      "db_coverage")), good)
    gamma = model.gamma(table.matrix(model.features_))
    assert cm.average_precision(gamma, good) == pytest.approx(1.0)
    assert gamma[good].min() > gamma[~good].max()
    inliers_only = ConfidenceModel("inliers").fit(table.matrix(("inliers",)), good)
    assert cm.average_precision(inliers_only.gamma(table.matrix(("inliers",))), good) < 0.6
    assert abs(model.coef_[0]) < min(abs(model.coef_[1:]))  # the weight is on coverage


@pytest.mark.filterwarnings("ignore::sklearn.exceptions.SkipTestWarning")
def test_model_is_a_scikit_learn_classifier():
    """Every applicable check of scikit-learn's check_estimator passes; the two it skips
    here need optional packages (pandas; the array API with SCIPY_ARRAY_API set)."""
    from sklearn.utils.estimator_checks import check_estimator

    results = check_estimator(ConfidenceModel(), on_fail=None)
    failed = [(r["check_name"], str(r["exception"])[:200]) for r in results
              if r["status"] == "failed"]
    skipped = {r["check_name"] for r in results if r["status"] == "skipped"}
    assert not failed and skipped <= {"check_array_api_input",
                                      "check_classifier_data_not_an_array"}, (failed, skipped)


def test_model_in_grid_search_and_calibration_grouped_by_query():
    from sklearn.base import clone
    from sklearn.calibration import CalibratedClassifierCV
    from sklearn.model_selection import GridSearchCV, GroupKFold

    table, good = _toy(n_queries=60, separable=False)
    x = table.matrix(("inliers", "query_coverage", "db_coverage"))
    model = ConfidenceModel("full", C=0.5, threshold=(0.5, 5.0))
    copy = clone(model)
    assert copy.get_params() == model.get_params() and copy is not model
    search = GridSearchCV(model, {"C": [0.01, 1.0, 100.0]}, cv=GroupKFold(3),
                          scoring="average_precision").fit(x, good, groups=table.query)
    assert search.best_estimator_.threshold_ == (0.5, 5.0)
    assert search.best_score_ > 0.95
    folds = list(GroupKFold(3).split(x, good, groups=table.query))  # no query on both sides
    calibrated = CalibratedClassifierCV(ConfidenceModel("full"), cv=folds)
    proba = calibrated.fit(x, good).predict_proba(x)
    assert proba.shape == (len(x), 2) and np.allclose(proba.sum(axis=1), 1.0)
    assert ConfidenceModel("full").fit(x, good).predict_proba(x).shape == (len(x), 2)


def test_json_round_trip_gives_identical_gamma(tmp_path):
    table, good = _toy(separable=False)
    model = ConfidenceModel("inliers+query").fit(table.matrix(("inliers", "query_coverage")),
                                                 good)
    path = tmp_path / "model.json"
    model.save(path)
    again = ConfidenceModel.load(path)
    x = table.matrix(model.features_)
    np.testing.assert_array_equal(again.predict_proba(x), model.predict_proba(x))
    data = json.loads(path.read_text())
    assert data["features"] == ["inliers", "query_coverage"]
    assert data["training_threshold"] == {"t_m": 1.0, "R_deg": 10.0}
    with pytest.raises(ModelFileError, match="uses features"):
        ConfidenceModel.load(path, features=("inliers", "query_coverage", "db_coverage"))
    data["schema_version"] = 99
    path.write_text(json.dumps(data))
    with pytest.raises(ModelFileError, match="schema version 99"):
        ConfidenceModel.load(path)
    path.write_text("{not json")
    with pytest.raises(ModelFileError, match="model.json"):
        ConfidenceModel.load(path)


def test_candidates_without_pose_or_inliers_get_zero_never_nan():
    table, good = _toy()
    model = ConfidenceModel("full").fit(table.matrix(("inliers", "query_coverage",
                                                      "db_coverage")), good)
    x = np.array([[0.0, 0.0, 0.0], [1e6, 1.0, 1.0], [-1e6, 0.0, 0.0]])
    gamma = model.gamma(x, valid=np.array([False, True, True]))
    assert gamma[0] == 0.0 and np.all(np.isfinite(gamma)) and 0 <= gamma.min() <= gamma.max() <= 1
    with pytest.raises(ValueError, match="NaN"):
        model.gamma(np.array([[np.nan, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="both correct and incorrect"):
        ConfidenceModel("inliers").fit(np.ones((5, 1)), np.zeros(5, bool))


def test_a_pose_on_fewer_than_min_inliers_is_not_valid_whatever_its_features(
        tiny_building, tiny_run, tmp_path):
    """A query of the tiny run whose one posed candidate keeps only 3 of its inliers: its
    candidate-set features say nothing else is there (`support_share` 1, no rival), yet it
    is no evidence — γ 0 and no final pose, even at γ0 = 0; with `MIN_INLIERS` kept it is
    chosen and accepted."""
    import dataclasses

    from confidence.stage import final_poses
    from confidence.table import MIN_INLIERS, gamma_of
    from pipeline import train
    from pipeline.datasets import load_dataset
    from pipeline.runs import candidate_table, read_run_candidates

    dataset = load_dataset(tiny_building)
    every = read_run_candidates(tiny_run, dataset.query_names())
    query = max(every, key=lambda q: max(c.num_inliers for c in every[q]))
    cands = every[query]
    best = max(cands, key=lambda c: c.num_inliers)
    assert best.num_inliers > MIN_INLIERS
    model = train.main(tiny_run, tmp_path / "model.json", features="all")

    def keeping(n):
        return [dataclasses.replace(
            c, num_inliers=n, inliers_query=c.inliers_query[:n], inliers_db=c.inliers_db[:n],
            inliers_points3d=c.inliers_points3d[:n]) if c is best else dataclasses.replace(
            c, pose=None, num_inliers=0, pose_std=None, projection=None,
            inliers_query=c.inliers_query[:0], inliers_db=c.inliers_db[:0],
            inliers_points3d=c.inliers_points3d[:0]) for c in cands]

    for n, valid in ((3, False), (MIN_INLIERS - 1, False), (MIN_INLIERS, True)):
        table = candidate_table(dataset, {query: keeping(n)})
        row = table.rank == best.rank
        assert table.features["support_share"][row] == 1.0
        assert table.features["rival_ratio"][row] == 0.0
        assert bool(table.valid[row][0]) == valid
        assert bool(gamma_of(model, table)[row][0] > 0) == valid
        final = final_poses(table, {query: keeping(n)}, model, 0.0)[0][query]
        assert (final.candidate is not None and bool(final.accepted)) == valid


@given(st.integers(0, 1000), st.integers(4, 60))
def test_split_keeps_each_query_on_one_side(seed, n_queries):
    table, _ = _toy(n_queries=n_queries)
    train, test = split_by_query(table, 0.25, seed)
    assert not set(table.query[train]) & set(table.query[test])
    assert np.all(train ^ test)
    assert len(set(table.query[test])) == round(0.25 * n_queries)
    again_train, _ = split_by_query(table, 0.25, seed)
    np.testing.assert_array_equal(train, again_train)


def test_extended_drops_fewer_than_three_correspondences_and_best_picks_per_query():
    table, _ = _toy(n_queries=3, per_query=4)
    table.num_correspondences[:] = [0, 2, 3, 9] * 3
    assert len(extended(table)) == 6
    score = np.array([1, 5, 5, 2, 0, 0, 0, 0, 9, 1, 1, 1], float)
    np.testing.assert_array_equal(best_per_query(table, score), [1, 4, 8])


@settings(max_examples=50)
@given(st.lists(st.tuples(st.floats(0, 1), st.booleans()), min_size=1, max_size=30),
       st.floats(0.1, 1.0))
def test_threshold_for_precision_against_brute_force(pairs, target):
    scores = np.array([p[0] for p in pairs])
    labels = np.array([p[1] for p in pairs])
    got = cm.threshold_for_precision(scores, labels, target)
    feasible = [t for t in np.unique(scores) if labels[scores >= t].mean() >= target]
    assert got == (min(feasible) if feasible else np.inf)


@settings(max_examples=100)
@given(st.integers(1, 300).flatmap(lambda n: st.tuples(st.integers(0, n), st.just(n))))
def test_wilson_interval_against_brute_force(counts):
    """The interval is the set of p whose z-score of the observed share is within 1.96,
    found here on a grid of p."""
    k, n = counts
    p = np.linspace(0, 1, 200_001)
    inside = p[(k / n - p) ** 2 <= 1.96 ** 2 * p * (1 - p) / n]
    low, high = cm.wilson_interval(k, n)
    assert low == pytest.approx(inside.min(), abs=1e-5)
    assert high == pytest.approx(inside.max(), abs=1e-5)
    assert low <= k / n <= high


def test_gate_report_counts_the_accepted_and_bounds_their_precision():
    scores = np.array([0.95, 0.9, 0.85, 0.2, 0.1])
    labels = np.array([True, False, True, True, False])
    report = cm.gate_report(scores, labels, 0.8)
    assert (report["accepted"], report["correct"]) == (3, 2)
    assert report["precision_interval"] == list(cm.wilson_interval(2, 3))
    assert cm.gate_report(scores, labels, 0.99)["precision_interval"] is None
    with pytest.raises(ValueError):
        cm.wilson_interval(4, 3)


def test_reliability_of_a_calibrated_and_a_wrong_predictor():
    rng = np.random.default_rng(0)
    gamma = rng.random(20000)
    labels = rng.random(20000) < gamma
    assert cm.reliability(gamma, labels)["ece"] < 0.02
    assert cm.reliability(1 - gamma, labels)["ece"] > 0.3


def test_train_and_evaluate_on_a_tiny_run(tiny_run, tmp_path):
    run = tiny_run  # the session's run, read only
    model = tmp_path / "model.json"
    assert cli(["-q", "train", str(run), "--out", str(model)]) == 0
    assert json.loads(model.read_text())["features"] == ["inliers", "query_coverage",
                                                         "db_coverage"]
    out = tmp_path / "eval"
    assert cli(["-q", "evaluate", str(run), "--model", str(model), "--out", str(out),
                "--split", "all"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("auc", "average_precision", "auc_by_threshold", "accuracy_test",
                "calibration", "gate"):
        assert key in metrics
    acc = metrics["accuracy_test"]["no_pv"]
    assert acc["oracle"] >= max(acc["inliers"], acc["confidence"])
    import cv2

    for png in ("pr_extended.png", "pr_best.png", "feature_histograms.png", "reliability.png",
                "coverage_example.png"):  # what they plot: test_plots_show_the_computed_curves
        image = cv2.imread(str(out / png))
        assert image is not None and image.std() > 5, png  # a decodable, non-blank figure
    bad = tmp_path / "bad.json"
    bad.write_text("[]")
    assert cli(["evaluate", str(run), "--model", str(bad), "--out", str(out)]) == 1


def test_a_model_fitted_on_every_query_is_evaluated_on_all_or_refused(tiny_run, tmp_path,
                                                                       capsys):
    """`train --test-share 0` fits on every query of the run (as the benchmarks do); its
    `evaluate` on the default split, which would hold out nothing, is refused in a line;
    a share outside [0, 1) is a usage error."""
    from pipeline.runs import open_run

    model = tmp_path / "every.json"
    assert cli(["-q", "train", str(tiny_run), "--out", str(model), "--test-share", "0"]) == 0
    training = json.loads(model.read_text())["training"]
    dataset, _ = open_run(tiny_run)
    assert training["test_share"] == 0
    assert training["num_queries"] == len(dataset.query_names())
    held = tmp_path / "held.json"
    assert cli(["-q", "train", str(tiny_run), "--out", str(held)]) == 0
    assert json.loads(held.read_text())["training"]["num_queries"] < training["num_queries"]
    out = tmp_path / "eval"
    capsys.readouterr()
    assert cli(["-q", "evaluate", str(tiny_run), "--model", str(model), "--out", str(out)]) == 1
    error = capsys.readouterr().err  # -q: the error line alone, no progress bar
    assert len(error.splitlines()) == 1 and "holds out none" in error and "--split all" in error
    assert cli(["-q", "evaluate", str(tiny_run), "--model", str(model), "--out", str(out),
                "--split", "all"]) == 0
    for share in ("1", "-0.1"):
        assert cli(["-q", "train", str(tiny_run), "--out", str(held), "--test-share",
                    share]) == 2


def test_plots_show_the_computed_curves(tmp_path):
    """The PR figure plots each score's precision-recall curve and names its AUC; the
    reliability diagram plots the observed share correct per γ bin."""
    import cv2

    from pipeline import plots

    table, good = _toy(separable=False)
    scores = {"inliers": table.features["inliers"],
              "confidence": table.features["query_coverage"]}
    fig = plots.pr_figure(tmp_path / "pr.png", scores, good, "toy")
    for line, score in zip(fig.axes[0].lines, scores.values(), strict=True):
        precision, recall = cm.pr_curve(score, good)
        np.testing.assert_allclose(line.get_xydata(), np.column_stack([recall, precision]))
        assert f"AUC {100 * cm.pr_auc(score, good):.1f}%" in line.get_label()
    assert cv2.imread(str(tmp_path / "pr.png")).shape == (400, 450, 3)
    rel = cm.reliability(np.linspace(0.01, 0.99, len(good)), good)
    fig = plots.reliability_figure(tmp_path / "rel.png", rel)
    heights = [bar.get_height() for bar in fig.axes[0].patches]
    observed = np.array(rel["accuracy"])[np.array(rel["count"]) > 0]
    np.testing.assert_allclose(heights, observed)
    rng = np.random.default_rng(0)
    five = {f"f{k}": rng.normal(k, 1 + k, len(good)) for k in range(5)}
    fig = plots.histograms(tmp_path / "hist.png", five, good)
    shown = [ax for ax in fig.axes if ax.get_visible()]
    assert [ax.get_title() for ax in shown] == list(five) and len(fig.axes) == 8  # 2 rows of 4
    for ax, values in zip(shown, five.values(), strict=True):
        bins = np.linspace(values.min(), values.max() + 1e-9, 30)
        for outline, subset in zip(ax.patches, (values[good], values[~good]), strict=True):
            density, _ = np.histogram(subset, bins, density=True)
            tops = outline.get_xy()[:, 1]  # the outline's heights are the bins' densities
            assert set(np.round(tops, 9)) - {0.0} == set(np.round(density, 9)) - {0.0}


@pytest.mark.slow
def test_benchmark_compares_every_model_on_another_dataset(tiny_benchmark):
    """`benchmark --generalize`: on the other dataset (the tiny building localized with the
    `fast` conf), every candidate model trained on all of the benchmark's queries stands
    beside the inlier count, whose figure is the one computed directly on that run."""
    from confidence import metrics as cm
    from confidence.table import extended, rerank
    from pipeline.runs import run_table

    out = tiny_benchmark
    metrics = json.loads((out / "metrics.json").read_text())
    result = metrics["generalization"]["fast"]["compare"]
    assert set(result["ranking"]) == {"inliers", "full", "full+rival", "full+agreement",
                                      "full+pnp", "all", "all/boosted", "all+covariance",
                                      "all+projection", "all+projection/boosted",
                                      "all+projection+plane"}
    _, table = run_table(out / "generalization" / "fast" / "run")
    ext = extended(table)
    best = rerank(ext, ext.features["inliers"])
    expected = cm.pr_auc(ext.features["inliers"][best], ext.labels()[best])
    assert result["ranking"]["inliers"]["pr_auc_best"]["value"] == pytest.approx(expected)
    for row in result["ranking"].values():
        lo, hi = row["pr_auc_best"]["difference_interval"]
        assert lo - 1e-9 <= row["pr_auc_best"]["difference"] <= hi + 1e-9
    assert set(result["gate"]["all"]) == {"0.8", "0.9", "0.95"}
    report = (out / "report.md").read_text()
    assert "## Generalization to fast: every candidate model" in report
    assert "| all+covariance |" in report and "| all+projection |" in report
    # report.html: the same tables, its figures inline, the site of the held-out queries
    html = (out / "report.html").read_text()
    table_rows = sum(1 for line in report.splitlines()
                     if line.startswith("|") and not line.startswith("| ---"))
    assert html.count("<tr>") == table_rows
    assert html.count('src="data:image/png;base64,') == len(list((out / "eval").glob("*.png")))
    assert 'href="site/index.html"' in html and (out / "site" / "index.html").is_file()
