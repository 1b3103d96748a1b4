"""COLMAP models and Aachen Day-Night: loaders on fixtures in the real formats, end to end."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from core.pose import read_poses
from pipeline.cli import main as cli
from pipeline.datasets import DatasetError, load_dataset

from .conftest import every_nth_database_image
from .writers import write_aachen, write_colmap

POINTS = np.random.default_rng(0).uniform([-1, -1, 2], [1, 1, 6], (50, 3))


def _assert_same_views(data, source, renamed, names, is_db):
    for name in names:
        src = renamed[name]
        pose = data.database_pose(name) if is_db else data.query_pose(name)
        truth = source.database_pose(src) if is_db else source.query_pose(src)
        np.testing.assert_allclose(pose.matrix, truth.matrix, atol=1e-9)
        camera = data.database_camera(name) if is_db else data.query_camera(name)
        src_camera = source.database_camera(src) if is_db else source.query_camera(src)
        np.testing.assert_allclose(camera.project(POINTS), src_camera.project(POINTS),
                                   atol=1e-9)


@pytest.fixture(scope="module")
def colmap_scene(tiny_dataset, tmp_path_factory):
    """The tiny building as a COLMAP text model found in the wild (ETH3D-style): images.txt
    holds the pose lines only, points3D.txt is empty; trustloc needs the poses alone. Half
    its database images (every other one): the SfM map at half the cost."""
    root = tmp_path_factory.mktemp("colmap") / "scene"
    renamed = write_colmap(every_nth_database_image(tiny_dataset, 2), root, binary=False)
    model = root / "sparse" / "0"
    lines = (model / "images.txt").read_text().splitlines()
    (model / "images.txt").write_text("\n".join(line for line in lines
                                                if len(line.split()) == 10) + "\n")
    (model / "points3D.txt").write_text("")
    return root, renamed


@pytest.mark.parametrize("binary", [True, False])
def test_colmap_model_poses_and_cameras_survive(tiny_dataset, tmp_path, binary):
    renamed = write_colmap(tiny_dataset, tmp_path / "scene", binary=binary)
    data = load_dataset(tmp_path / "scene")
    assert type(data).__name__ == "ColmapModel" and not data.has_depth
    assert len(data.database_names()) == len(tiny_dataset.database_names())
    assert all(q.startswith("query/") for q in data.query_names())
    _assert_same_views(data, tiny_dataset, renamed, data.database_names()[:8], True)
    _assert_same_views(data, tiny_dataset, renamed, data.query_names()[:4], False)


@pytest.mark.slow
def test_colmap_scene_localizes_end_to_end(colmap_scene, tmp_path):
    """Through the CLI, on pose lines alone (the binary reader: the loader tests above)."""
    root, _ = colmap_scene
    run = tmp_path / "run"
    assert cli(["-q", "localize", str(root), "--out", str(run)]) == 0
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["num_queries"] == 16  # ground truth: the queries registered in the model
    assert metrics["accuracy"]["oracle"]["0.25m_10deg"] >= 0.4
    assert not (run / "submission.txt").exists()


def test_colmap_model_errors_name_the_model(tiny_dataset, tmp_path, capsys):
    write_colmap(tiny_dataset, tmp_path / "scene", binary=False)
    cameras = tmp_path / "scene" / "sparse" / "0" / "cameras.txt"
    cameras.write_text(cameras.read_text().replace(" 320 240 ", " 320 x ", 1))
    assert cli(["-q", "localize", str(tmp_path / "scene"), "--out", str(tmp_path / "r")]) == 1
    assert re.search(r"sparse/0/cameras.txt:\d+: not a number", capsys.readouterr().err)


def test_colmap_unsupported_camera_model_is_named(tiny_dataset, tmp_path):
    write_colmap(tiny_dataset, tmp_path / "scene", binary=False)
    cameras = tmp_path / "scene" / "sparse" / "0" / "cameras.txt"
    lines = cameras.read_text().splitlines()
    first = next(i for i, line in enumerate(lines) if not line.startswith("#"))
    lines[first] = lines[first].split()[0] + " OPENCV 320 240 277 277 160 120 0 0 0 0"
    cameras.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError,
                       match=r"sparse/0/cameras.txt:\d+: .*unknown camera model 'OPENCV'"):
        load_dataset(tmp_path / "scene")


def test_aachen_database_and_queries_survive(aachen_scene, tiny_dataset):
    root, renamed = aachen_scene
    data = load_dataset(root)
    assert type(data).__name__ == "Aachen" and not data.has_depth
    _assert_same_views(data, tiny_dataset, renamed, data.database_names()[:8], True)
    query = data.query_names()[0]
    assert query.startswith("query/day/milestone/") and data.query_pose(query) is None
    np.testing.assert_allclose(data.query_camera(query).project(POINTS),
                               tiny_dataset.query_camera(renamed[query]).project(POINTS))


def test_aachen_without_intrinsics_uses_the_nvm_focal(tiny_dataset, tmp_path):
    renamed = write_aachen(tiny_dataset, tmp_path / "aachen", intrinsics=False)
    data = load_dataset(tmp_path / "aachen")
    name = data.database_names()[0]
    camera = data.database_camera(name)
    assert camera.model == "SIMPLE_RADIAL"
    np.testing.assert_allclose(camera.project(POINTS),
                               tiny_dataset.database_camera(renamed[name]).project(POINTS),
                               atol=1e-9)


@pytest.mark.slow
def test_aachen_run_writes_the_benchmark_submission(aachen_run):
    run = aachen_run
    submitted = read_poses(run / "submission.txt")
    inliers = read_poses(run / "results_inliers.txt")
    assert submitted and all("/" not in name for name in submitted)
    assert {n.rsplit("/", 1)[1] for n in inliers} == set(submitted)
    lines = (run / "submission.txt").read_text().splitlines()
    assert all(len(line.split()) == 8 and line.split()[0].endswith(".jpg") for line in lines)
    assert not (run / "metrics.json").exists()


def test_aachen_malformed_query_list_names_file_and_line(aachen_scene, tmp_path):
    root, _ = aachen_scene
    import shutil

    copy = tmp_path / "aachen"
    shutil.copytree(root / "queries", copy / "queries")
    shutil.copytree(root / "3D-models", copy / "3D-models")
    (copy / "images" / "images_upright").mkdir(parents=True)
    listing = copy / "queries" / "day_time_queries_with_intrinsics.txt"
    listing.write_text(listing.read_text() + "query/day/x.jpg SIMPLE_RADIAL 10\n")
    with pytest.raises(DatasetError, match=r"day_time_queries_with_intrinsics.txt:17"):
        load_dataset(copy)
