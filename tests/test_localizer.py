"""The localizer on real renders: retrieval, matching, 2D–3D lifting, PnP, candidates."""

from __future__ import annotations

import re
from pathlib import Path
from unittest import mock

import h5py
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from core.camera import Camera
from core.pose import Pose, pose_error
from localizer import localize, matching, pairs_from_retrieval
from localizer.candidate import read_candidates, read_error
from localizer.features import SiftExtractor, make_extractor
from localizer.lifting import lift_keypoints
from localizer.matching import mutual_nn_ratio
from localizer.pnp import estimate_pose
from localizer.retrieval import VladIndex, chunks, top_k
from pipeline.datasets.base import MapWithQueries

from .conftest import with_database_of


class WithQueries(MapWithQueries):
    """The tiny building's database with queries made by the test."""

    def __init__(self, base, queries: dict[str, tuple[np.ndarray, Camera, Pose | None]]):
        super().__init__(base)
        self.queries = queries

    def query_names(self):
        return sorted(self.queries)

    def query_camera(self, name):
        return self.queries[name][1]

    def query_image(self, name):
        return self.queries[name][0]

    def query_pose(self, name):
        return self.queries[name][2]

    def query_files(self, name):
        return []  # held in memory: bound to the run by its pixels


def _near_pose(db_pose: Pose, offset, yaw_deg: float) -> Pose:
    turn = Rotation.from_euler("y", yaw_deg, degrees=True).as_matrix()  # about camera's up
    return Pose(turn @ db_pose.R, turn @ db_pose.t + np.asarray(offset))


@pytest.fixture(scope="module")
def near_run(tiny_dataset, tiny_run, mesh_renderer, tmp_path_factory):
    rng = np.random.default_rng(3)
    camera = tiny_dataset.query_camera(tiny_dataset.query_names()[0])
    queries = {}
    names = tiny_dataset.database_names()
    # the most textured view of four scanner positions (a blank wall cannot be localized)
    extractor = SiftExtractor(512)
    picks = []
    for scan in sorted({n.rsplit("/", 1)[0] for n in names})[:8:2]:
        views = [n for n in names if n.startswith(scan + "/")]
        picks.append(max(views, key=lambda n: len(extractor(tiny_dataset.database_image(n))[0])))
    for k, db_name in enumerate(picks):
        pose = _near_pose(tiny_dataset.database_pose(db_name), rng.uniform(-0.15, 0.15, 3), 8.0)
        color, _ = mesh_renderer.render(camera, pose)
        queries[f"near_{k}.png"] = (color, camera, pose)
    blank = np.full((camera.height, camera.width, 3), 128, np.uint8)
    queries["blank.png"] = (blank, camera, None)
    dataset = WithQueries(tiny_dataset, queries)
    out = with_database_of(tiny_run, tmp_path_factory.mktemp("near") / "run")
    path = localize.main(dataset, out)
    with h5py.File(path, "r") as h5:
        candidates = {q: read_candidates(h5, q) for q in dataset.query_names()}
    return dataset, candidates, picks


def test_query_near_a_database_view_localizes_within_5cm_1deg(near_run):
    dataset, candidates, picks = near_run
    for k, db_name in enumerate(picks):
        query = f"near_{k}.png"
        cands = candidates[query]
        assert len(cands) == 10
        # retrieval puts the database view it was taken beside in the top 10 ...
        beside = [c for c in cands if c.db_name == db_name]
        assert beside, f"{db_name} not retrieved for {query}"
        # ... and PnP on that pair is right. (The most-inliers candidate may be the same view
        # on the other floor: the building's floors alias on purpose; choosing is confidence's
        # job.)
        t_err, r_err = pose_error(beside[0].pose, dataset.query_pose(query))
        assert t_err < 0.05 and r_err < 1.0, (query, t_err, r_err)
        assert beside[0].num_inliers >= 20


