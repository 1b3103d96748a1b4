"""Features across a query's candidates: against a brute-force reference, and on a run."""

from __future__ import annotations

import numpy as np
from hypothesis import assume, given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from confidence.candidate_set import (
    SET_FEATURES,
    off_plane_count,
    plane_features,
    pnp_statistics,
    set_features,
)
from core.camera import Camera
from core.pose import Pose, rotation_angle_deg
from localizer.candidate import Candidate

THRESHOLD = (1.0, 10.0)


def _pose(center, yaw_deg: float) -> Pose:
    world_from_cam = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    return Pose.from_center(world_from_cam.T, np.asarray(center, float))


candidate_sets = st.lists(
    st.tuples(st.integers(0, 400),
              st.one_of(st.none(), st.tuples(st.sampled_from([0.0, 0.4, 0.9, 1.2, 3.6]),
                                             st.sampled_from([0.0, 0.5, 2.0]),
                                             st.sampled_from([0.0, 5.0, 9.0, 12.0, 90.0])))),
    min_size=1, max_size=10)


def _brute_force(inliers, poses):
    out = {k: [] for k in ("rival_ratio", "rival_margin", "agree_count", "agree_inliers",
                           "support_share")}
    total = sum(n for n, p in zip(inliers, poses, strict=True) if p is not None)
    for i, (n_i, p_i) in enumerate(zip(inliers, poses, strict=True)):
        rival, count, agree = 0.0, 0, 0.0
        for j, (n_j, p_j) in enumerate(zip(inliers, poses, strict=True)):
            if i == j or p_j is None:
                continue
            near = (p_i is not None
                    and np.linalg.norm(p_i.center - p_j.center) <= THRESHOLD[0]
                    and rotation_angle_deg(p_i.R @ p_j.R.T) <= THRESHOLD[1])
            if near:
                count, agree = count + 1, agree + n_j
            else:
                rival = max(rival, n_j)
        out["rival_ratio"].append(rival / max(n_i, 1))
        out["rival_margin"].append(n_i - rival)
        out["agree_count"].append(count)
        out["agree_inliers"].append(agree)
        out["support_share"].append((n_i + agree) / total if p_i is not None and total else 0)
    return out


@given(candidate_sets)
def test_rival_and_agreement_match_brute_force(cands):
    inliers = np.array([n for n, _ in cands], float)
    poses = [None if p is None else _pose([p[0], p[1], 1.5], p[2]) for _, p in cands]
    got = set_features(inliers, poses, THRESHOLD)
    want = _brute_force(inliers, poses)
    for name, values in want.items():
        np.testing.assert_allclose(got[name], values, atol=1e-9, err_msg=name)
        assert np.all(np.isfinite(got[name]))


def test_one_candidate_has_no_rival_and_twins_are_rivals():
    alone = set_features(np.array([120.0]), [_pose([0, 0, 1.5], 0.0)])
    assert alone["rival_ratio"][0] == 0 and alone["rival_margin"][0] == 120
    assert alone["support_share"][0] == 1.0
    twins = set_features(np.array([346.0, 345.0]),
                         [_pose([0, 0, 1.5], 0.0), _pose([0, 0, 5.1], 0.2)])
    assert abs(twins["rival_ratio"][0] - 345 / 346) < 1e-12
    assert twins["agree_count"].tolist() == [0, 0]


def test_pnp_statistics_of_an_exact_pose():
    camera = Camera.pinhole(640, 480, 500.0)
    pose = _pose([0.0, 0.0, 1.5], 30.0)
    rng = np.random.default_rng(0)
    in_camera = np.column_stack([rng.uniform(-1, 1, 50), rng.uniform(-1, 1, 50),
                                 rng.uniform(2, 6, 50)])
    world = pose.inverse().transform(in_camera)
    pixels = camera.project(in_camera) + rng.normal(0, 0.5, (50, 2))
    cand = Candidate("q", "db", 2, 0.7, 80, 64, 50, pose, pixels.astype(np.float32),
                     pixels.astype(np.float32), world.astype(np.float32))
    stats = pnp_statistics(cand, camera)
    assert stats["inlier_ratio"] == 50 / 64
    assert 0.2 < stats["reproj_median"] < 1.2  # the 0.5 px noise, not the float32 rounding
    lo, hi = np.percentile(in_camera[:, 2], [10, 90])
    assert abs(stats["depth_range"] - (hi - lo)) < 1e-4
    assert stats["retrieval_rank"] == 2 and stats["retrieval_score"] == 0.7
    unposed = pnp_statistics(Candidate("q", "db", 0, 0.1, 5, 0, 0, None), camera)
    assert set(unposed) == set(SET_FEATURES) - {"rival_ratio", "rival_margin", "agree_count",
                                                 "agree_inliers", "support_share"}
    assert all(np.isfinite(v) for v in unposed.values())


