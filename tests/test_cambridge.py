"""Cambridge Landmarks: the loader on fixtures in the real format, and the SfM-map variant of
the localizer (database 3D triangulated from trustloc's own features at the known poses)."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from core.pose import Pose
from core.store import ShardedH5
from localizer.lifting import lift_keypoints
from localizer.triangulation import build_tracks, epipolar_inliers, pairs_from_poses
from pipeline.cli import main as cli
from pipeline.datasets import DatasetError, load_dataset
from pipeline.datasets.cambridge import read_nvm_cameras, read_split

from .writers import HEADER


def test_poses_and_cameras_survive_the_format(cambridge, tiny_dataset):
    root, renamed = cambridge
    data = load_dataset(root)
    assert type(data).__name__ == "Cambridge" and not data.has_depth
    assert len(data.database_names()) == len(tiny_dataset.database_names())
    points = np.random.default_rng(0).uniform([-1, -1, 2], [1, 1, 6], (50, 3))
    for name in data.database_names()[:10] + data.query_names()[:5]:
        source = renamed[name]
        is_db = name.startswith("seq1/")
        truth = tiny_dataset.database_pose(source) if is_db else tiny_dataset.query_pose(source)
        pose = data.database_pose(name) if is_db else data.query_pose(name)
        np.testing.assert_allclose(pose.matrix, truth.matrix, atol=1e-9)
        camera = data.database_camera(name) if is_db else data.query_camera(name)
        source_camera = (tiny_dataset.database_camera(source) if is_db
                         else tiny_dataset.query_camera(source))
        assert camera.model == "SIMPLE_RADIAL"
        np.testing.assert_allclose(camera.project(points), source_camera.project(points),
                                   atol=1e-9)


def test_centre_and_quaternion_convention(tmp_path):
    """`X Y Z W P Q R` is the camera centre and the world→camera rotation."""
    rotation = Rotation.from_euler("xyz", [10, -35, 80], degrees=True)
    xyzw = rotation.as_quat()
    centre = np.array([12.5, -3.0, 1.75])
    path = tmp_path / "dataset_train.txt"
    wxyz = [xyzw[3], *xyzw[:3]]
    path.write_text(HEADER + "seq1/frame00001.png " + " ".join(map(str, [*centre, *wxyz])))
    pose = read_split(path)["seq1/frame00001.png"]
    np.testing.assert_allclose(pose.R, rotation.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(pose.center, centre, atol=1e-12)
    ahead = centre + rotation.as_matrix().T @ [0, 0, 2.0]  # 2 m along the optical axis
    np.testing.assert_allclose(pose.transform(ahead[None])[0], [0, 0, 2.0], atol=1e-12)


def test_nvm_names_png_and_flips_the_distortion_sign(tmp_path):
    path = tmp_path / "reconstruction.nvm"
    path.write_text("NVM_V3\n\n2\nseq1/frame00001.jpg 1670.5 1 0 0 0 0 0 0 0.25 0\n"
                    "seq1\\frame00002.jpg 1600 1 0 0 0 1 2 3 -0.1 0\n\n0\n")
    cameras = read_nvm_cameras(path)
    assert {n: (c.focal, c.k) for n, c in cameras.items()} == {
        "seq1/frame00001.png": (1670.5, 0.25), "seq1/frame00002.png": (1600.0, -0.1)}
    np.testing.assert_allclose(cameras["seq1/frame00002.png"].pose.center, [1, 2, 3])
    (tmp_path / "seq1").mkdir()
    from PIL import Image

    Image.new("RGB", (64, 36)).save(tmp_path / "seq1" / "frame00001.png")
    (tmp_path / "dataset_train.txt").write_text(HEADER + "seq1/frame00001.png 0 0 0 1 0 0 0\n")
    (tmp_path / "dataset_test.txt").write_text(HEADER)
    camera = load_dataset(tmp_path).database_camera("seq1/frame00001.png")
    assert camera.params == (1670.5, 32.0, 18.0, -0.25)  # COLMAP's k = −k_NVM


@pytest.mark.parametrize("line, message", [
    ("seq1/frame00001.png 1 2 3", "dataset_train.txt:4: expected `name X Y Z W P Q R`"),
    ("seq1/frame00001.png 1 2 3 1 0 0 x", "dataset_train.txt:4: the centre and quaternion"),
    ("seq1/frame00001.png 1 2 3 2 0 0 0", "dataset_train.txt:4: the quaternion has norm 2"),
    ("seq1/frame00001.png 1 2 nan 1 0 0 0", "must be finite"),
])
def test_malformed_split_lines_name_file_and_line(tmp_path, line, message):
    (tmp_path / "dataset_train.txt").write_text(HEADER + line + "\n")
    (tmp_path / "dataset_test.txt").write_text(HEADER)
    with pytest.raises(DatasetError, match=message.replace("(", r"\(")):
        load_dataset(tmp_path, format="cambridge")


def test_missing_nvm_and_missing_camera_are_named(cambridge, tmp_path):
    (tmp_path / "dataset_train.txt").write_text(HEADER + "seq1/frame00001.png 0 0 0 1 0 0 0\n")
    (tmp_path / "dataset_test.txt").write_text(HEADER)
    data = load_dataset(tmp_path)
    with pytest.raises(DatasetError, match=r"reconstruction.nvm: NVM model is missing"):
        data.database_camera("seq1/frame00001.png")
    (tmp_path / "reconstruction.nvm").write_text("NVM_V3\n\n0\n\n0\n")
    with pytest.raises(DatasetError, match=r"has no camera for seq1/frame00001.png"):
        load_dataset(tmp_path).database_camera("seq1/frame00001.png")


def test_triangulated_points_lie_on_the_surface(cambridge, cambridge_run, tiny_dataset):
    """The SfM map agrees with the building's true depth (what the synthetic data knows)."""
    root, renamed = cambridge
    errors, share = [], []
    with h5py.File(cambridge_run / "triangulation-sift.h5", "r") as tri, \
            ShardedH5(cambridge_run / "features-sift-database") as features:
        for name in sorted(tri["points3d/seq1"]):
            key = f"seq1/{name}"
            points = tri["points3d"][key][()]
            truth = lift_keypoints(features[key]["keypoints"][()],
                                   tiny_dataset.database_xyz(renamed[key]))
            ok = np.isfinite(points[:, 0]) & np.isfinite(truth[:, 0])
            errors.append(np.linalg.norm(points[ok] - truth[ok], axis=1))
            share.append(np.isfinite(points[:, 0]).mean() if len(points) else 0.0)
    errors = np.concatenate(errors)
    assert np.mean(share) > 0.1
    assert np.median(errors) < 0.01 and np.percentile(errors, 90) < 0.05