def test_whitened_conf_retrieves_the_view_beside_each_near_query(near_run, tiny_run, tmp_path):
    """The `whitened` conf (PCA-whitened VLAD, 30 images reranked) on the tiny building's
    database images: whitened on fewer axes than there are images, and each near query
    still gets the view it was taken beside among its candidates, with a right pose from it."""
    dataset, _, picks = near_run
    out = with_database_of(tiny_run, tmp_path / "run")
    conf = localize.confs["whitened"]
    path = localize.main(dataset, out, conf="whitened")
    with h5py.File(pairs_from_retrieval.stages.index_file(out, conf), "r") as h5:
        n = len(dataset.database_names())  # some are blank views with the same (zero) VLAD
        dims = h5["index/projection"].shape[0]
        assert n // 2 < dims <= min(400, n - 1) and h5["index/projection"].shape[1] == 256 * 128
        assert h5["descriptors"].shape == (n, dims)
    with h5py.File(path, "r") as h5:
        for k, db_name in enumerate(picks):
            query = f"near_{k}.png"
            beside = [c for c in read_candidates(h5, query) if c.db_name == db_name]
            assert beside, f"{db_name} not retrieved for {query}"
            t_err, r_err = pose_error(beside[0].pose, dataset.query_pose(query))
            assert t_err < 0.05 and r_err < 1.0, (query, t_err, r_err)


def test_stored_inliers_agree_with_the_pose(near_run):
    dataset, candidates, _ = near_run
    checked = 0
    for query, cands in candidates.items():
        camera = dataset.query_camera(query)
        for c in cands:
            assert len(c.inliers_query) == len(c.inliers_db) == len(c.inliers_points3d)
            assert len(c.inliers_query) == c.num_inliers <= c.num_correspondences <= c.num_matches
            if c.pose is None or c.num_inliers == 0:
                continue
            reproj = camera.project(c.pose.transform(c.inliers_points3d))
            residual = np.linalg.norm(reproj - c.inliers_query, axis=1)
            # the mask is RANSAC's (at 8 px); the refinement after it (robust loss over the
            # inliers) may push a few past it, more on wrong candidates with few inliers
            assert np.mean(residual <= 8.0) >= 0.9 and residual.max() < 32.0
            lifted = lift_keypoints(c.inliers_db, dataset.database_xyz(c.db_name))
            np.testing.assert_allclose(lifted, c.inliers_points3d, atol=1e-4)
            checked += 1
    assert checked >= 4


def test_query_that_sees_nothing_gives_candidates_without_pose(near_run):
    _, candidates, _ = near_run
    cands = candidates["blank.png"]
    assert len(cands) == 10
    assert all(c.pose is None and c.num_inliers == 0 for c in cands)


def test_rerun_skips_finished_queries(near_run, tiny_run, tmp_path, spies):
    dataset, _, _ = near_run
    out = with_database_of(tiny_run, tmp_path / "resume")
    localize.main(dataset, out, queries=["blank.png"])
    spies.clear()
    localize.main(dataset, out)
    rest = [q for q in dataset.query_names() if q != "blank.png"]
    assert {stage: sorted(queries) for stage, queries in spies.items()} == {
        stage: rest for stage in ("QueryExtractor", "Retriever", "Matcher",
                                  "PoseEstimator")}


@pytest.mark.slow
def test_shortlist_rerank_orders_by_matches_and_keeps_top_k(near_run, tiny_run, tmp_path,
                                                            monkeypatch):
    """The candidates are the shortlist's best `top_k` by match count among the strongest
    keypoints, ranked 0..k−1; without a shortlist they are VLAD's top k in its order."""
    dataset, candidates, _ = near_run
    query = "near_0.png"
    conf = dict(localize.confs["default"], shortlist=20, top_k=5)
    path = localize.main(dataset, with_database_of(tiny_run, tmp_path / "short"), conf=conf,
                         queries=[query])
    worker = pairs_from_retrieval.Retriever(tmp_path / "short", conf)
    try:
        _, desc, _ = make_extractor("sift")(dataset.query_image(query))
        idx, _ = top_k(worker.index.describe(desc), chunks(worker.index_file["descriptors"]), 20)
        counts = [len(mutual_nn_ratio(desc[:512], worker.database[worker.db_names[int(i)]]
                                      ["descriptors"][:512].astype(np.float32), 0.8))
                  for i in idx]
        expected = [worker.db_names[int(idx[j])] for j in
                    sorted(range(20), key=lambda j: (-counts[j], j))[:5]]
    finally:
        worker.close()
    with h5py.File(path, "r") as h5:
        reranked = read_candidates(h5, query)
    assert [c.rank for c in reranked] == list(range(5))
    assert [c.db_name for c in reranked] == expected
    # the rerank's descriptors come from its in-memory cache as they were read: the same
    # order with a cache of one image, and the cache stays within its budget
    monkeypatch.setattr(pairs_from_retrieval, "RERANK_CACHE_BYTES", 1)
    worker = pairs_from_retrieval.Retriever(tmp_path / "short", conf)
    try:
        order = worker.rerank(desc, idx)
        assert len(worker._rerank_cache) == 1
    finally:
        worker.close()
    assert [worker.db_names[int(idx[j])] for j in order[:5]] == expected
    plain = localize.main(dataset, with_database_of(tiny_run, tmp_path / "plain"), conf="vlad",
                          queries=[query])
    with h5py.File(plain, "r") as h5:
        by_vlad = read_candidates(h5, query)
    scores = [c.retrieval_score for c in by_vlad]
    assert scores == sorted(scores, reverse=True) and len(by_vlad) == 10