grid_points = st.lists(st.tuples(*[st.integers(-4, 4)] * 3), min_size=0, max_size=7)


@given(grid_points)
def test_off_plane_count_matches_brute_force(points):
    """Up to 7 points every plane through three of them is tried: the fewest points off
    any such plane, by the plain point-to-plane distance."""
    points = np.array(points, float).reshape(-1, 3)
    tolerance = 0.37
    fewest = 0
    if len(points) >= 4:
        spanned = []
        for i in range(len(points)):
            for j in range(i + 1, len(points)):
                for k in range(j + 1, len(points)):
                    normal = np.cross(points[j] - points[i], points[k] - points[i])
                    if np.linalg.norm(normal) > 0:
                        d = np.abs((points - points[i]) @ normal) / np.linalg.norm(normal)
                        assume(np.all(np.abs(d - tolerance) > 1e-9))
                        spanned.append(int((d > tolerance).sum()))
        fewest = min(spanned, default=0)  # all on one line: on every plane through it
    assert off_plane_count(points, tolerance) == fewest


def test_off_plane_count_finds_the_plane_among_many_points():
    """More points than hypotheses: RANSAC's triplets find the plane holding 40 of 46."""
    rng = np.random.default_rng(3)
    basis = Rotation.from_euler("xyz", [20, 40, 70], degrees=True).as_matrix()
    on = np.column_stack([rng.uniform(-2, 2, (40, 2)), rng.normal(0, 0.01, 40)])
    off = np.column_stack([rng.uniform(-2, 2, (6, 2)), rng.uniform(0.5, 2.0, 6)])
    points = np.vstack([on, off]) @ basis.T + [3.0, -1.0, 7.0]
    assert off_plane_count(points, 0.05) == 6
    assert off_plane_count(points, 0.05) == off_plane_count(points[::-1].copy(), 0.05)
    line = np.outer(np.linspace(0, 1, 30), [1.0, 2.0, 3.0])
    assert off_plane_count(line, 1e-3) == 0


def test_plane_feature_of_a_poster_a_room_and_no_pose():
    """Inliers on one flat poster (1 cm of depth noise at 4 m): nothing off its plane; a
    wall and the floor: the floor's points; the tolerance follows the depth, so the same view
    ten times larger is the same; no pose: 0."""
    pose = _pose([0.0, 0.0, 1.5], 30.0)
    rng = np.random.default_rng(1)
    poster = np.column_stack([rng.uniform(-0.4, 0.4, (60, 2)), rng.normal(4.0, 0.01, 60)])
    floor = np.column_stack([rng.uniform(-1, 1, 12), np.full(12, 1.2),
                             rng.uniform(2.5, 3.8, 12)])
    room = np.vstack([poster[:30], floor])

    def candidate(in_camera, scale=1.0):
        world = pose.inverse().transform(in_camera * scale)
        return Candidate("q", "db", 0, 0.5, 90, 90, len(world), pose,
                         inliers_points3d=world.astype(np.float32))

    f = plane_features([candidate(poster), candidate(room), candidate(room, 10.0),
                        Candidate("q", "db", 1, 0.5, 9, 9, 9, None)])["log_off_plane"]
    np.testing.assert_allclose(f, [0.0, np.log1p(12), np.log1p(12), 0.0])


def test_a_twin_on_the_other_floor_is_a_rival_and_lowers_gamma(tiny_run):
    """On version 1's tiny building (floor 1 copies floor 0) a query's right candidate and its
    twin upstairs are in one candidate set: each is the other's rival, with a ratio near 1,
    and a model with the rival features gives such a candidate a lower γ than the same
    candidate would get unrivalled."""
    from confidence.model import ConfidenceModel
    from confidence.table import extended
    from pipeline.runs import run_table

    _, table = run_table(tiny_run)
    rival = table.features["rival_ratio"]
    twins = []
    for q in table.queries:
        rows = np.nonzero((table.query == q) & table.valid)[0]
        best = rows[np.argmax(table.features["inliers"][rows])]
        if rival[best] > 0.8 and table.features["inliers"][best] >= 30:
            twins.append(best)
    assert twins, "the tiny building of version 1 has twins across its floors"
    from pipeline.runs import read_run_candidates

    candidates = read_run_candidates(tiny_run, sorted(set(table.query[twins])))
    upstairs = 0
    for row in twins:
        cands = {c.rank: c for c in candidates[table.query[row]]}
        me = cands[int(table.rank[row])]
        others = [c for c in cands.values() if c.pose is not None and c.rank != me.rank
                  and np.linalg.norm(c.pose.center - me.pose.center) > 1.0]
        top = max(others, key=lambda c: c.num_inliers)
        upstairs += abs(abs(top.pose.center[2] - me.pose.center[2]) - 3.6) < 0.5
    assert upstairs >= 1  # the rival is the same view one floor away
    assert all(np.isfinite(table.features[name]).all() for name in SET_FEATURES)
    ext = extended(table)
    names = ("inliers", "query_coverage", "db_coverage", "rival_ratio", "rival_margin")
    model = ConfidenceModel("full+rival").fit(ext.matrix(names), ext.labels())
    rivalled = table.matrix(names)[twins]
    unrivalled = rivalled.copy()
    unrivalled[:, 3] = 0.0  # no rival ...
    unrivalled[:, 4] = unrivalled[:, 0]  # ... so the margin is the inlier count itself
    assert np.all(model.gamma(rivalled) < model.gamma(unrivalled))


