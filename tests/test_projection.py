"""Projected support (`localizer.projection`): against a brute-force reference, on the tiny
building's real candidates (a right pose moved off loses its support), and its place in the
pose stage (a changed parameter is refused, or with --recompute localized again)."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from core.camera import Camera
from core.pose import Pose
from core.store import ShardedH5
from localizer import localize, projection, stages
from localizer.candidate import read_candidates

from .conftest import with_database_of


def _brute_force(pose, camera, keypoints, query_desc, points, desc, conf):
    """Each point alone: in front, inside the image, and any keypoint within the radius whose
    descriptor is within the distance (only the nearest `NEIGHBOURS_CHECKED` are looked at by
    the fast path, so the draws below keep keypoints sparse enough for that to be all)."""
    radius = conf["pixels"] * camera.width / projection.REFERENCE_WIDTH
    seen = supported = 0
    for xyz, d in zip(points, desc, strict=True):
        p = pose.transform(xyz[None])[0]
        if p[2] <= conf["min_depth"]:
            continue
        u = camera.project(p[None])[0]
        if not (0 <= u[0] < camera.width and 0 <= u[1] < camera.height):
            continue
        seen += 1
        near = np.linalg.norm(keypoints - u, axis=1) < radius
        supported += bool(np.any(np.linalg.norm(query_desc[near] - d, axis=1)
                                 < conf["max_distance"]))
    return seen, supported


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(0, 60), st.integers(1, 40))
def test_projected_support_matches_brute_force(seed, num_points, num_keypoints):
    rng = np.random.default_rng(seed)
    camera = Camera.pinhole(320, 240, 300.0)
    pose = Pose(Rotation.random(random_state=seed).as_matrix(), rng.uniform(-1, 1, 3))
    in_camera = np.column_stack([rng.uniform(-3, 3, (num_points, 2)),
                                 rng.uniform(-1, 6, num_points)])
    points = pose.inverse().transform(in_camera)
    desc = rng.normal(size=(num_points, 8)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    # query keypoints: some at the points' projections (with their descriptor, perturbed),
    # the rest anywhere
    keypoints = rng.uniform([0, 0], [320, 240], (num_keypoints, 2))
    query_desc = rng.normal(size=(num_keypoints, 8)).astype(np.float32)
    front = in_camera[:, 2] > 0.1
    for i in range(min(num_keypoints // 2, int(front.sum()))):
        j = np.flatnonzero(front)[i]
        keypoints[i] = camera.project(in_camera[j][None])[0] + rng.uniform(-3, 3, 2)
        query_desc[i] = desc[j] + rng.normal(0, 0.15, 8)
    query_desc /= np.linalg.norm(query_desc, axis=1, keepdims=True)
    conf = {**projection.CONF, "pixels": 8.0}
    seen_by = projection.QueryFeatures(keypoints, query_desc, camera)
    got = projection.projected_support(pose, seen_by, points, desc, conf)
    # the descriptors image by image, as the pose stage passes them: the same counts
    cuts = np.sort(rng.integers(0, num_points + 1, 3))
    assert projection.projected_support(pose, seen_by, points, np.split(desc, cuts),
                                        conf) == got
    radius = conf["pixels"] * camera.width / projection.REFERENCE_WIDTH
    crowded = any((np.linalg.norm(keypoints - k, axis=1) < radius).sum()
                  > projection.NEIGHBOURS_CHECKED for k in keypoints)
    seen, supported = _brute_force(pose, camera, keypoints, query_desc, points, desc, conf)
    assert got[0] == seen and got[1] <= supported
    if not crowded:  # the fast path looks at the nearest few keypoints only
        assert got[1] == supported


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, 6), min_size=1, max_size=5), st.data())
def test_rows_taken_from_parts_are_the_rows_of_the_parts_stacked(lengths, data):
    """Any ascending subset of rows, parts empty or not: as indexing the stacked array."""
    parts = [np.arange(n * 3, dtype=np.float16).reshape(n, 3) + 100 * k
             for k, n in enumerate(lengths)]
    stacked = np.vstack(parts)
    rows = np.array(sorted(data.draw(st.sets(st.integers(0, max(len(stacked) - 1, 0)))
                                     if len(stacked) else st.just(set()))), np.intp)
    np.testing.assert_array_equal(projection._take_rows(parts, rows), stacked[rows])
    assert projection._take_rows(parts, rows).dtype == np.float16


def test_database_images_around_a_pose():
    poses = [Pose(np.eye(3), np.array([-x, 0.0, 0.0])) for x in (0.0, 0.5, 0.9, 1.5)]
    turned = Pose(Rotation.from_euler("y", 60, degrees=True).as_matrix(), np.zeros(3))
    names = ["a", "b", "c", "d", "turned"]
    around = projection.DatabasePoses(names, [*poses, turned])
    assert around.around(poses[0], "d") == ["d", "a", "b", "c"]  # own first, then by distance
    assert around.around(poses[0], "a") == ["a", "b", "c"]  # 1.5 m and 60° away: left out
    few = projection.DatabasePoses(names, [*poses, turned], {**projection.CONF, "max_images": 2})
    assert few.around(poses[0], "c") == ["c", "a"]


def _posed(h5):
    return [(q, c) for q in h5 for c in read_candidates(h5, q) if c.pose is not None]


def test_a_right_pose_moved_off_loses_its_support(tiny_dataset, tiny_run):
    """On the tiny building's candidates: the support is kept for every posed candidate,
    and the same map seen from a pose 1 m or 10° off finds the query far less."""
    with h5py.File(tiny_run / "candidates.h5", "r") as h5:
        posed = _posed(h5)
    assert posed and all(c.projection is not None and 0 <= c.projection[1] <= c.projection[0]
                         for _, c in posed)
    right = [(q, c) for q, c in posed if c.num_inliers >= 30 and
             np.linalg.norm(c.pose.center - tiny_dataset.query_pose(q).center) < 0.1]
    assert len(right) >= 5
    names = tiny_dataset.database_names()
    around = projection.DatabasePoses(names, [tiny_dataset.database_pose(n) for n in names])
    with ShardedH5(stages.database_features(tiny_run, "sift")) as db, \
            ShardedH5(stages.query_features(tiny_run, "sift")) as queries:
        points = projection.DatabasePoints(
            lambda n: (db[n]["points3d"][()], db[n]["descriptors"][()]))
        shares = []
        for q, c in right:
            seen = projection.QueryFeatures(queries[q]["keypoints"][()],
                                            queries[q]["descriptors"][()],
                                            tiny_dataset.query_camera(q))
            near = points.around(around.around(c.pose, c.db_name))
            stored = projection.projected_support(c.pose, seen, *near)
            assert stored == tuple(c.projection)  # what the pose stage kept
            moved = Pose(c.pose.R, c.pose.t + np.array([1.0, 0.0, 0.0]))
            turned = Pose(Rotation.from_euler("y", 10, degrees=True).as_matrix() @ c.pose.R,
                          c.pose.t)
            shares.append([s[1] / max(s[0], 1) for s in
                           (stored, *(projection.projected_support(p, seen, *near)
                                      for p in (moved, turned)))])
    shares = np.array(shares)
    assert np.median(shares[:, 0]) > 0.1  # 0.23 when written; moved off: 0.003
    assert (shares[:, 1] < 0.5 * shares[:, 0]).mean() > 0.8
    assert (shares[:, 2] < 0.5 * shares[:, 0]).mean() > 0.8


def test_a_changed_projection_preset_is_refused_or_localized_again(tiny_dataset, tiny_run,
                                                                   tmp_path, spies,
                                                                   monkeypatch):
    """The pose stage's parameters bind its journal: a change is refused, and with
    --recompute every query's candidates are computed again (and only the pose stage)."""
    queries = tiny_dataset.query_names()[:2]
    run = with_database_of(tiny_run, tmp_path / "run")
    localize.main(tiny_dataset, run, queries=queries)
    with h5py.File(run / "candidates.h5", "r") as h5:
        before = {q: [(c.db_name, c.num_inliers) for c in read_candidates(h5, q)] for q in h5}
    monkeypatch.setitem(projection.CONF, "max_distance", 0.0)  # nothing can be supported
    with pytest.raises(ValueError, match=r"candidates-default.journal: computed with other "
                                         r"parameters \(differs in projection"):
        localize.main(tiny_dataset, run, queries=queries)
    spies.clear()
    localize.main(tiny_dataset, run, queries=queries, recompute=True)
    assert list(spies) == ["PoseEstimator"] and sorted(spies["PoseEstimator"]) == queries
    with h5py.File(run / "candidates.h5", "r") as h5:
        after = {q: [(c.db_name, c.num_inliers) for c in read_candidates(h5, q)] for q in h5}
        posed = _posed(h5)
    assert after == before
    assert posed and all(c.projection[1] == 0 < c.projection[0] for _, c in posed)