def test_faint_texture_falls_back_to_a_lower_contrast_threshold():
    """A blank wall's faint texture gets keypoints from the fallback detection; a textured
    image is left exactly as the plain detector sees it."""
    import cv2

    rng = np.random.default_rng(0)
    noise = cv2.GaussianBlur(rng.normal(0, 1, (240, 320)).astype(np.float32), (0, 0), 2)
    faint = np.clip(128 + noise / noise.std() * 3, 0, 255).astype(np.uint8)
    textured = np.clip(128 + noise / noise.std() * 40, 0, 255).astype(np.uint8)
    plain, adaptive = SiftExtractor(2048, 0.02, 10), SiftExtractor(2048, 0.02, 10, 200)
    assert len(plain(faint)[0]) < 200 <= len(adaptive(faint)[0])
    for a, b in zip(plain(textured), adaptive(textured), strict=True):
        np.testing.assert_array_equal(a, b)


def test_a_preset_changed_under_its_name_is_refused(near_run, tmp_path, monkeypatch):
    dataset, _, _ = near_run
    localize.main(dataset, tmp_path / "run", conf="fast", queries=["blank.png"])
    localize.main(dataset, tmp_path / "run", conf="fast", queries=["blank.png"])  # same: fine
    from localizer import features

    monkeypatch.setitem(features.confs, "sift-1k", {**features.confs["sift-1k"],
                                                    "contrast_threshold": 0.01})
    # the pose stage's journal is checked first: its parameters hold every upstream stage's
    with pytest.raises(ValueError, match=r"candidates-fast.journal: computed with other "
                                         r"parameters \(differs in features_params"):
        localize.main(dataset, tmp_path / "run", conf="fast", queries=["blank.png"])


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.0, 0.5))
def test_pnp_recovers_the_pose_with_half_outliers(seed, outlier_share):
    rng = np.random.default_rng(seed)
    camera = Camera.pinhole(640, 480, 500.0)
    truth = Pose(Rotation.random(random_state=seed).as_matrix(), rng.uniform(-1, 1, 3))
    cam_points = np.column_stack([rng.uniform(-2, 2, (200, 2)), rng.uniform(2, 8, 200)])
    points3d = truth.inverse().transform(cam_points)
    points2d = camera.project(cam_points)
    outliers = rng.random(200) < outlier_share
    points2d[outliers] = rng.uniform([0, 0], [640, 480], (outliers.sum(), 2))
    result = estimate_pose(points2d, points3d, camera, max_error=4.0, seed=seed)
    t_err, r_err = pose_error(result.pose, truth)
    assert t_err < 1e-3 and r_err < 1e-2
    assert not np.any(result.inlier_mask & outliers & (
        np.linalg.norm(camera.project(cam_points) - points2d, axis=1) > 4.0))


def test_pnp_with_too_few_points_gives_no_pose():
    camera = Camera.pinhole(64, 48, 50.0)
    result = estimate_pose(np.zeros((2, 2)), np.ones((2, 3)), camera)
    assert result.pose is None and result.inlier_mask.shape == (2,)


def _unit_rows(n, d=8):
    return arrays(np.float32, (n, d), elements=st.floats(-1, 1, width=32)).filter(
        lambda a: np.all(np.linalg.norm(a, axis=1) > 0.1)).map(
        lambda a: a / np.linalg.norm(a, axis=1, keepdims=True))