def test_sfm_variant_localizes_queries(cambridge_run):
    metrics = json.loads((cambridge_run / "metrics.json").read_text())
    assert metrics["accuracy"]["oracle"]["0.25m_10deg"] >= 0.4
    assert metrics["accuracy"]["inliers"]["0.25m_10deg"] >= 0.3
    assert (cambridge_run / "results_inliers.txt").is_file()


def test_sfm_run_refuses_pv_before_any_work(cambridge, tmp_path, capsys):
    root, _ = cambridge
    assert cli(["-q", "localize", str(root), "--out", str(tmp_path / "run"), "--pv"]) == 1
    assert "dense model" in capsys.readouterr().err
    assert not list((tmp_path / "run").glob("features-*"))


def test_pairs_from_poses_are_the_nearest_that_look_the_same_way():
    poses = [Pose.from_center(np.eye(3), [x, 0, 0]) for x in (0.0, 1.0, 2.5, 0.4)]
    poses.append(Pose.from_center(Rotation.from_euler("y", 180, degrees=True).as_matrix(),
                                  [0.1, 0, 0]))  # close, but looking back
    near = pairs_from_poses(poses, num_neighbours=2, max_angle_deg=60)
    assert near[0] == [3, 1] and 4 not in near[0] and near[4] == []


def test_epipolar_filter_keeps_true_matches_and_drops_wrong_ones(tiny_dataset):
    names = tiny_dataset.database_names()
    cam, pose1 = tiny_dataset.database_camera(names[0]), tiny_dataset.database_pose(names[0])
    pose2 = Pose.from_center(pose1.R, pose1.center + [0.3, 0.0, 0.1])
    world = np.random.default_rng(1).uniform(-1, 1, (40, 3)) * [1, 1, 0.5] + (
        pose1.center + pose1.R.T @ [0, 0, 3.0])
    kp1, kp2 = cam.project(pose1.transform(world)), cam.project(pose2.transform(world))
    wrong = np.roll(kp2, 1, axis=0)
    assert epipolar_inliers(kp1, kp2, cam, cam, pose1, pose2, 1.0).all()
    assert epipolar_inliers(kp1, wrong, cam, cam, pose1, pose2, 1.0).mean() < 0.2


def test_tracks_are_the_connected_components_of_the_matches():
    labels = build_tracks([3, 2, 2], np.array([[0, 3], [3, 5], [1, 4]]))
    assert labels[0] == labels[3] == labels[5] and labels[1] == labels[4]
    assert labels[0] != labels[1] and labels[2] == -1 and labels[6] == -1


lines = st.lists(st.one_of(
    st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=40),
    st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(str),
                       st.sampled_from(["seq1/frame00001.jpg", "seq1/frame00001.png", "1", "0"])),
             max_size=11).map(" ".join)), max_size=8)


@settings(max_examples=150, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(body=lines)
def test_split_parser_parses_or_fails_cleanly(tmp_path, body):
    path = tmp_path / "dataset_test.txt"
    path.write_text(HEADER + "\n".join(body), encoding="utf-8")
    try:
        poses = read_split(path)
    except DatasetError as err:
        assert "dataset_test.txt" in str(err)
    else:
        assert all(np.all(np.isfinite(p.matrix)) for p in poses.values())


@settings(max_examples=150, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(body=lines, header=st.sampled_from(["NVM_V3", "NVM_V3_R9T", "NVM", ""]),
       count=st.sampled_from(["", "0", "1", "3", "-1", "x"]))
def test_nvm_parser_parses_or_fails_cleanly(tmp_path, body, header, count):
    path = tmp_path / "reconstruction.nvm"
    path.write_text("\n".join([header, "", count, *body]), encoding="utf-8")
    try:
        cameras = read_nvm_cameras(path)
    except DatasetError as err:
        assert "reconstruction.nvm" in str(err)
    else:
        assert all(c.focal > 0 and np.isfinite(c.k) for c in cameras.values())
