"""Features across a query's candidates: against a brute-force reference, and on a run."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from confidence.candidate_set import SET_FEATURES, pnp_statistics, set_features
from localizer.camera import Camera
from localizer.candidate import Candidate
from localizer.pose import Pose, rotation_angle_deg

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