def _blocks_of(rows: int):
    """The matcher's similarities reduced `rows` rows at a time (its blocks shrunk to the
    size of a test's matrices, so a column's nearest row and its ties span blocks)."""
    return mock.patch.multiple(matching, MIN_BLOCK_ROWS=rows, BLOCK_ELEMENTS=0)


@settings(max_examples=80, deadline=None)
@given(st.data())
def test_mutual_nn_ratio_matches_brute_force(data):
    """Against distances in float64, whatever the blocks of rows the similarities are
    reduced in (one block, as the rerank's 512 × 512, or several, as a full match's)."""
    a = data.draw(_unit_rows(data.draw(st.integers(1, 12))))
    b = data.draw(_unit_rows(data.draw(st.integers(1, 12))))
    ratio = data.draw(st.floats(0.5, 1.0))
    block_rows = data.draw(st.integers(1, 13))
    dist = np.linalg.norm(a[:, None, :].astype(np.float64) - b[None, :, :], axis=2)
    expected = set()
    for i in range(len(a)):
        order = np.argsort(dist[i], kind="stable")
        j = order[0]
        if np.argmin(dist[:, j]) != i:
            continue
        if len(b) > 1 and not dist[i, j] < ratio * dist[i, order[1]]:
            continue
        expected.add((i, int(j)))
    with _blocks_of(block_rows):
        got = {tuple(m) for m in mutual_nn_ratio(a, b, ratio).tolist()}
    # near-ties can flip between float32 and float64; allow only those
    def near_tie(values):
        values = np.sort(values)
        return len(values) > 1 and np.isclose(values[0], values[1], atol=1e-4)

    for i, j in got ^ expected:
        second = np.sort(dist[i])[1] if len(b) > 1 else np.inf
        assert near_tie(dist[i]) or near_tie(dist[:, j]) or np.isclose(
            dist[i, j], ratio * second, atol=1e-4), (i, j)


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 40), st.integers(1, 12))
def test_chunked_top_k_equals_a_full_sort(seed, n, chunk):
    rng = np.random.default_rng(seed)
    db = rng.normal(size=(n, 6)).astype(np.float32)
    q = rng.normal(size=6).astype(np.float32)
    idx, scores = top_k(q, (db[s:s + chunk] for s in range(0, n, chunk)), 5)
    full = db @ q
    expected = np.lexsort((np.arange(n), -full))[:5]
    np.testing.assert_array_equal(idx, expected)
    np.testing.assert_allclose(scores, full[expected], rtol=1e-5, atol=1e-6)  # BLAS blocking


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(0, 30), st.integers(1, 4))
def test_vlad_with_multiple_assignment_equals_a_loop_over_each_descriptors_nearest_words(
        seed, n, assignments):
    rng = np.random.default_rng(seed)
    words = rng.normal(size=(6, 8)).astype(np.float32)
    index = VladIndex(6, assignments=assignments).load_state(
        {"centroids": words / np.linalg.norm(words, axis=1, keepdims=True)})
    desc = rng.normal(size=(n, 8)).astype(np.float32)
    residuals = np.zeros((6, 8))
    for d in desc:  # brute force: a full sort of every descriptor's similarity to each word
        for w in np.argsort(-(index.centroids @ d), kind="stable")[:assignments]:
            residuals[w] += d - index.centroids[w]
    residuals /= np.maximum(np.linalg.norm(residuals, axis=1, keepdims=True), 1e-12)
    expected = (np.sign(residuals) * np.sqrt(np.abs(residuals))).ravel()
    expected /= max(np.linalg.norm(expected), 1e-12)
    np.testing.assert_allclose(index.vlad(desc), expected, atol=1e-5)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(3, 12), st.integers(1, 15))