def test_pose_std_agrees_with_the_spread_of_repeated_noisy_estimates():
    """The refinement's standard deviations against a brute-force reference: the spread of
    the poses PnP finds for 200 draws of 1 px noise on the same points (the covariance is
    scaled for 1 px). Fewer points, farther away, give a larger std."""
    from localizer.pnp import estimate_pose

    camera = Camera.pinhole(640, 480, 500.0)
    truth = _pose([0.0, 0.0, 1.5], 30.0)
    rng = np.random.default_rng(1)

    def spread(num_points: int, far: float):
        in_camera = np.column_stack([rng.uniform(-2, 2, num_points),
                                     rng.uniform(-1.5, 1.5, num_points),
                                     rng.uniform(3, far, num_points)])
        world = truth.inverse().transform(in_camera)
        pixels = camera.project(in_camera)
        rotations, translations, stds = [], [], []
        for seed in range(200):
            noisy = pixels + rng.normal(0, 1.0, pixels.shape)
            result = estimate_pose(noisy, world, camera, seed=seed, covariance=True)
            rotations.append(Rotation.from_matrix(result.pose.R @ truth.R.T).as_rotvec())
            translations.append(result.pose.t)
            stds.append(result.pose_std)
        rot_deg = np.degrees(np.sqrt(np.trace(np.cov(np.array(rotations).T))))
        t_m = np.sqrt(np.trace(np.cov(np.array(translations).T)))
        return np.array([rot_deg, t_m]), np.median(np.array(stds), axis=0)

    empirical, predicted = spread(150, 8.0)
    assert np.all(predicted / empirical > 0.75) and np.all(predicted / empirical < 1.5)
    _, weaker = spread(12, 20.0)
    assert np.all(weaker > 2 * predicted)


def test_covariance_features_and_a_run_made_before_them():
    """log10 of the std, 0 without a pose; a pose without a kept std (a run localized before
    trustloc kept it) is NaN, which the table refuses to use with a hint."""
    import pytest

    from confidence.candidate_set import covariance_features
    from confidence.table import CandidateTable
    from core.errors import DataError

    pose = _pose([0, 0, 0], 0)
    cands = [Candidate("q", "a", 0, 0.5, 9, 9, 9, pose, pose_std=(0.1, 0.01)),
             Candidate("q", "b", 1, 0.5, 9, 9, 9, None),
             Candidate("q", "c", 2, 0.5, 9, 9, 9, pose)]
    f = covariance_features(cands)
    np.testing.assert_allclose(f["log_rot_std"][:2], [-1.0, 0.0])
    np.testing.assert_allclose(f["log_t_std"][:2], [-2.0, 0.0])
    assert np.isnan(f["log_rot_std"][2]) and np.isnan(f["log_t_std"][2])
    table = CandidateTable(np.array(["q"] * 3), np.array(["a", "b", "c"]), np.arange(3),
                           np.full(3, 9), np.array([True, False, True]),
                           {"inliers": np.full(3, 9.0), **f})
    assert table.defines(("inliers",)) and not table.defines(("inliers", "log_t_std"))
    with pytest.raises(DataError, match="log_rot_std, log_t_std undefined.*localized before"):
        table.matrix(("inliers", "log_rot_std", "log_t_std"))


