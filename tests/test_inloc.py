"""InLoc's layout, written by the test with the real names from ../shared/data/inloc_metadata."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image
from scipy.io import loadmat, savemat
from scipy.spatial.transform import Rotation

from core.pose import Pose, format_pose_line, pose_error
from pipeline.datasets import DatasetError, load_dataset
from pipeline.datasets.inloc import CUTOUT_HFOV_DEG, query_camera_for

from .conftest import SHARED

METADATA = SHARED / "data" / "inloc_metadata"
FALLBACK_CUTOUTS = ["DUC1/000/DUC_cutout_000_0_-30.jpg", "DUC1/000/DUC_cutout_000_30_0.jpg"]


def _names():
    if METADATA.is_dir():
        cutouts = [str(c[0]) for c in loadmat(METADATA / "cutout_imgnames_all.mat")
                   ["cutout_imgnames_all"][0][:2]]
        queries = [str(q[0]) for q in loadmat(METADATA / "query_imgnames_all.mat")
                   ["query_imgnames_all"][0][:1]]
        return cutouts, queries
    return FALLBACK_CUTOUTS, ["IMG_0731.JPG"]


def _write_inloc(root, p_after, width=80, height=60):
    rng = np.random.default_rng(0)
    cutouts, queries = _names()
    f = width / 2 / np.tan(np.radians(CUTOUT_HFOV_DEG) / 2)
    truth = {}
    for k, name in enumerate(cutouts):
        path = root / "database" / "cutouts" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(rng.integers(0, 255, (height, width, 3), dtype=np.uint8)).save(path)
        # XYZcut in the scan's frame: a wall 3 m in front of a camera turned by 30° k
        local_from_cam = Rotation.from_euler("y", 30 * k, degrees=True).as_matrix()
        cols, rows = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
        depth = 3.0 + 0.5 * rows / height
        cam = np.stack([(cols - width / 2) / f * depth, (rows - height / 2) / f * depth, depth],
                       axis=-1)
        xyz = cam @ local_from_cam.T
        xyz[:5, :5] = np.nan  # a hole
        savemat(f"{path}.mat", {"XYZcut": xyz, "RGBcut": np.zeros((height, width, 3))})
        world_from_cam = p_after[:3, :3] @ local_from_cam
        truth[name] = (xyz, Pose.from_center(world_from_cam.T, p_after[:3, 3]))
        floor, scan, image = name.split("/")
        align = root / "database" / "alignments" / floor / "transformations" / (
            f"{image.split('_')[0]}_trans_{scan}.txt")
        align.parent.mkdir(parents=True, exist_ok=True)
        header = ["# scan alignment", "x", "x", "x", "x", "x", "P_after:"]
        align.write_text("\n".join(header + [" ".join(map(str, r)) for r in p_after]) + "\n")
    qdir = root / "query" / "iphone7"
    qdir.mkdir(parents=True)
    for name in queries:
        Image.fromarray(rng.integers(0, 255, (300, 400, 3), dtype=np.uint8)).save(qdir / name)
    return truth, queries


def test_loader_applies_the_alignment_and_recovers_cutout_poses(tmp_path):
    p_after = np.eye(4)
    p_after[:3, :3] = Rotation.from_euler("xyz", [3, -5, 40], degrees=True).as_matrix()
    p_after[:3, 3] = [10.0, -4.0, 1.5]
    truth, queries = _write_inloc(tmp_path, p_after)
    dataset = load_dataset(tmp_path)
    assert type(dataset).__name__ == "InLoc"
    assert dataset.database_names() == sorted(truth)
    for name, (local, pose) in truth.items():
        world = dataset.database_xyz(name)
        expected = local @ p_after[:3, :3].T + p_after[:3, 3]
        np.testing.assert_allclose(world, expected, atol=1e-12)
        assert np.isnan(world[0, 0]).all()
        t_err, r_err = pose_error(dataset.database_pose(name), pose)
        assert t_err < 1e-6 and r_err < 1e-6
    camera = dataset.query_camera(queries[0])
    assert camera.params == pytest.approx((400 * 28 / 36, 200.0, 150.0))
    assert query_camera_for(4032, 3024).params[0] == pytest.approx(4032 * 28 / 36)
    assert dataset.query_pose(queries[0]) is None
    # the submission format names the query by its file name
    assert format_pose_line(queries[0], pose).startswith(queries[0] + " ")


def test_bad_alignment_and_missing_files_are_named(tmp_path):
    truth, _ = _write_inloc(tmp_path, np.eye(4))
    name = sorted(truth)[0]
    dataset = load_dataset(tmp_path)
    floor, scan, image = name.split("/")
    align = tmp_path / "database" / "alignments" / floor / "transformations" / (
        f"{image.split('_')[0]}_trans_{scan}.txt")
    lines = align.read_text().splitlines()
    lines[8] = "1 2 three 4"
    align.write_text("\n".join(lines))
    with pytest.raises(DatasetError, match=r"_trans_000.txt:9: expected 4 finite numbers"):
        load_dataset(tmp_path).database_xyz(name)
    align.unlink()
    with pytest.raises(DatasetError, match="alignment is missing"):
        load_dataset(tmp_path).database_xyz(name)
    (tmp_path / "database" / "cutouts" / f"{name}.mat").unlink()
    with pytest.raises(DatasetError, match="XYZcut file is missing"):
        dataset.database_xyz(name)