def test_whitening_decorrelates_the_database_on_at_most_n_minus_1_axes(seed, n, dims):
    """Whitened database VLADs have unit variance and no correlation on every kept axis (the
    covariance computed by numpy, not by the SVD), and a saved index describes as it did."""
    rng = np.random.default_rng(seed)
    vlads = rng.normal(size=(n, 20)) @ rng.normal(size=(20, 20))  # correlated components
    index = VladIndex(1).fit_whitening(vlads, dims)  # one word: a VLAD of 20 components
    kept = min(dims, n - 1)
    assert index.projection.shape == (kept, 20)
    white = (vlads - vlads.mean(axis=0)) @ index.projection.T.astype(np.float64)
    np.testing.assert_allclose(np.cov(white.T, bias=True).reshape(kept, kept), np.eye(kept),
                               atol=1e-3)
    index.centroids = np.eye(1, 20, dtype=np.float32)
    desc = rng.normal(size=(5, 20)).astype(np.float32)
    again = VladIndex(1).load_state(index.state())
    np.testing.assert_array_equal(again.describe(desc), index.describe(desc))
    assert np.isclose(np.linalg.norm(index.describe(desc)), 1.0, atol=1e-5)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(3, 12), st.integers(1, 9))
def test_whitening_of_column_blocks_on_disk_is_the_arrays_and_decorrelates(seed, n, block):
    """The whitening learnt a few columns at a time from files (`ColumnBlocks`, as indexing
    does) is the one learnt from the array in memory, bit for bit, and decorrelates the
    database over every block (numpy's covariance of the whitened rows is the identity)."""
    import tempfile

    from localizer.retrieval import ColumnBlocks

    rng = np.random.default_rng(seed)
    vlads = (rng.normal(size=(n, 20)) @ rng.normal(size=(20, 20))).astype(np.float32)
    with tempfile.TemporaryDirectory() as folder:
        stored = ColumnBlocks(Path(folder), 20, block)
        for row in vlads:
            stored.append(row)
        on_disk = VladIndex(1).fit_whitening(stored, 6)
        stored.close()
    in_memory = VladIndex(1).fit_whitening(ColumnBlocks.of(vlads, block), 6)
    np.testing.assert_array_equal(on_disk.projection, in_memory.projection)
    np.testing.assert_array_equal(on_disk.mean, in_memory.mean)
    kept = min(6, n - 1)
    white = (vlads - vlads.mean(axis=0, dtype=np.float64)) @ on_disk.projection.T.astype(
        np.float64)
    np.testing.assert_allclose(np.cov(white.T, bias=True).reshape(kept, kept), np.eye(kept),
                               atol=1e-3)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 300), st.integers(1, 40))
def test_residuals_summed_by_word_are_np_add_at_bit_for_bit(seed, n, num_words):
    """The VLAD's sums of each word's residuals (a sparse one-hot product) have the bits of
    `np.add.at` on zeros, which adds them one at a time in their order."""
    from localizer.retrieval import _sum_by_word

    rng = np.random.default_rng(seed)
    words = rng.integers(0, num_words, n)
    residuals = (rng.normal(size=(n, 16)) * 10.0 ** rng.integers(-3, 4, (n, 1))).astype(
        np.float32)
    expected = np.zeros((num_words, 16), np.float32)
    np.add.at(expected, words, residuals)
    got = _sum_by_word(words, residuals, num_words)
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, expected)