def test_projection_feature_and_a_run_made_before_it():
    """Supported over projected points; 0 without a pose or with no point in view; NaN for a
    pose whose support was not kept, refused by the table with the way out."""
    import pytest

    from confidence.candidate_set import projection_features
    from confidence.table import CandidateTable
    from core.errors import DataError

    pose = _pose([0, 0, 0], 0)
    cands = [Candidate("q", "a", 0, 0.5, 9, 9, 9, pose, projection=(200, 50)),
             Candidate("q", "b", 1, 0.5, 9, 9, 9, None),
             Candidate("q", "c", 2, 0.5, 9, 9, 9, pose, projection=(0, 0)),
             Candidate("q", "d", 3, 0.5, 9, 9, 9, pose)]
    f = projection_features(cands)["projected_support"]
    np.testing.assert_allclose(f[:3], [0.25, 0.0, 0.0])
    assert np.isnan(f[3])
    table = CandidateTable(np.array(["q"] * 4), np.array(list("abcd")), np.arange(4),
                           np.full(4, 9), np.array([True, False, True, True]),
                           {"inliers": np.full(4, 9.0), "projected_support": f})
    with pytest.raises(DataError, match="projected_support undefined.*--recompute"):
        table.matrix(("inliers", "projected_support"))


def test_pose_std_survives_the_candidates_file(tmp_path):
    import h5py

    from localizer.candidate import read_candidates, write_query

    pose = _pose([1, 2, 0], 10)
    cands = [Candidate("q", "a", 0, 0.5, 9, 9, 9, pose, pose_std=(0.25, 0.003),
                       projection=(812, 301)),
             Candidate("q", "b", 1, 0.4, 3, 2, 0, None)]
    with h5py.File(tmp_path / "c.h5", "w") as h5:
        write_query(h5.create_group("q"), cands, {})
    with h5py.File(tmp_path / "c.h5", "r") as h5:
        back = read_candidates(h5, "q")
    assert back[0].pose_std == (0.25, 0.003) and back[1].pose_std is None
    assert back[0].projection == (812, 301) and back[1].projection is None


stored_candidates = st.lists(
    st.tuples(st.integers(0, 30), st.booleans(), st.booleans(), st.booleans(),
              st.floats(-1, 1), st.text(min_size=1, max_size=12).filter(lambda s: "\0" not in s)),
    max_size=6, unique_by=lambda t: t[0])


@given(stored_candidates, st.integers(0, 2**32 - 1))
def test_packed_candidates_read_back_as_written_and_as_the_old_layout_reads(
        tmp_path_factory, specs, seed):
    """Each candidate's every field and inlier array comes back bit for bit from the packed
    layout, by rank, and a file of the layout before packing (a subgroup per candidate)
    reads to the same candidates."""
    import h5py

    from localizer.candidate import read_candidates, write_query

    rng = np.random.default_rng(seed)
    cands = []
    for rank, posed, has_std, has_projection, score, name in specs:
        n = int(rng.integers(0, 5)) if posed else 0
        pose = _pose(rng.normal(size=3), float(rng.uniform(0, 360))) if posed else None
        cands.append(Candidate("q", name, rank, score, n + 3, n + 1, n, pose,
                               rng.random((n, 2)).astype(np.float32),
                               rng.random((n, 2)).astype(np.float32),
                               rng.random((n, 3)).astype(np.float32),
                               tuple(rng.random(2)) if posed and has_std else None,
                               (int(rng.integers(0, 900)), n) if posed and has_projection
                               else None))
    path = tmp_path_factory.mktemp("packed") / "c.h5"
    with h5py.File(path, "w") as h5:
        write_query(h5.create_group("q"), cands, {"pose": 0.1})
        legacy = h5.create_group("old")
        for c in cands:
            c.write(legacy.create_group(str(c.rank)))
    with h5py.File(path, "r") as h5:
        packed, old = read_candidates(h5, "q"), read_candidates(h5, "old")
    by_rank = sorted(cands, key=lambda c: c.rank)
    assert all(c.query == "q" for c in packed)
    assert [c.stored_fields() for c in packed] == [
        Candidate(**{**c.__dict__, "pose": None if c.pose is None else
                     Pose.from_qt(c.pose.qvec, c.pose.t)}).stored_fields() for c in by_rank]
    assert [c.stored_fields() for c in old] == [c.stored_fields() for c in packed]


def test_a_table_of_the_paper_features_only_is_the_full_tables_first_columns(tiny_run):
    """`candidate_set=False` (the taxonomy's table) leaves out the candidate-set features and
    nothing else: the same rows, errors and paper features as the full table."""
    from pipeline.runs import candidate_table, open_run, read_run_candidates

    dataset, _ = open_run(tiny_run)
    candidates = read_run_candidates(tiny_run, dataset.query_names())
    full = candidate_table(dataset, candidates)
    paper = candidate_table(dataset, candidates, candidate_set=False)
    assert set(paper.features) == {"inliers", "query_coverage", "db_coverage"}
    assert set(full.features) > set(paper.features)
    for name in paper.features:
        np.testing.assert_array_equal(paper.features[name], full.features[name])
    for column in ("query", "db_name", "rank", "t_err", "r_err"):
        np.testing.assert_array_equal(getattr(paper, column), getattr(full, column))
    np.testing.assert_array_equal(paper.valid, full.valid)
