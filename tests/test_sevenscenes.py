"""7-Scenes: the format, depth registration by hand, and the real shared frames."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.pose import pose_error
from core.scripts import load_script
from pipeline.datasets import DatasetError, load_dataset
from pipeline.datasets.sevenscenes import DEPTH_TO_RGB, register_depth

from .conftest import SEVEN_SCENES

needs_shared = pytest.mark.skipif(not SEVEN_SCENES.is_dir(),
                                  reason="../shared/data/7scenes_redkitchen_0-499 is absent")


def _split_maker():
    return load_script("make_7scenes_split")


def test_registration_of_one_pixel_by_hand():
    depth = np.zeros((480, 640), np.uint16)
    depth[100, 200] = 2000
    depth[300, 400] = 65535  # invalid
    registered = register_depth(depth)
    # by hand: the depth pixel's centre (200.5, 100.5) through K_depth = 585, 320, 240
    # (OpenCV convention, integer centres), moved by d_to_rgb, projected with K_rgb = 525
    x = (200 - 320) / 585 * 2.0
    y = (100 - 240) / 585 * 2.0
    point = DEPTH_TO_RGB[:3, :3] @ [x, y, 2.0] + DEPTH_TO_RGB[:3, 3]
    u = 525 * point[0] / point[2] + 320
    v = 525 * point[1] / point[2] + 240
    row, col = round(v), round(u)  # the nearest integer centre (OpenCV) = floor in COLMAP
    assert registered[row, col] == pytest.approx(point[2], abs=1e-9)
    assert np.isfinite(registered).sum() == 1


def _write_frame(folder: Path, index: int, cam_to_world: np.ndarray, rng) -> None:
    stem = folder / f"frame-{index:06d}"
    image = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    cv2.imwrite(f"{stem}.color.png", image)
    cv2.imwrite(f"{stem}.depth.png", np.full((480, 640), 1500, np.uint16))
    np.savetxt(f"{stem}.pose.txt", cam_to_world)


def test_loader_reads_the_format_and_projects_rotations(tmp_path):
    rng = np.random.default_rng(0)
    angle = math.radians(30)
    rot = np.array([[math.cos(angle), -math.sin(angle), 0], [math.sin(angle), math.cos(angle), 0],
                    [0, 0, 1]]) * 0.9998  # slightly off SO(3), as 7-Scenes' poses are
    cam_to_world = np.eye(4)
    cam_to_world[:3, :3], cam_to_world[:3, 3] = rot, [1.0, 2.0, 0.5]
    for index in (0, 1):
        _write_frame(tmp_path, index, cam_to_world, rng)
    (tmp_path / "database.txt").write_text("frame-000000\n")
    (tmp_path / "queries.txt").write_text("frame-000001\n")
    dataset = load_dataset(tmp_path)
    assert dataset.database_names() == ["frame-000000.color.png"]
    pose = dataset.query_pose("frame-000001.color.png")
    np.testing.assert_allclose(pose.center, [1.0, 2.0, 0.5], atol=1e-9)
    assert abs(np.linalg.det(pose.R) - 1) < 1e-12
    assert pose_error(pose, dataset.database_pose("frame-000000.color.png"))[1] < 1e-9
    xyz = dataset.database_xyz("frame-000000.color.png")
    assert np.isfinite(xyz).all(axis=2).mean() > 0.6
    (tmp_path / "frame-000001.pose.txt").write_text("1 2 3\n")
    with pytest.raises(DatasetError, match=r"frame-000001.pose.txt: expected a finite 4x4"):
        load_dataset(tmp_path).query_pose("frame-000001.color.png")
    (tmp_path / "queries.txt").write_text("frame-000009\n")
    with pytest.raises(DatasetError, match="frame-000009.color.png: frame is missing"):
        load_dataset(tmp_path)


@needs_shared
def test_registered_depth_covers_most_rgb_pixels(tmp_path):
    root = _split_maker().main(SEVEN_SCENES, tmp_path / "split", "dev-hard", 50, 50)
    dataset = load_dataset(root)
    depth = dataset.registered_depth(dataset.database_names()[0])
    assert 0.65 < np.isfinite(depth).mean() < 0.8  # the README: about 72%


@needs_shared
def test_nearby_real_frames_localize_within_centimetres(tmp_path):
    from localizer import localize
    from localizer.candidate import read_candidates

    split = tmp_path / "near"
    split.mkdir()
    db = list(range(0, 60, 6))
    queries = [3, 27]
    for f in db + queries:
        for path in SEVEN_SCENES.glob(f"frame-{f:06d}.*"):
            (split / path.name).symlink_to(path)
    (split / "database.txt").write_text("".join(f"frame-{f:06d}\n" for f in db))
    (split / "queries.txt").write_text("".join(f"frame-{f:06d}\n" for f in queries))
    dataset = load_dataset(split)
    import h5py

    path = localize.main(dataset, tmp_path / "run")
    with h5py.File(path, "r") as h5:
        for query in dataset.query_names():
            cands = [c for c in read_candidates(h5, query) if c.pose is not None]
            best = max(cands, key=lambda c: c.num_inliers)
            t_err, r_err = pose_error(best.pose, dataset.query_pose(query))
            assert t_err < 0.05 and r_err < 2.0, (query, t_err, r_err)


@needs_shared
def test_tsdf_mesh_overlaps_the_valid_depth(tmp_path):
    from pipeline.datasets.sevenscenes import SevenScenes
    from verification.model import load_mesh
    from verification.render import Renderer

    root = _split_maker().main(SEVEN_SCENES, tmp_path / "split", "dev-hard", 10, 100)
    dataset = SevenScenes(root, cache_dir=tmp_path / "cache")
    mesh_path = dataset.dense_model
    assert mesh_path.is_file() and mesh_path.suffix == ".ply"
    with Renderer(load_mesh(mesh_path)) as renderer:
        for name in dataset.database_names()[::8]:
            valid = np.isfinite(dataset.registered_depth(name))
            _, rendered = renderer.render(dataset.database_camera(name),
                                          dataset.database_pose(name), depth_only=True)
            overlap = (rendered[valid] > 0).mean()
            assert overlap > 0.9, (name, overlap)