def test_vlad_refuses_more_assignments_than_words():
    with pytest.raises(ValueError, match="assignments must be in"):
        VladIndex(4, assignments=5)


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_lifting_is_bilinear_on_planes_and_nearest_across_edges(seed):
    rng = np.random.default_rng(seed)
    h, w = 20, 30
    rows, cols = np.mgrid[0:h, 0:w] + 0.5
    plane = np.stack([cols * 0.01, rows * 0.02, np.full((h, w), 3.0)], axis=-1)
    kp = rng.uniform([1.0, 1.0], [w - 1.0, h - 1.0], size=(50, 2))
    lifted = lift_keypoints(kp, plane)
    np.testing.assert_allclose(lifted[:, 0], kp[:, 0] * 0.01, atol=1e-9)
    np.testing.assert_allclose(lifted[:, 1], kp[:, 1] * 0.02, atol=1e-9)
    # a depth edge: the left half is a metre nearer; near the edge take the nearest pixel
    edged = plane.copy()
    edged[:, : w // 2, 2] = 2.0
    edge_kp = np.array([[w // 2 - 0.2, 5.3], [w // 2 + 0.2, 5.3]])
    z = lift_keypoints(edge_kp, edged)[:, 2]
    np.testing.assert_allclose(z, [2.0, 3.0])
    holes = plane.copy()
    holes[4, 7] = np.nan
    assert np.isnan(lift_keypoints(np.array([[7.5, 4.5]]), holes)).all()


def test_missing_query_image_and_wrong_intrinsics_are_named(tiny_building, tiny_run, tmp_path):
    """On copies of the session's run: the database is the same, the query is recomputed."""
    import shutil

    from pipeline.datasets import load_dataset

    root = tmp_path / "bad"
    shutil.copytree(tiny_building, root)
    for run in ("run1", "run2"):
        shutil.copytree(tiny_run, tmp_path / run)
    dataset = load_dataset(root)
    name = dataset.query_names()[0]
    (root / "queries" / "images" / name).unlink()
    assert re.search(f"{name}: image file is missing",
                     _query_error(localize.main(dataset, tmp_path / "run1", queries=[name],
                                               recompute=True), name))
    intrinsics = root / "queries" / "queries_with_intrinsics.txt"
    lines = intrinsics.read_text().splitlines()
    other = lines[1].split()
    other[2], other[3] = "640", "480"
    intrinsics.write_text("\n".join([lines[0], " ".join(other), *lines[2:]]) + "\n")
    dataset = load_dataset(root)
    assert "image is 320x240 but its camera is 640x480" in _query_error(
        localize.main(dataset, tmp_path / "run2", queries=[other[0]], recompute=True), other[0])


def _query_error(candidates_file, query: str) -> str:
    """A query whose image cannot be used fails alone: no candidates, the reason recorded."""
    with h5py.File(candidates_file, "r") as h5:
        assert read_candidates(h5, query) == []
        return read_error(h5, query)


@pytest.mark.parametrize("block_rows", [1, 2, 3, 128])
def test_mutual_nn_ratio_gives_a_tied_column_to_its_first_row(block_rows):
    """Two identical query descriptors tie for the same database descriptor: only the first
    is its nearest neighbour (as an argmax chooses), and the second is not matched to it —
    also where the two rows fall in different blocks of the similarities."""
    rng = np.random.default_rng(0)
    b = rng.normal(size=(6, 16)).astype(np.float32)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    a = np.stack([b[3], b[1], b[3], b[0]])
    with _blocks_of(block_rows):
        assert mutual_nn_ratio(a, b, 0.9).tolist() == [[0, 3], [1, 1], [3, 0]]


def test_mutual_nn_ratio_gives_one_block_the_matches_of_many():
    """A full match's 2,000 × 2,000 descriptors, reduced in blocks of rows as the matcher
    does, give the matches of one block (the rerank's way) exactly."""
    rng = np.random.default_rng(1)
    b = rng.normal(size=(2000, 128)).astype(np.float32)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    a = b[rng.permutation(2000)] + 0.12 * rng.normal(size=(2000, 128)).astype(np.float32)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    matches = mutual_nn_ratio(a, b, 0.8)
    assert 1000 < len(matches) < 2000
    with _blocks_of(len(a)):
        np.testing.assert_array_equal(mutual_nn_ratio(a, b, 0.8), matches)


def test_oracle_ceiling_finds_the_image_that_localizes_a_missed_query(tiny_building, tiny_run,
                                                                        cambridge, tmp_path):
    """scripts/oracle_ceiling.py on the tiny building: every query it calls reachable is a
    miss of the run's candidates that its named database image localizes with one PnP (done
    again here), and the ceiling counts them; a folder that is no dataset is refused, and
    `--coverage` on a dataset without a dense model before any work."""
    import json
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    from core.pose import is_correct
    from core.store import ShardedH5
    from localizer import stages
    from localizer.matching import MATCHERS
    from pipeline.datasets import load_dataset

    script = Path(__file__).resolve().parents[1] / "scripts" / "oracle_ceiling.py"
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    done = subprocess.run([sys.executable, str(script), str(tiny_building), "--run", str(run),
                           "--jobs", "1", "--out", str(tmp_path / "c.json"), "--coverage"],
                          capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    result = json.loads((tmp_path / "c.json").read_text())
    assert result["reachable"] and result["ceiling"] > result["oracle"]
    assert sorted(result["coverage"]) == result["unreachable"]
    assert all(0 <= c["seen_share"] <= 1 for c in result["coverage"].values())
    assert result["ceiling"] == pytest.approx(
        result["oracle"] + len(result["reachable"]) / result["queries"])
    dataset, conf = load_dataset(tiny_building), localize.confs["default"]
    with h5py.File(run / "candidates.h5", "r") as h5:
        for query, found in result["reachable"].items():
            truth = dataset.query_pose(query)
            assert not any(is_correct(c.pose, truth, 1.0, 10.0)
                           for c in read_candidates(h5, query) if c.pose is not None)
            with ShardedH5(stages.query_features(run, "sift")) as queries, \
                    ShardedH5(stages.database_features(run, "sift")) as database:
                q, db = queries[query], database[found["image"]]
                matches = MATCHERS["mnn-ratio"](q["descriptors"][()], db["descriptors"][()],
                                                conf)
                xyz = db["points3d"][()]
                corr = matches[np.isfinite(xyz[matches[:, 1]]).all(axis=1)]
                pose = estimate_pose(q["keypoints"][()][corr[:, 0]], xyz[corr[:, 1]],
                                     dataset.query_camera(query), conf["max_error"]).pose
            assert is_correct(pose, truth, 1.0, 10.0)
    bad = subprocess.run([sys.executable, str(script), str(tmp_path / "nothing"), "--run",
                          str(tmp_path / "r2")], capture_output=True, text=True, check=False)
    assert bad.returncode == 1 and bad.stderr.startswith("oracle_ceiling: error: ")
    bad = subprocess.run([sys.executable, str(script), str(cambridge[0]), "--run",
                          str(tmp_path / "r3"), "--coverage"], capture_output=True, text=True,
                         check=False)
    assert bad.returncode == 1 and "needs the dataset's dense model" in bad.stderr
    assert not (tmp_path / "r3").exists()


def test_coverage_sees_a_view_from_its_own_pose_only(tiny_dataset, mesh_renderer):
    """oracle_ceiling.py --coverage: a database view's surface is seen whole from its own
    pose, not at all when it is hidden (every depth nearer) or behind the camera, and partly
    from a step aside."""
    from core.scripts import load_script

    module = load_script("oracle_ceiling")
    name = tiny_dataset.database_names()[3]
    camera, pose = tiny_dataset.database_camera(name), tiny_dataset.database_pose(name)
    surface = module.visible_surface(mesh_renderer, camera, pose)
    depth = mesh_renderer.render(camera, pose, depth_only=True)[1]
    assert len(surface) > 500
    assert module.seen_share(surface, camera, pose, depth) > 0.97
    assert module.seen_share(surface, camera, pose, 0.5 * depth) == 0
    turned = Pose.from_center(Rotation.from_euler("y", 180, degrees=True).as_matrix() @ pose.R,
                              pose.center)
    assert module.seen_share(surface, camera, turned,
                             mesh_renderer.render(camera, turned, depth_only=True)[1]) == 0
    aside = Pose.from_center(pose.R, pose.center + pose.R.T @ np.array([0.5, 0.0, 0.0]))
    share = module.seen_share(surface, camera, aside,
                              mesh_renderer.render(camera, aside, depth_only=True)[1])
    assert 0.3 < share < 0.97


def test_float16_descriptors_become_the_float32_numpy_gives():
    """`as_float32` (OpenCV's conversion) gives numpy's bits for every float16 value, NaN as
    NaN, in any 2-D shape; other dtypes and shapes go through numpy."""
    from localizer.features import as_float32

    every = np.arange(1 << 16, dtype=np.uint16).view(np.float16)
    for shape in ((256, 256), (1 << 14, 4), (1, 1 << 16)):
        values = every.reshape(shape)
        ours, numpy = as_float32(values), values.astype(np.float32)
        assert ours.dtype == np.float32 and ours.shape == shape
        nan = np.isnan(numpy)
        assert np.array_equal(ours.view(np.uint32)[~nan], numpy.view(np.uint32)[~nan])
        assert np.isnan(ours[nan]).all()
    assert as_float32(every[:7]).dtype == np.float32  # 1-D: numpy's
    assert as_float32(np.zeros((0, 128), np.float16)).shape == (0, 128)
    np.testing.assert_array_equal(as_float32(np.eye(3)), np.eye(3, dtype=np.float32))
